"""Bags written atomically: to a hidden temporary name, renamed when complete.

``storage``: ``mcap`` (ROS 2, default), ``sqlite3`` (ROS 2) or ``ros1`` (a ROS 1 ``.bag``; the
suffix is added when missing). An interrupted recording leaves no file that looks whole.
"""
from __future__ import annotations

import os
import shutil
import uuid
from pathlib import Path

from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from gapperc.bags.types import BagError, typestore

STORAGES = ("mcap", "sqlite3", "ros1")


class BagWriter:
    """``with BagWriter(path, storage=...) as bag: bag.write(topic, msgtype, msg, t_ns)``;
    ``bag.ts`` is the type store to build messages with."""

    def __init__(self, path: str | os.PathLike, *, storage: str = "mcap", distro: str = "humble"):
        if storage not in STORAGES:
            raise BagError(f"unknown storage {storage!r}; known: {', '.join(STORAGES)}")
        self.final = Path(path)
        if storage == "ros1" and self.final.suffix != ".bag":  # readers tell ROS 1 bags by their suffix
            self.final = self.final.with_name(self.final.name + ".bag")
        if self.final.exists():
            raise BagError(f"{self.final}: exists (a bag is never overwritten)")
        self.final.parent.mkdir(parents=True, exist_ok=True)
        self.storage = storage
        # a hidden folder beside the target holds the bag under its final name until it is complete
        self.scratch = self.final.with_name(f".{self.final.name}.partial-{uuid.uuid4().hex[:8]}")
        self.scratch.mkdir()
        self.tmp = self.scratch / self.final.name
        if storage == "ros1":
            self.ts = typestore("noetic")
            self._w = Ros1Writer(self.tmp)
        else:
            self.ts = typestore(distro)
            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self._w = Ros2Writer(self.tmp, version=8, storage_plugin=plugin)
        self._w.open()
        self._conns: dict[str, object] = {}

    def write(self, topic: str, msgtype: str, msg, t_ns: int) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._conns[topic] = self._w.add_connection(topic, msgtype, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, msgtype) if self.storage == "ros1" else self.ts.serialize_cdr(msg, msgtype)
        self._w.write(conn, int(t_ns), data)

    def close(self, ok: bool = True) -> Path | None:
        """Finish the bag; rename it to its final name if ``ok``, else remove it."""
        try:
            self._w.close()
            if ok:
                os.replace(self.tmp, self.final)
        finally:
            shutil.rmtree(self.scratch, ignore_errors=True)
        return self.final if ok else None

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(ok=exc_type is None)

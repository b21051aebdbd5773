"""Bags written atomically: to a hidden temporary name, renamed when complete.

``storage``: ``mcap`` (ROS 2, default), ``sqlite3`` (ROS 2) or ``ros1`` (a ROS 1 ``.bag``; the
suffix is added when missing). An interrupted recording leaves no file that looks whole.
"""
from __future__ import annotations

import os
import shutil
import struct
import zlib
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from gapperc.bags.types import CHECKSUMS_TOPIC, CHECKSUMS_TYPE, BagError, make, typestore
from gapperc.choices import Storage, values
from gapperc.files import sweep_stale, temporary_sibling

STORAGES = values(Storage)


class BagWriter:
    """``with BagWriter(path, storage=...) as bag: bag.write(topic, msgtype, msg, t_ns)``;
    ``bag.ts`` is the type store to build messages with."""

    def __init__(self, path: str | os.PathLike, *, storage: str = "mcap", distro: str = "humble"):
        if storage not in STORAGES:
            raise BagError(f"unknown storage {storage!r}; known: {', '.join(STORAGES)}")
        self.ts = typestore("noetic" if storage == "ros1" else distro)  # an unknown distro fails before any file
        self.final = Path(path)
        if storage == "ros1" and self.final.suffix != ".bag":  # readers tell ROS 1 bags by their suffix
            self.final = self.final.with_name(self.final.name + ".bag")
        if self.final.exists() or self.final.is_symlink():
            raise BagError(f"{self.final}: exists (a bag is never overwritten)")
        self.final.parent.mkdir(parents=True, exist_ok=True)
        sweep_stale(self.final)
        self.storage = storage
        # a hidden folder beside the target holds the bag under its final name until it is complete
        self.scratch = temporary_sibling(self.final)
        self.scratch.mkdir()
        self.tmp = self.scratch / self.final.name
        try:
            if storage == "ros1":
                self._w = Ros1Writer(self.tmp)
            else:
                plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
                self._w = Ros2Writer(self.tmp, version=8, storage_plugin=plugin)
            self._w.open()
        except BaseException as err:
            shutil.rmtree(self.scratch, ignore_errors=True)
            if isinstance(err, Exception):
                raise BagError(f"{self.final}: cannot start the bag ({type(err).__name__}: {err})") from err
            raise
        self._conns: dict[str, object] = {}
        self._crcs: list[tuple[int, int, int]] = []  # (topic index, t_ns, crc32) of every message
        self._topics: dict[str, int] = {}
        self._t_last = 0

    def write(self, topic: str, msgtype: str, msg, t_ns: int) -> None:
        conn = self._conns.get(topic)
        if conn is None:
            conn = self._conns[topic] = self._w.add_connection(topic, msgtype, typestore=self.ts)
        data = self.ts.serialize_ros1(msg, msgtype) if self.storage == "ros1" else self.ts.serialize_cdr(msg, msgtype)
        try:
            self._w.write(conn, int(t_ns), data)
        except OSError as err:  # a full disk: the bag is removed on close
            raise BagError(f"{self.final}: cannot write it ({err.strerror or err})") from err
        self._crcs.append((self._topics.setdefault(topic, len(self._topics)), int(t_ns), zlib.crc32(data)))
        self._t_last = max(self._t_last, int(t_ns))

    def _write_checksums(self) -> None:
        """The CRC-32 of every message so far, as one :data:`CHECKSUMS_TOPIC` message stamped last:
        sqlite3 and ROS 1 bags carry no checksums of their own, and in an mcap a chunk that fails its
        CRC still gives up the messages that match theirs."""
        a = np.array(self._crcs, np.int64).reshape(-1, 3)
        msg = make(self.ts, CHECKSUMS_TYPE, topics=list(self._topics), topic=a[:, 0].astype(np.uint16),
                   stamp_ns=a[:, 1].astype(np.int64), crc32=a[:, 2].astype(np.uint32))
        self.write(CHECKSUMS_TOPIC, CHECKSUMS_TYPE, msg, self._t_last)

    def close(self, ok: bool = True) -> Path | None:
        """Finish the bag (an mcap gets its checksums); rename it to its final name if ``ok``, else
        remove it."""
        try:
            if ok:
                self._write_checksums()
            self._w.close()
            if ok and self.storage == "mcap":
                for f in self.tmp.glob("*.mcap"):
                    add_mcap_checksums(f)
            if ok:
                os.replace(self.tmp, self.final)
        except OSError as err:  # a full or read-only disk
            if ok:
                raise BagError(f"{self.final}: cannot write it ({err.strerror or err})") from err
        finally:
            shutil.rmtree(self.scratch, ignore_errors=True)
        return self.final if ok else None

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(ok=exc_type is None)


def add_mcap_checksums(path: Path) -> None:
    """Fill in the CRC-32s an mcap file may carry and rosbags leaves at 0: each chunk's (over its
    uncompressed records), the data section's and the summary's, so that damage is detected by any
    mcap reader (:mod:`gapperc.bags.reader` checks every chunk)."""
    data = bytearray(path.read_bytes())
    patched = []  # offsets of the CRC fields filled in
    pos = 8  # after the magic
    while pos + 9 <= len(data):
        op, length = data[pos], struct.unpack_from("<Q", data, pos + 1)[0]
        body = pos + 9
        if op == 0x06:  # Chunk: start, end, uncompressed size, crc, compression, records
            (n_comp,) = struct.unpack_from("<I", data, body + 28)
            compression = bytes(data[body + 32:body + 32 + n_comp])
            (n_rec,) = struct.unpack_from("<Q", data, body + 32 + n_comp)
            if compression:
                raise BagError(f"{path}: compressed chunks ({compression.decode()}) are not checksummed here")
            records = data[body + 40 + n_comp:body + 40 + n_comp + n_rec]
            struct.pack_into("<I", data, body + 24, zlib.crc32(records))
            patched.append(body + 24)
        elif op == 0x0F:  # DataEnd: the CRC of every byte before it
            struct.pack_into("<I", data, body, zlib.crc32(data[:pos]))
            patched.append(body)
        elif op == 0x02:  # Footer: summary start, summary offset start, summary crc
            (summary_start,) = struct.unpack_from("<Q", data, body)
            if summary_start:
                struct.pack_into("<I", data, body + 16, zlib.crc32(data[summary_start:body + 16]))
                patched.append(body + 16)
            break
        pos = body + length
    with open(path, "r+b") as f:  # only the 4-byte fields change: write just them
        for offset in patched:
            f.seek(offset)
            f.write(data[offset:offset + 4])

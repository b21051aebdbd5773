"""Type stores for the bags gapperc writes and reads, with the types standard stores lack."""
from __future__ import annotations

from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from gapperc.errors import GapperError


class BagError(GapperError):
    """A bag that cannot be written or read as asked."""


class LidarModelError(BagError):
    """A recording from a lidar model gapperc's sensor table lacks: fatal for the whole bag."""


LABELS_TYPE = "gapperc_msgs/msg/Labels"
LABELS_MSG = """std_msgs/Header header
float32 tau
float32 tau_label
float32[5] aux
string target
"""
"""τ, its label, the auxiliary labels [w, m2_dist, m2_angle, m3_dist, m3_angle] and the target
marker: the one custom message, registered in every bag that carries it."""

CHECKSUMS_TOPIC = "/gapperc/checksums"
CHECKSUMS_TYPE = "gapperc_msgs/msg/Checksums"
CHECKSUMS_MSG = """string[] topics
uint16[] topic
int64[] stamp_ns
uint32[] crc32
"""
"""The CRC-32 of every message of a bag gapperc writes (sqlite3 and ROS 1 carry no checksums of
their own; an mcap's chunk CRC covers a whole chunk): message i was written on
``topics[topic[i]]`` at ``stamp_ns[i]``. One message, written last."""

EXTRA_TYPES = {
    "tf2_msgs/msg/TFMessage": "geometry_msgs/TransformStamped[] transforms\n",  # absent from the noetic store
}
VELODYNE_TYPES = {
    "velodyne_msgs/msg/VelodynePacket": "builtin_interfaces/Time stamp\nuint8[1206] data\n",
    "velodyne_msgs/msg/VelodyneScan": "std_msgs/Header header\nvelodyne_msgs/VelodynePacket[] packets\n",
}
DISTROS = {"humble": Stores.ROS2_HUMBLE, "iron": Stores.ROS2_IRON, "jazzy": Stores.ROS2_JAZZY,
           "foxy": Stores.ROS2_FOXY, "noetic": Stores.ROS1_NOETIC}


def typestore(distro: str = "humble") -> Typestore:
    """The distribution's type store with gapperc's and Velodyne's types registered."""
    if distro not in DISTROS:
        raise BagError(f"unknown ROS distribution {distro!r}; known: {', '.join(DISTROS)}")
    ts = get_typestore(DISTROS[distro])
    add = {}
    add.update(get_types_from_msg(LABELS_MSG, LABELS_TYPE))
    add.update(get_types_from_msg(CHECKSUMS_MSG, CHECKSUMS_TYPE))
    for name, text in {**EXTRA_TYPES, **VELODYNE_TYPES}.items():
        if name not in ts.types:
            add.update(get_types_from_msg(text, name))
    ts.register(add)
    return ts


def _default(ts: Typestore, node) -> Any:
    kind, arg = node
    if kind == 1:  # BASE
        t = arg[0]
        return "" if t == "string" else (False if t == "bool" else 0)
    if kind == 2:  # NAME
        return make(ts, arg)
    if kind == 3:  # ARRAY of fixed length
        sub, n = arg
        if sub[0] == 1 and sub[1][0] != "string":
            return np.zeros(n, dtype=_np_dtype(sub[1][0]))
        return [_default(ts, sub) for _ in range(n)]
    if kind == 4:  # SEQUENCE
        sub = arg[0]
        if sub[0] == 1 and sub[1][0] != "string":
            return np.zeros(0, dtype=_np_dtype(sub[1][0]))
        return []
    raise BagError(f"unsupported field kind {kind}")


def _np_dtype(t: str):
    return {"float32": np.float32, "float64": np.float64, "uint8": np.uint8, "int8": np.int8, "uint16": np.uint16,
            "int16": np.int16, "uint32": np.uint32, "int32": np.int32, "uint64": np.uint64, "int64": np.int64,
            "bool": np.bool_, "byte": np.uint8, "char": np.uint8}[t]


def make(ts: Typestore, msgtype: str, **fields) -> Any:
    """A message of ``msgtype`` with ``fields`` set and every other field at its zero value, so the
    same call builds a message for any distribution's definition of the type."""
    cls = ts.types[msgtype]
    defs = ts.fielddefs[msgtype][1]
    names = [f[0] for f in defs]
    unknown = set(fields) - set(names)
    if unknown:
        raise BagError(f"{msgtype} has no field(s) {sorted(unknown)}")
    values = {name: fields[name] if name in fields else _default(ts, node) for name, node in defs}
    return cls(**values)

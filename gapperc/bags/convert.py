"""gapperc data ↔ ROS messages: clouds, grids, poses, commands, markers and labels."""
from __future__ import annotations

import struct

import numpy as np

from gapperc import robot
from gapperc.bags.types import LABELS_TYPE, BagError, make
from gapperc.grid import GRID_HALF_M, GRID_RES, GRID_SIZE
from gapperc.sensors.scan import POINT_DTYPE
from gapperc.sensors.trajectory import quat_to_rpy, rpy_to_quat

PC2_TYPES = {1: np.int8, 2: np.uint8, 3: np.int16, 4: np.uint16, 5: np.int32, 6: np.uint32, 7: np.float32,
             8: np.float64}
"""sensor_msgs/PointField datatype codes."""
_PC2_CODES = {np.dtype(v).str: k for k, v in PC2_TYPES.items()}


def stamp(ts, t_ns: int):
    return make(ts, "builtin_interfaces/msg/Time", sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000))


def header(ts, t_ns: int, frame: str):
    return make(ts, "std_msgs/msg/Header", stamp=stamp(ts, t_ns), frame_id=frame)


def to_ns(t: float) -> int:
    return int(round(t * 1e9))


def raw_header_s(raw: bytes, encoding: str) -> float | None:
    """The stamp of a serialised message that starts with a std_msgs/Header, s, read from its first
    12 bytes without decoding the rest; None when there are fewer. CDR: a 4-byte encapsulation
    (byte 1 odd: little-endian), then sec int32 and nanosec uint32; ROS 1: seq, then sec, nsec."""
    if len(raw) < 12:
        return None
    if encoding == "ros1":
        sec, nsec = struct.unpack_from("<II", raw, 4)
    else:
        sec, nsec = struct.unpack_from("<iI" if raw[1] & 1 else ">iI", raw, 4)
    return sec + nsec * 1e-9


def header_s(header) -> float:
    """A std_msgs/Header's stamp, s."""
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def cloud_msg(ts, points: np.ndarray, t_ns: int, frame: str = "velodyne"):
    """XYZIRT structured points (n,) → PointCloud2 (the Velodyne driver's field names)."""
    fields = [make(ts, "sensor_msgs/msg/PointField", name=n, offset=int(points.dtype.fields[n][1]),
                   datatype=_PC2_CODES[points.dtype.fields[n][0].str], count=1) for n in points.dtype.names]
    data = np.frombuffer(np.ascontiguousarray(points).tobytes(), np.uint8)
    return make(ts, "sensor_msgs/msg/PointCloud2", header=header(ts, t_ns, frame), height=1, width=len(points),
                fields=fields, is_bigendian=False, point_step=points.dtype.itemsize,
                row_step=points.dtype.itemsize * len(points), data=data, is_dense=True)


TIME_FIELDS = ("time", "t", "timestamp", "offset_time")
"""Per-point time as drivers name it: Velodyne ``time`` (float32 s from the stamp), Ouster ``t``
(uint32 ns from the scan start), Hesai and Robosense ``timestamp`` (float64 s, absolute), Livox
``offset_time`` (uint32 ns from the stamp) or ``timestamp`` (float64 ns, absolute)."""
RING_FIELDS = ("ring", "channel", "laser_id", "line")
INTENSITY_FIELDS = ("intensity", "reflectivity", "signal")
ABSOLUTE_AFTER_S = 1e5
"""A point time larger than this (about a day) is absolute, not relative to the cloud's stamp."""


def _field(fields: dict, names: tuple[str, ...]):
    return next((fields[n] for n in names if n in fields), None)


def _values(raw: np.ndarray, f, n: int, step: int, big: bool) -> np.ndarray:
    """The (n,) values of PointField ``f`` in the cloud's byte order, as their own dtype."""
    if f.datatype not in PC2_TYPES:
        raise BagError(f"point field {f.name!r} has unknown datatype {f.datatype}")
    dt = np.dtype(PC2_TYPES[f.datatype]).newbyteorder(">" if big else "<")
    if not 0 <= int(f.offset) <= step - dt.itemsize:
        raise BagError(f"point field {f.name!r} at offset {f.offset} does not fit a point of {step} bytes")
    return np.ndarray((n,), dtype=dt, buffer=raw, offset=int(f.offset), strides=(step,))


def point_seconds(f, vals: np.ndarray, stamp: float) -> np.ndarray:
    """A time field's values (n,) → seconds from the cloud's ``stamp``: integer fields are ns,
    float fields s (ns where they read as a date in ns); absolute times have the stamp taken off."""
    if np.issubdtype(vals.dtype, np.integer):
        ns = vals.astype(np.int64) if vals.dtype != np.uint64 else vals.astype(np.float64)
        big = len(vals) and float(np.max(ns)) * 1e-9 > ABSOLUTE_AFTER_S
        if big:  # absolute ns: the stamp taken off in integers, then to s
            return ((ns - np.int64(round(stamp * 1e9))) * 1e-9).astype(np.float64)
        return ns * 1e-9
    s = vals.astype(np.float64)
    top = float(np.nanmax(np.abs(s))) if len(s) and np.isfinite(s).any() else 0.0
    if top > 1e15:  # float ns since the epoch (Livox)
        return (s - stamp * 1e9) * 1e-9
    return s - stamp if top > ABSOLUTE_AFTER_S else s


def velodyne_scan_msg(ts, packets: np.ndarray, stamps: np.ndarray, frame: str = "velodyne"):
    """Raw data packets (P, 1206) uint8 with their stamps (P,) s → velodyne_msgs/VelodyneScan,
    stamped with the last packet's time as the ROS driver does."""
    pk = [make(ts, "velodyne_msgs/msg/VelodynePacket", stamp=stamp(ts, to_ns(t)), data=np.array(p, np.uint8))
          for p, t in zip(packets, stamps)]
    return make(ts, "velodyne_msgs/msg/VelodyneScan", header=header(ts, to_ns(float(stamps[-1])), frame), packets=pk)


def cloud_points(msg, required=("x", "y", "z"), stamp: float | None = None) -> tuple[np.ndarray, bool]:
    """PointCloud2 → (structured POINT_DTYPE array, whether it had per-point time), reading fields
    by name and offset in either byte order, as the Velodyne, Ouster, Hesai, Livox and Robosense
    drivers write them (names in TIME_FIELDS, RING_FIELDS, INTENSITY_FIELDS). Points at (0, 0, 0)
    (Ouster's no-return) are left out, and so are non-finite ones where the cloud says it pads
    (``height > 1`` or not ``is_dense``); a dense cloud's non-finite points stay, for the stack to
    reject and count. Missing optional fields are zero; ``time`` is s from ``stamp`` (the header's
    by default)."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in required if n not in fields]
    if missing:
        raise BagError(f"point cloud lacks field(s) {', '.join(missing)} (has {', '.join(fields) or 'none'})")
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    raw = np.asarray(msg.data, np.uint8)
    f_time = _field(fields, TIME_FIELDS)
    if n == 0:
        return np.zeros(0, POINT_DTYPE), f_time is not None
    if step <= 0 or raw.size < n * step:
        raise BagError(f"point cloud data holds {raw.size} bytes, {n} points of {step} need {n * step}")
    big = bool(msg.is_bigendian)
    xyz = [_values(raw, fields[k], n, step, big) for k in ("x", "y", "z")]
    keep = (xyz[0] != 0) | (xyz[1] != 0) | (xyz[2] != 0)
    if int(msg.height) > 1 or not msg.is_dense:
        for v in xyz:
            keep &= np.isfinite(v)
    out = np.zeros(int(keep.sum()), POINT_DTYPE)
    for k, v in zip(("x", "y", "z"), xyz):
        out[k] = v[keep]
    for name, f in (("intensity", _field(fields, INTENSITY_FIELDS)), ("ring", _field(fields, RING_FIELDS))):
        if f is not None:
            out[name] = _values(raw, f, n, step, big)[keep]
    if f_time is not None:
        t0 = header_s(msg.header) if stamp is None else stamp
        out["time"] = point_seconds(f_time, _values(raw, f_time, n, step, big)[keep], t0)
    return out, f_time is not None


def grid_msg(ts, grid_states: np.ndarray, t_ns: int, frame: str = "base_link", three_state: bool = True):
    """A robot-centric (80, 80) grid → nav_msgs/OccupancyGrid in ``frame``: origin (-4, -4) m,
    cells along x in a row, rows along y; 0 free, 100 occupied, -1 unknown (three-state input:
    0 free, 1 occupied, 2 unknown; binary input: 0 free, 1 occupied)."""
    g = np.asarray(grid_states)
    data = g[::-1, ::-1].T  # data[i, j]: x = -4 + (j + .5) 0.1, y = -4 + (i + .5) 0.1
    vals = np.where(data == 0, 0, np.where(data == 1, 100, -1)).astype(np.int8)
    corner = make(ts, "geometry_msgs/msg/Point", x=-GRID_HALF_M, y=-GRID_HALF_M, z=0.0)
    origin = make(ts, "geometry_msgs/msg/Pose", position=corner,
                  orientation=make(ts, "geometry_msgs/msg/Quaternion", w=1.0))
    info = make(ts, "nav_msgs/msg/MapMetaData", map_load_time=stamp(ts, t_ns), resolution=GRID_RES, width=GRID_SIZE,
                height=GRID_SIZE,
                origin=origin)
    return make(ts, "nav_msgs/msg/OccupancyGrid", header=header(ts, t_ns, frame), info=info, data=vals.reshape(-1))


def grid_from_msg(msg) -> np.ndarray:
    """OccupancyGrid written by :func:`grid_msg` → three-state (80, 80) grid."""
    if msg.info.width != GRID_SIZE or msg.info.height != GRID_SIZE:
        raise BagError(f"occupancy grid is {msg.info.width}x{msg.info.height}, expected {GRID_SIZE}x{GRID_SIZE}")
    d = np.asarray(msg.data, np.int8).reshape(GRID_SIZE, GRID_SIZE)
    st = np.where(d == 0, 0, np.where(d == 100, 1, 2)).astype(np.uint8)
    return st.T[::-1, ::-1].copy()


def pose_msg(ts, pose6):
    x, y, z, r, p, yw = map(float, pose6)
    w, qx, qy, qz = rpy_to_quat(r, p, yw)
    return make(ts, "geometry_msgs/msg/Pose", position=make(ts, "geometry_msgs/msg/Point", x=x, y=y, z=z),
                orientation=make(ts, "geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=w))


def odom_msg(ts, pose6, twist2, t_ns: int, frame="odom", child="base_link"):
    tw = make(ts, "geometry_msgs/msg/Twist", linear=make(ts, "geometry_msgs/msg/Vector3", x=float(twist2[0])),
              angular=make(ts, "geometry_msgs/msg/Vector3", z=float(twist2[1])))
    return make(ts, "nav_msgs/msg/Odometry", header=header(ts, t_ns, frame), child_frame_id=child,
                pose=make(ts, "geometry_msgs/msg/PoseWithCovariance", pose=pose_msg(ts, pose6)),
                twist=make(ts, "geometry_msgs/msg/TwistWithCovariance", twist=tw))


def odom_pose(msg) -> np.ndarray:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return np.concatenate([[p.x, p.y, p.z], quat_to_rpy(q.w, q.x, q.y, q.z)])


def transform_msg(ts, parent: str, child: str, xyz, rpy, t_ns: int):
    w, qx, qy, qz = rpy_to_quat(*map(float, rpy))
    tf = make(ts, "geometry_msgs/msg/Transform",
              translation=make(ts, "geometry_msgs/msg/Vector3", x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
              rotation=make(ts, "geometry_msgs/msg/Quaternion", x=qx, y=qy, z=qz, w=w))
    return make(ts, "geometry_msgs/msg/TransformStamped", header=header(ts, t_ns, parent), child_frame_id=child,
                transform=tf)


def tf_msg(ts, transforms):
    return make(ts, "tf2_msgs/msg/TFMessage", transforms=list(transforms))


def twist_msg(ts, v: float, w: float):
    return make(ts, "geometry_msgs/msg/Twist", linear=make(ts, "geometry_msgs/msg/Vector3", x=float(v)),
                angular=make(ts, "geometry_msgs/msg/Vector3", z=float(w)))


def joint_msg(ts, names, positions, t_ns: int):
    return make(ts, "sensor_msgs/msg/JointState", header=header(ts, t_ns, ""), name=list(names),
                position=np.asarray(positions, np.float64))


def markers_msg(ts, markers: np.ndarray, t_ns: int, frame: str = "map"):
    """m1..m4 as spheres as wide as the region that reaches them (radius ``MARKER_REACH_M``), labelled."""
    out = []
    colours = [(0.2, 0.6, 1.0), (0.1, 0.9, 0.2), (0.9, 0.6, 0.1), (0.9, 0.2, 0.2)]
    reach = 2 * robot.MARKER_REACH_M  # a sphere's scale is its diameter
    for i, (m, c) in enumerate(zip(markers, colours)):
        out.append(make(ts, "visualization_msgs/msg/Marker", header=header(ts, t_ns, frame), ns="gap_markers", id=i,
                        type=2, action=0, pose=pose_msg(ts, [m[0], m[1], m[2], 0, 0, 0]),
                        scale=make(ts, "geometry_msgs/msg/Vector3", x=reach, y=reach, z=reach),
                        color=make(ts, "std_msgs/msg/ColorRGBA", r=c[0], g=c[1], b=c[2], a=0.6), text=f"m{i + 1}"))
    return make(ts, "visualization_msgs/msg/MarkerArray", markers=out)


def labels_msg(ts, tau: float, tau_label: float, aux, target: str, t_ns: int):
    return make(ts, LABELS_TYPE, header=header(ts, t_ns, "base_link"), tau=float(tau), tau_label=float(tau_label),
                aux=np.asarray(aux, np.float32), target=target)

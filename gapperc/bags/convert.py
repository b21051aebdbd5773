"""gapperc data ↔ ROS messages: clouds, grids, poses, commands, markers and labels."""
from __future__ import annotations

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


def cloud_points(msg, required=("x", "y", "z")) -> np.ndarray:
    """PointCloud2 → structured array, reading fields by name and offset (any layout: Velodyne,
    Ouster, simulated). Missing optional fields (intensity, ring, time) are zero."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in required if n not in fields]
    if missing:
        raise BagError(f"point cloud lacks field(s) {', '.join(missing)} (has {', '.join(fields) or 'none'})")
    if msg.is_bigendian:
        raise BagError("big-endian point clouds are not supported")
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    raw = np.asarray(msg.data, np.uint8)
    if n == 0:
        return np.zeros(0, POINT_DTYPE)
    if step <= 0 or raw.size < n * step:
        raise BagError(f"point cloud data holds {raw.size} bytes, {n} points of {step} need {n * step}")
    out = np.zeros(n, POINT_DTYPE)
    for name in POINT_DTYPE.names:
        f = fields.get(name) or (fields.get("t") if name == "time" else None)
        if f is None:
            continue
        if f.datatype not in PC2_TYPES:
            raise BagError(f"point field {name!r} has unknown datatype {f.datatype}")
        dt = np.dtype(PC2_TYPES[f.datatype]).newbyteorder("<")
        if not 0 <= int(f.offset) <= step - dt.itemsize:
            raise BagError(f"point field {name!r} at offset {f.offset} does not fit a point of {step} bytes")
        view = np.ndarray((n,), dtype=dt, buffer=raw, offset=int(f.offset), strides=(step,))
        vals = view.astype(np.float64)
        if name == "time" and f.name == "t":  # Ouster: nanoseconds from the scan start
            vals = vals * 1e-9
        out[name] = vals
    return out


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

"""``gapperc bag-to-grid``: any bag (ROS 1, ROS 2 sqlite3 or mcap, a bare .mcap) into grids.

Finds the lidar topic (PointCloud2 or raw VelodyneScan), the pose source (an Odometry topic, the
``/tf`` transforms to ``base_link``, or none: a static sensor), and the sensor's mount (from
``/tf_static`` and the gimbal's ``/joint_states`` when the bag has them; a static puck at the
height of the ground plane fitted to the first scan otherwise); runs the perception stack; writes
a grid shard (``.npz``), optionally a copy of the bag with ``/grid/bag_to_grid`` added, PCD
clouds and a preview.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gapperc.bags import convert as C
from gapperc.bags.sources import LIDAR_SOURCES
from gapperc.bags.types import BagError, typestore
from gapperc.perception import PerceptionStack
from gapperc.perception.mapper import FREE
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.scan import Scan
from gapperc.sensors.trajectory import Trajectory, quat_to_rpy

PREFERRED_LIDAR = ("/velodyne_points", "/points", "/velodyne_packets", "/ouster/points")
PREFERRED_POSE = ("/odom", "/odometry", "/ground_truth/odom")


@dataclass
class BagSummary:
    messages: int = 0
    scans: int = 0
    skipped: dict = field(default_factory=dict)
    lidar_topic: str = ""
    pose_source: str = ""

    def skip(self, why: str) -> None:
        self.skipped[why] = self.skipped.get(why, 0) + 1


def _open(paths):
    from rosbags.highlevel import AnyReader

    paths = [Path(p) for p in paths]
    for p in paths:
        if not p.exists():
            raise BagError(f"{p}: no such bag")
    try:
        reader = AnyReader(paths, default_typestore=typestore())
        reader.open()
    except Exception as err:  # rosbags raises a family of reader errors for damaged files
        raise BagError(f"{paths[0]}: not a readable bag ({type(err).__name__}: {err})") from err
    return reader


def fit_plane(xyz: np.ndarray, *, side: str = "below", max_tilt_deg: float = 10.0, iters: int = 300,
              tol: float = 0.03, seed: int = 0) -> tuple[np.ndarray, float, float]:
    """RANSAC plane n·p + d = 0 with its normal within ``max_tilt_deg`` of vertical, through the
    points of a sensor-frame cloud (n, 3) ``below`` (z < -0.1 m) or ``above`` (z > 0.1 m) the sensor.
    Returns the unit normal (up), d (the sensor's height above the plane, negative above it) and the
    fraction of candidate points within ``tol``."""
    rng = np.random.default_rng(seed)
    pts = xyz[np.isfinite(xyz).all(1)]
    cand = pts[pts[:, 2] < -0.1] if side == "below" else pts[pts[:, 2] > 0.1]
    if len(cand) < 3:
        raise BagError(f"too few points {side} the sensor to fit a plane")
    cos_max = np.cos(np.deg2rad(max_tilt_deg))
    best, best_n = None, 0
    for _ in range(iters):
        a, b, c = cand[rng.choice(len(cand), 3, replace=False)]
        nrm = np.cross(b - a, c - a)
        norm = np.linalg.norm(nrm)
        if norm < 1e-9:
            continue
        nrm = nrm / norm * np.sign(nrm[2] or 1.0)
        if nrm[2] < cos_max:
            continue
        d = -nrm @ a
        k = int((np.abs(cand @ nrm + d) < tol).sum())
        if k > best_n:
            best_n, best = k, (nrm, d)
    if best is None:
        raise BagError(f"no plane {side} the sensor")
    inl = cand[np.abs(cand @ best[0] + best[1]) < tol]
    centroid = inl.mean(0)
    nrm = np.linalg.svd(inl - centroid)[2][2]
    nrm = nrm * np.sign(nrm[2])
    return nrm, float(-nrm @ centroid), best_n / len(cand)


def read_bag(paths, *, lidar_topic: str | None = None, pose_topic: str | None = None, pose_source: str = "auto",
             sensor_height: float | None = None, progress=None):
    """Scans, poses and sensor of a bag: ``(scans, trajectory, sensor, summary, connections)``."""
    summary = BagSummary()
    reader = _open(paths)
    try:
        conns = reader.connections
        by_topic = {c.topic: c for c in conns}
        lidar = _pick_lidar(conns, lidar_topic)
        summary.lidar_topic = lidar.topic
        source = LIDAR_SOURCES[lidar.msgtype]()
        pose_conn, kind = _pick_pose(conns, pose_topic, pose_source)
        summary.pose_source = kind if pose_conn is None else f"{kind}:{pose_conn.topic}"
        nr_conn = by_topic.get(f"{lidar.topic}/no_return")
        wanted = [lidar] + ([pose_conn] if pose_conn is not None else []) + ([nr_conn] if nr_conn is not None else [])
        wanted += [by_topic[t] for t in ("/tf_static", "/joint_states") if t in by_topic]
        scans, pose_t, poses, gimbal_t, gimbal, statics, no_returns = [], [], [], [], [], {}, {}
        for conn, t_ns, raw in _messages(reader, wanted, summary):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as err:  # a damaged message: skip it, count it
                summary.skip(f"undecodable {conn.msgtype} ({type(err).__name__})")
                continue
            if conn is lidar:
                try:
                    scans.append(source.scan(msg, t_ns))
                except BagError as err:
                    summary.skip(str(err))
                if progress is not None:
                    progress(1)
            elif conn is nr_conn:
                try:
                    no_returns[(msg.header.stamp.sec, msg.header.stamp.nanosec)] = C.cloud_points(msg)
                except BagError as err:
                    summary.skip(f"no-return cloud: {err}")
            elif conn is pose_conn and kind == "odom":
                pose_t.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
                poses.append(C.odom_pose(msg))
            elif conn is pose_conn and kind == "tf":
                for tr in msg.transforms:
                    if tr.child_frame_id == "base_link":
                        pose_t.append(tr.header.stamp.sec + tr.header.stamp.nanosec * 1e-9)
                        q, p = tr.transform.rotation, tr.transform.translation
                        poses.append(np.concatenate([[p.x, p.y, p.z], quat_to_rpy(q.w, q.x, q.y, q.z)]))
            elif conn.topic == "/tf_static":
                for tr in msg.transforms:
                    statics[(tr.header.frame_id, tr.child_frame_id)] = tr.transform
            elif conn.topic == "/joint_states" and "gimbal" in list(msg.name):
                gimbal_t.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
                gimbal.append(float(msg.position[list(msg.name).index("gimbal")]))
    finally:
        reader.close()
    if not scans:
        raise BagError(f"{summary.lidar_topic}: no usable scans ({_why(summary)})")
    if no_returns:  # the companion topic's beams, matched to their revolution by stamp
        scans = [Scan(s.stamp, s.points, no_returns.get(_key(s.stamp), s.no_return), s.world) for s in scans]
    if pose_conn is not None and not poses:
        raise BagError(f"pose source {summary.pose_source} never arrives in the bag")
    sensor = _sensor(statics, gimbal_t, gimbal, scans, sensor_height, static=pose_conn is None)
    if pose_conn is None:
        traj = Trajectory.static((0.0, 0.0, 0.0))
    else:
        order = np.argsort(pose_t, kind="stable")
        t, p = np.asarray(pose_t)[order], np.asarray(poses)[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        traj = Trajectory(t[keep], p[keep])
    summary.scans = len(scans)
    return scans, traj, sensor, summary


def _key(t: float) -> tuple[int, int]:
    ns = int(round(t * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def _why(summary: BagSummary) -> str:
    return "; ".join(f"{n} x {w}" for w, n in summary.skipped.items()) or "none in the bag"


def _messages(reader, conns, summary):
    try:
        for conn, t_ns, raw in reader.messages(connections=conns):
            summary.messages += 1
            yield conn, t_ns, raw
    except Exception as err:  # a truncated or corrupted file part-way through
        if summary.messages == 0:
            raise BagError(f"bag cannot be read ({type(err).__name__}: {err})") from err
        summary.skip(f"unreadable rest of the bag after {summary.messages} messages ({type(err).__name__})")


def _pick_lidar(conns, topic):
    if topic is not None:
        c = next((c for c in conns if c.topic == topic), None)
        if c is None:
            raise BagError(f"no topic {topic!r} in the bag (topics: {', '.join(sorted({c.topic for c in conns}))})")
        if c.msgtype not in LIDAR_SOURCES:
            raise BagError(f"{topic}: unknown lidar message type {c.msgtype} (known: {', '.join(LIDAR_SOURCES)})")
        return c
    cands = [c for c in conns if c.msgtype in LIDAR_SOURCES]
    if not cands:
        raise BagError("the bag has no lidar topic (PointCloud2 or VelodyneScan); topics: "
                       + ", ".join(f"{c.topic} [{c.msgtype}]" for c in conns))
    cands.sort(key=lambda c: PREFERRED_LIDAR.index(c.topic) if c.topic in PREFERRED_LIDAR else 99)
    return cands[0]


def _pick_pose(conns, topic, kind):
    if kind not in ("auto", "odom", "tf", "none"):
        raise BagError(f"pose source must be auto, odom, tf or none, got {kind!r}")
    if kind == "none":
        return None, "none"
    odoms = [c for c in conns if c.msgtype == "nav_msgs/msg/Odometry"]
    if topic is not None:
        c = next((c for c in conns if c.topic == topic), None)
        if c is None:
            raise BagError(f"no pose topic {topic!r} in the bag")
        return c, "odom" if c.msgtype == "nav_msgs/msg/Odometry" else "tf"
    if kind in ("auto", "odom") and odoms:
        odoms.sort(key=lambda c: PREFERRED_POSE.index(c.topic) if c.topic in PREFERRED_POSE else 99)
        return odoms[0], "odom"
    tf = next((c for c in conns if c.topic == "/tf"), None)
    if kind in ("auto", "tf") and tf is not None:
        return tf, "tf"
    if kind != "auto":
        raise BagError(f"the bag has no {kind} pose source")
    return None, "none"


def _sensor(statics, gimbal_t, gimbal, scans, sensor_height, static) -> SensorConfig:
    tilt = 0.0
    tr = statics.get(("lidar_mount", "velodyne"))
    if tr is not None:
        q = tr.rotation
        tilt = float(np.rad2deg(quat_to_rpy(q.w, q.x, q.y, q.z)[1]))
    if len(gimbal) >= 2:
        t, a = np.asarray(gimbal_t), np.unwrap(np.asarray(gimbal))
        rate, phase = np.polyfit(t, a, 1)
        return SensorConfig(tilt_deg=tilt, gimbal_rev_s=float(rate / (2 * np.pi)), gimbal_phase=float(phase),
                            mount_xyz=(0.0, 0.0, 0.85))
    if static:
        h = sensor_height
        if h is None:  # put base_link on the ground plane under the sensor
            try:
                _, h, _ = fit_plane(np.concatenate([s.xyz for s in scans[:5]]).astype(np.float64), side="below")
            except BagError:
                h = 0.0
        return SensorConfig(tilt_deg=tilt, gimbal_rev_s=0.0, mount_xyz=(0.0, 0.0, float(h)), range_min=0.0)
    return SensorConfig(tilt_deg=tilt)


def bag_to_grid(paths, out: str | os.PathLike, *, lidar_topic=None, pose_topic=None, pose_source="auto",
                sensor_height=None, clouds_out=None, bag_out=None, storage="mcap", preview=True, progress=None) -> dict:
    """Fuse a bag's scans into grids at the pose of each scan's end; write ``out`` (.npz) and the
    optional extras. Returns the summary and the grids."""
    scans, traj, sensor, summary = read_bag(paths, lidar_topic=lidar_topic, pose_topic=pose_topic,
                                            pose_source=pose_source, sensor_height=sensor_height, progress=progress)
    stack = PerceptionStack(sensor=sensor)
    states, times = [], []
    for s in scans:
        t_end = s.end
        stack.update(s, traj)
        states.append(stack.states(traj.pose2d(np.array([t_end])))[0])
        times.append(t_end)
    states = np.array(states)
    if stack.stats.rejected_non_finite:
        summary.skip(f"{stack.stats.rejected_non_finite} non-finite points rejected")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.npz")
    written = []
    try:
        np.savez_compressed(tmp, times=np.array(times), poses=traj.pose2d(np.array(times)), states=states,
                            grids=np.packbits((states != FREE).astype(np.uint8), axis=-1))
        if clouds_out is not None:
            from gapperc.sensors.scan import write_cloud

            Path(clouds_out).mkdir(parents=True, exist_ok=True)
            for i, s in enumerate(scans):
                p = Path(clouds_out) / f"scan_{i:05d}.pcd"
                write_cloud(s.xyz, s.points["intensity"], p)
                written.append(p)
        if bag_out is not None:
            written.append(_copy_with_grids(paths, bag_out, storage, np.array(times), states))
        os.replace(tmp, out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    written.insert(0, out)
    if preview and len(states):
        from gapperc.evaluate.preview import write_strip

        written += write_strip(states, out.with_suffix(""))
    return {"summary": summary, "states": states, "times": np.array(times), "written": written, "sensor": sensor}


def _copy_with_grids(paths, bag_out, storage, times, states) -> Path:
    from gapperc.bags.writer import BagWriter

    reader = _open(paths)
    try:
        with BagWriter(bag_out, storage=storage) as bag:
            for conn, t_ns, raw in reader.messages():
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    bag.write(conn.topic, conn.msgtype, msg, t_ns)
                except Exception:  # noqa: BLE001  a message the target store cannot hold is left out
                    continue
            for t, st in zip(times, states):
                bag.write("/grid/bag_to_grid", "nav_msgs/msg/OccupancyGrid", C.grid_msg(bag.ts, st, C.to_ns(t)), C.to_ns(t))
    finally:
        reader.close()
    return Path(bag_out)



__all__ = ["bag_to_grid", "fit_plane", "read_bag"]

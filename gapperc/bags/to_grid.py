"""``gapperc bag-to-grid``: any bag (ROS 1, ROS 2 sqlite3 or mcap, a bare .mcap) into grids.

Finds the lidar topic (PointCloud2 or raw VelodyneScan), the pose source (an Odometry topic, the
``/tf`` transforms to ``base_link``, or none: a static sensor), and the sensor's mount (from
``/tf_static`` and the gimbal's ``/joint_states`` when the bag has them; a static puck at the
height of the ground plane fitted to the first scan otherwise); runs the perception stack; writes
a grid shard (``.npz``), optionally a copy of the bag with ``/grid/bag_to_grid`` added, PCD
clouds and a preview.
"""
from __future__ import annotations

import contextlib
import heapq
import itertools
import os
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from gapperc.bags import convert as C
from gapperc.bags.reader import BagSet
from gapperc.bags.sources import LIDAR_SOURCES, VelodyneScanSource, cloud_model
from gapperc.bags.types import BagError, LidarModelError
from gapperc.choices import PoseSource, values
from gapperc.limits import MAX_BAG_SPAN_S, MAX_COORD_M, MAX_POINT_RANGE_M, MAX_TIME_S
from gapperc.perception.run import fuse_scans, grids_arrays
from gapperc.sensors.models import AMBIGUOUS
from gapperc.sensors.models import lidar_model as find_model
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.vlp16 import RPM_RANGE
from gapperc.sensors.scan import Scan
from gapperc.sensors.trajectory import Trajectory, quat_to_rpy

PREFERRED_LIDAR = ("/velodyne_points", "/points", "/velodyne_packets", "/ouster/points")
PREFERRED_POSE = ("/odom", "/odometry", "/ground_truth/odom")


@dataclass
class BagSummary:
    """What a read used and what it skipped: ``skipped`` maps (topic, why) to the indices (per topic,
    from 0) of the messages left out; ``notes`` are damage of the storage itself, one line each."""

    messages: int = 0
    scans: int = 0
    skipped: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    assumed: list = field(default_factory=list)
    """What the conversion assumed for want of it in the bag (the mount, the gimbal), one line each."""
    lidar_topic: str = ""
    pose_source: str = ""
    lidar_model: str = ""
    """The model detected from the packets' factory bytes or the clouds' rings; "" where unknown."""
    return_mode: str = ""
    """strongest, last or dual, as the packets say; "" for clouds."""

    def skip(self, topic: str, index: int, why: str) -> None:
        self.skipped.setdefault((topic, why), []).append(index)

    def warn(self, text: str) -> None:
        self.notes.append(text)

    def assume(self, text: str) -> None:
        self.assumed.append(text)

    def lines(self) -> list[str]:
        """One warning line per kind of damage, naming the topic and the first message indices."""
        out = list(self.notes)
        for (topic, why), idx in self.skipped.items():
            shown = ", ".join(f"#{i}" for i in idx[:5]) + (", ..." if len(idx) > 5 else "")
            out.append(f"skipped {len(idx)} {topic} message(s) ({shown}): {why}")
        return out


@dataclass(frozen=True, eq=False)
class BagData:
    """What :func:`read_bag` gets from a bag: the scans in time order, the poses, the sensor and
    the summary of what was read and skipped."""

    scans: list[Scan]
    trajectory: Trajectory
    sensor: SensorConfig
    summary: BagSummary


@dataclass(frozen=True, eq=False)
class BagGrids:
    """What :func:`bag_to_grid` made: the three-state grids (T, 80, 80) at the scans' end ``times``
    (T,), the sensor it fused with, the summary and the files written."""

    states: np.ndarray
    times: np.ndarray
    sensor: SensorConfig
    summary: BagSummary
    written: list[Path]


MAX_QUAT_NORM_ERROR = 0.1
"""How far a quaternion's norm may be from 1 before its message is skipped (it is normalised)."""


def _pose6(p, q, stamp: float) -> np.ndarray | None:
    """x, y, z, roll, pitch, yaw of a position and quaternion, or None when any value is
    non-finite, out of range, or the quaternion is not a rotation."""
    v = np.array([p.x, p.y, p.z, q.w, q.x, q.y, q.z, stamp], np.float64)
    if not np.all(np.isfinite(v)) or np.abs(v[:3]).max() > MAX_COORD_M or abs(stamp) > MAX_TIME_S \
            or np.abs(v[3:7]).max() > 2:
        return None
    n = float(np.linalg.norm(v[3:7]))
    if abs(n - 1.0) > MAX_QUAT_NORM_ERROR:
        return None
    w, x, y, z = v[3:7] / n
    return np.concatenate([v[:3], quat_to_rpy(w, x, y, z)])


MAX_FIT_POINTS = 200_000
"""Candidate points :func:`fit_plane` keeps, drawn evenly at random from a larger cloud."""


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
    if len(cand) > MAX_FIT_POINTS:  # a plane needs no more: memory and time stay bounded for any cloud
        cand = cand[np.sort(rng.choice(len(cand), MAX_FIT_POINTS, replace=False))]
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
    nrm = np.linalg.svd(inl - centroid, full_matrices=False)[2][2]  # (3, 3) Vt only, never an N x N U
    nrm = nrm * np.sign(nrm[2])
    return nrm, float(-nrm @ centroid), best_n / len(cand)


REORDER_SCANS = 8
"""Scans held back to put a bag's lidar messages in stamp order: a scan that arrives later than
this many newer ones is skipped and counted."""
REORDER_BYTES = 128 << 20
"""...and no more points than this held back (huge clouds are fused in arrival order)."""
BYTES_PER_MESSAGE_BYTE = 5.0
"""Peak memory of decoding and fusing one lidar message, per byte of the message (measured by
``tools/bench_bags.py``: 5 M points, 110 MB, peak 0.93 GB)."""
BASE_BYTES = 450 << 20
"""The process itself: Python, numpy, numba's kernels, open3d."""
PEEK_SCANS = 5
"""The first scans the mount and the model are told from."""


@dataclass(eq=False)
class BagStream:
    """An open bag's scans, one at a time in stamp order (only :data:`REORDER_SCANS` held at once,
    so memory does not grow with the bag), with the trajectory and sensor known before the first.
    ``summary`` is complete once the scans have been iterated."""

    trajectory: Trajectory
    sensor: SensorConfig
    summary: BagSummary
    first: list[Scan]
    rest: Iterator[Scan]

    def __iter__(self) -> Iterator[Scan]:
        yield from self.first
        self.first = []
        yield from self.rest


def read_bag(paths, *, lidar_topic: str | None = None, pose_topic: str | None = None, pose_source: str = "auto",
             sensor_height: float | None = None, progress=None, max_scans: int | None = None,
             lidar_model: str | None = None) -> BagData:
    """Scans, poses and sensor of one or more bags (all of them used, or refused): every scan, or
    with ``max_scans`` an even sample of at most that many (the others are never decoded). A message
    that is damaged, undecodable, non-finite or out of range is skipped and counted by topic and index.
    ``lidar_model`` names the model where the recording cannot tell it (see
    :func:`gapperc.sensors.models.detect_from_packets`; a cloud's model by its name)."""
    with open_bag(paths, lidar_topic=lidar_topic, pose_topic=pose_topic, pose_source=pose_source,
                  sensor_height=sensor_height, progress=progress, max_scans=max_scans,
                  lidar_model=lidar_model) as stream:
        scans = list(stream)
    return BagData(scans, stream.trajectory, stream.sensor, stream.summary)


@contextlib.contextmanager
def open_bag(paths, *, lidar_topic: str | None = None, pose_topic: str | None = None, pose_source: str = "auto",
             sensor_height: float | None = None, progress=None, max_scans: int | None = None,
             lidar_model: str | None = None) -> Iterator[BagStream]:
    """:func:`read_bag` as a stream: a first pass reads everything but the lidar's payloads (poses,
    transforms, gimbal angles, the lidar messages' stamps); the scans are then decoded one by one as
    the caller iterates."""
    summary = BagSummary()
    named = None if lidar_model is None else find_model(lidar_model).name
    with BagSet(paths, warn=summary.warn) as bags:
        survey = _survey(bags, lidar_topic, pose_topic, pose_source, summary, named)
        _fits_in_memory(survey)
        step = max(1, -(-survey.lidar_messages // max_scans)) if max_scans else 1
        gen = _scans(bags, survey, summary, progress, step)
        first = list(itertools.islice(gen, PEEK_SCANS))
        if not first:
            raise BagError(f"{summary.lidar_topic}: no usable scans ({_why(summary)})")
        yield _assemble(first, gen, survey, sensor_height, summary)


@dataclass(eq=False)
class _Survey:
    """What the first pass found: the connections, the poses, transforms and gimbal angles, and the
    lidar messages' header stamps (read from the first bytes, the payload never decoded)."""

    lidar: object
    source: object
    pose_topic: str | None
    kind: str
    wanted: list
    named: str | None = None
    """The model the user named, if any."""
    lidar_messages: int = 0
    largest: int = 0
    """Bytes of the largest lidar message."""
    lidar_stamps: list = field(default_factory=list)
    pose_t: list = field(default_factory=list)
    poses: list = field(default_factory=list)
    gimbal_t: list = field(default_factory=list)
    gimbal: list = field(default_factory=list)
    statics: dict = field(default_factory=dict)


def _survey(bags: BagSet, lidar_topic, pose_topic, pose_source, summary: BagSummary, named: str | None) -> _Survey:
    """Every message :func:`read_bag` uses but the lidar's, checked where it enters; the damaged ones
    counted. The lidar messages are counted, their stamps read and repeats found."""
    conns = bags.connections
    lidar = _pick_lidar(conns, lidar_topic)
    summary.lidar_topic = lidar.topic
    pose_topic_name, kind = _pick_pose(conns, pose_topic, pose_source)
    summary.pose_source = kind if pose_topic_name is None else f"{kind}:{pose_topic_name}"
    used = {lidar.topic, f"{lidar.topic}{NO_RETURN_SUFFIX}", "/tf_static", "/joint_states"} | {pose_topic_name}
    wanted = [c for c in conns if c.topic in used]
    sv = _Survey(lidar, LIDAR_SOURCES[lidar.msgtype](named), pose_topic_name, kind, wanted, named=named)
    for s in bags.storages:  # every bag named is used, or refused
        if not any(c.topic in used for c in s.connections):
            raise BagError(f"{s.path}: holds none of the topics this conversion reads "
                           f"({', '.join(sorted(t for t in used if t))}); leave it out or convert it on its own")
    index: dict[str, int] = {}
    pose_k, gimbal_k, stamp_k = [], [], []  # the message index of each, for warnings
    seen: set[tuple[str, int, int, int]] = set()  # (topic, t_ns, size, crc-32) of every message read
    repeats: dict[str, int] = {}
    for conn, t_ns, raw in bags.messages(sv.wanted):
        k = index[conn.topic] = index.get(conn.topic, -1) + 1
        key = (conn.topic, t_ns, len(raw), zlib.crc32(raw))
        if key in seen:
            repeats[conn.topic] = repeats.get(conn.topic, 0) + 1
        seen.add(key)
        if conn.topic == lidar.topic:
            sv.lidar_messages += 1
            sv.largest = max(sv.largest, len(raw))
            t = C.raw_header_s(raw, conn.encoding)
            if t is not None and np.isfinite(t) and abs(t) <= MAX_TIME_S:
                sv.lidar_stamps.append(t)
                stamp_k.append(k)
            continue
        if conn.topic.endswith(NO_RETURN_SUFFIX):
            continue
        try:
            if not bags.intact(conn, t_ns, raw):
                raise BagError("checksum mismatch (damaged in the file)")
            msg = bags.deserialize(raw, conn)
            if conn.topic == pose_topic_name and kind == "odom":
                t = C.header_s(msg.header)
                p6 = _pose6(msg.pose.pose.position, msg.pose.pose.orientation, t)
                if p6 is None:
                    raise BagError("non-finite or out-of-range pose or stamp, or a quaternion that is no rotation")
                sv.pose_t.append(t)
                sv.poses.append(p6)
                pose_k.append(k)
            elif conn.topic == pose_topic_name and kind == "tf":
                for tr in msg.transforms:
                    if tr.child_frame_id == "base_link":
                        t = C.header_s(tr.header)
                        p6 = _pose6(tr.transform.translation, tr.transform.rotation, t)
                        if p6 is None:
                            raise BagError("non-finite or out-of-range transform to base_link")
                        sv.pose_t.append(t)
                        sv.poses.append(p6)
                        pose_k.append(k)
            elif conn.topic == "/tf_static":
                for tr in msg.transforms:
                    if _pose6(tr.transform.translation, tr.transform.rotation, 0.0) is None:
                        raise BagError(f"non-finite or out-of-range transform {tr.header.frame_id} -> "
                                       f"{tr.child_frame_id}")
                    sv.statics[(tr.header.frame_id, tr.child_frame_id)] = tr.transform
            elif conn.topic == "/joint_states" and "gimbal" in list(msg.name):
                t, a = C.header_s(msg.header), float(np.asarray(msg.position)[list(msg.name).index("gimbal")])
                if not (np.isfinite(t) and np.isfinite(a) and abs(t) <= MAX_TIME_S):
                    raise BagError("non-finite gimbal angle or stamp")
                sv.gimbal_t.append(t)
                sv.gimbal.append(a)
                gimbal_k.append(k)
        except (BagError, ValueError, TypeError, IndexError, KeyError, AttributeError, OverflowError) as err:
            summary.skip(conn.topic, k, str(err) if isinstance(err, BagError) else f"malformed ({type(err).__name__})")
    if repeats:
        summary.warn("messages that repeat an earlier one (same topic, time and bytes), used as recorded: "
                     + ", ".join(f"{n} x {t}" for t, n in sorted(repeats.items())))
    keep = _in_span(sv.lidar_stamps, stamp_k, lidar.topic, BagSummary())  # counted when the scan is decoded
    sv.lidar_stamps = list(np.asarray(sv.lidar_stamps)[keep])
    keep = _in_span(sv.pose_t, pose_k, pose_topic_name, summary)
    keep[keep] &= _no_spikes(np.asarray(sv.pose_t)[keep], np.asarray(sv.poses).reshape(-1, 6)[keep, :3],
                             np.asarray(pose_k, int)[keep], pose_topic_name, summary)
    sv.pose_t, sv.poses = [t for t, ok in zip(sv.pose_t, keep) if ok], [p for p, ok in zip(sv.poses, keep) if ok]
    keep = _in_span(sv.gimbal_t, gimbal_k, "/joint_states", summary)
    keep[keep] &= _on_the_line(np.asarray(sv.gimbal_t)[keep], np.asarray(sv.gimbal)[keep],
                               np.asarray(gimbal_k, int)[keep], summary)
    sv.gimbal_t, sv.gimbal = ([t for t, ok in zip(sv.gimbal_t, keep) if ok],
                              [a for a, ok in zip(sv.gimbal, keep) if ok])
    return sv


def available_memory() -> int:
    """Bytes this machine can still give a process (MemAvailable; free pages where there is none)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def _fits_in_memory(sv: _Survey) -> None:
    """Refuse, before any scan is decoded, a bag whose largest lidar message would need more memory
    to decode and fuse than the machine has free (the estimate is the refusal's)."""
    need = BASE_BYTES + BYTES_PER_MESSAGE_BYTE * sv.largest
    have = available_memory()
    if need > have:
        raise BagError(f"{sv.lidar.topic}: its largest message ({sv.largest / 2**20:.0f} MB) needs about "
                       f"{need / 2**30:.1f} GB to convert, and this machine has {have / 2**30:.1f} GB free")


def _scans(bags: BagSet, sv: _Survey, summary: BagSummary, progress, step: int) -> Iterator[Scan]:
    """The second pass: each lidar message (every ``step``-th) decoded into a Scan, checked, put in
    stamp order through a small buffer and given its no-return beams."""
    lidar, source = sv.lidar, sv.source
    mid = float(np.median(sv.lidar_stamps)) if sv.lidar_stamps else None
    pending: list[tuple[float, int, Scan]] = []  # a heap by stamp
    no_returns: dict[tuple[int, int], np.ndarray] = {}
    index: dict[str, int] = {}
    model_error, emitted, last = None, 0, -np.inf

    def release(scan: Scan) -> Scan:
        nr = no_returns.pop(_key(scan.stamp), None)
        while len(no_returns) > 4 * REORDER_SCANS:  # companions no scan claimed: the oldest go
            no_returns.pop(min(no_returns))
        return scan if nr is None else Scan(scan.stamp, scan.points, nr, scan.world)

    for conn, t_ns, raw in bags.messages([c for c in sv.wanted if c.topic in
                                          (lidar.topic, f"{lidar.topic}{NO_RETURN_SUFFIX}")]):
        k = index[conn.topic] = index.get(conn.topic, -1) + 1
        if conn.topic == lidar.topic:
            summary.messages += 1
            if k % step:
                continue
        try:
            if not bags.intact(conn, t_ns, raw):
                raise BagError("checksum mismatch (damaged in the file)")
            msg = bags.deserialize(raw, conn)
            del raw
            if conn.topic != lidar.topic:
                t = C.header_s(msg.header)
                if not (np.isfinite(t) and abs(t) <= MAX_TIME_S):
                    raise BagError(f"stamp {t} is not a time")
                no_returns[_key(t)] = C.cloud_points(msg)[0]
                continue
            if conn.msgtype != lidar.msgtype:
                raise BagError(f"of type {conn.msgtype}, not {lidar.msgtype} as in the first bag")
            scan = source.scan(msg, t_ns)
            del msg
            if not (np.isfinite(scan.stamp) and abs(scan.stamp) <= MAX_TIME_S):
                raise BagError(f"stamp {scan.stamp} is not a time")
            if mid is not None and abs(scan.stamp - mid) > MAX_BAG_SPAN_S:
                raise BagError("stamp more than a day from the topic's other stamps")
            if progress is not None:
                progress(1)
        except LidarModelError as err:
            model_error = model_error or err
            summary.skip(conn.topic, k, str(err))
            continue
        except (BagError, ValueError, TypeError, IndexError, KeyError, AttributeError, OverflowError) as err:
            summary.skip(conn.topic, k, str(err) if isinstance(err, BagError) else f"malformed ({type(err).__name__})")
            continue
        if scan.stamp < last:
            summary.skip(conn.topic, k, f"arrives after {REORDER_SCANS} newer scans (out of stamp order)")
            continue
        heapq.heappush(pending, (scan.stamp, k, scan))
        held = sum(p[2].points.nbytes for p in pending)
        while len(pending) > REORDER_SCANS or (len(pending) > 1 and held > REORDER_BYTES):
            last, _, out = heapq.heappop(pending)
            held -= out.points.nbytes
            emitted += 1
            yield release(out)
    while pending:
        _, _, out = heapq.heappop(pending)
        emitted += 1
        yield release(out)
    if model_error is not None and not emitted:
        raise model_error
    summary.scans = emitted
    if getattr(source, "untimed", 0):
        summary.warn(f"{lidar.topic}: {source.untimed} cloud(s) carry no per-point time "
                     f"({', '.join(C.TIME_FIELDS)}); fused without de-skew")


def _said_of_the_model(model, named: str | None, summary: BagSummary) -> None:
    """What the packets could not tell of the model, and a named model they contradict."""
    if named is not None and named != model.name:
        summary.warn(f"--lidar-model {named}, but the packets are a {model.name}'s: decoded as a {model.name}")
    shared = AMBIGUOUS.get(model.factory_id, ())
    if shared and named is None:
        summary.assume(f"product id 0x{model.factory_id:02x} is a {' or a '.join(shared)}: decoded as a {model.name} "
                       "(name it with --lidar-model)")
    if model.factory_id is None:
        summary.assume(f"a {model.name} (its status stream says so, or --lidar-model), decoded with gapperc's nominal "
                       "table: its per-unit calibration is not read")


def _assemble(first: list[Scan], rest: Iterator[Scan], sv: _Survey, sensor_height, summary: BagSummary) -> BagStream:
    """The stream with its trajectory and mount, told from the survey and the first scans."""
    source = sv.source
    if isinstance(source, VelodyneScanSource) and source.model is not None:
        summary.lidar_model, summary.return_mode = source.model.name, source.return_mode
        _said_of_the_model(source.model, sv.named, summary)
    elif sv.named is not None:
        summary.lidar_model = sv.named
    else:
        model = cloud_model(first)
        summary.lidar_model = model.name if model is not None else ""
    if sv.pose_topic is not None and not sv.poses:
        raise BagError(f"pose source {summary.pose_source} never arrives in the bag ({_why(summary)})")
    if sensor_height is not None and len(sv.gimbal) >= 2:
        summary.warn(f"--sensor-height {sensor_height} m is the gimbal's height above base_link here")
    sensor = _sensor(sv.statics, sv.gimbal_t, sv.gimbal, first, sensor_height, sv.pose_topic is None, summary)
    sensor = replace(sensor, **_recorded_sensor(sv.lidar_stamps, summary))
    if sv.pose_topic is None:
        traj = Trajectory.static((0.0, 0.0, 0.0))
    else:
        order = np.argsort(sv.pose_t, kind="stable")
        t, p = np.asarray(sv.pose_t)[order], np.asarray(sv.poses)[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        traj = Trajectory(t[keep], p[keep])
    return BagStream(traj, sensor, summary, first, rest)


def _in_span(stamps: list[float], index: list[int], topic: str, summary: BagSummary) -> np.ndarray:
    """(n,) bool: the stamps within MAX_BAG_SPAN_S of their topic's median; the others are counted
    as skipped (a damaged stamp, decades off, would stretch the trajectory or add a stray grid)."""
    t = np.asarray(stamps, np.float64)
    if not len(t):
        return np.ones(0, bool)
    keep = np.abs(t - np.median(t)) <= MAX_BAG_SPAN_S
    for k in np.asarray(index)[~keep]:
        summary.skip(topic, int(k), "stamp more than a day from the topic's other stamps")
    return keep


MAX_SPEED_M_S = 50.0
"""A pose reached and left faster than this is a damaged one (no ground robot moves so)."""
GIMBAL_TOLERANCE_RAD = 0.3
"""How far a gimbal reading may lie off the constant-rate line fitted to the others."""


def _no_spikes(t: np.ndarray, xyz: np.ndarray, index: np.ndarray, topic: str, summary: BagSummary) -> np.ndarray:
    """(n,) bool: poses not reached and left at more than MAX_SPEED_M_S (a single damaged pose)."""
    keep = np.ones(len(t), bool)
    if len(t) < 3:
        return keep
    order = np.argsort(t, kind="stable")
    ts, ps = t[order], xyz[order]
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.linalg.norm(np.diff(ps, axis=0), axis=1) / np.maximum(np.diff(ts), 1e-3)
    spike = np.zeros(len(t), bool)
    spike[1:-1] = (v[:-1] > MAX_SPEED_M_S) & (v[1:] > MAX_SPEED_M_S)
    spike[0] = v[0] > MAX_SPEED_M_S and v[1] <= MAX_SPEED_M_S
    spike[-1] = v[-1] > MAX_SPEED_M_S and v[-2] <= MAX_SPEED_M_S
    keep[order[spike]] = False
    for k in index[~keep]:
        summary.skip(topic, int(k), f"a pose jump faster than {MAX_SPEED_M_S:.0f} m/s there and back")
    return keep


def _on_the_line(t: np.ndarray, a: np.ndarray, index: np.ndarray, summary: BagSummary) -> np.ndarray:
    """(n,) bool: gimbal readings within GIMBAL_TOLERANCE_RAD of the constant-rate line through the
    others (the median rate between readings and the median phase, robust to a few outliers; the
    mount is then fitted by least squares to the readings kept)."""
    keep = np.abs(a) <= 1e6
    if keep.sum() >= 3:
        order = np.argsort(t, kind="stable")
        ts, un = t[order], np.full(len(t), np.nan)
        un[keep[order]] = np.unwrap(a[order][keep[order]])
        good = keep[order]
        rate = np.median(np.diff(un[good]) / np.maximum(np.diff(ts[good]), 1e-9))
        phase = np.median(un[good] - rate * ts[good])
        off = np.abs(un - (rate * ts + phase))
        keep[order] &= ~(off > GIMBAL_TOLERANCE_RAD)
    for k in index[~keep]:
        summary.skip("/joint_states", int(k), "a gimbal angle off the constant-rate line of the others")
    return keep


def _key(t: float) -> tuple[int, int]:
    ns = int(round(t * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def _why(summary: BagSummary) -> str:
    return "; ".join(summary.lines()) or "none in the bag"


NO_RETURN_SUFFIX = "/no_return"
"""The companion topic of a lidar topic that holds the beams that returned nothing (unit
directions, intensity 0): never fused as returns."""


def _pick_lidar(conns, topic):
    if topic is not None:
        c = next((c for c in conns if c.topic == topic), None)
        if c is None:
            raise BagError(f"no topic {topic!r} in the bag (topics: {', '.join(sorted({c.topic for c in conns}))})")
        if topic.endswith(NO_RETURN_SUFFIX):
            raise BagError(f"{topic} holds the directions of beams that returned nothing, not returns; "
                           f"use {topic[:-len(NO_RETURN_SUFFIX)] or '/'} (its no-return beams are read with it)")
        if c.msgtype not in LIDAR_SOURCES:
            raise BagError(f"{topic}: unknown lidar message type {c.msgtype} (known: {', '.join(LIDAR_SOURCES)})")
        return c
    cands = [c for c in conns if c.msgtype in LIDAR_SOURCES and not c.topic.endswith(NO_RETURN_SUFFIX)]
    if not cands:
        raise BagError("the bag has no lidar topic (PointCloud2 or VelodyneScan); topics: "
                       + ", ".join(f"{c.topic} [{c.msgtype}]" for c in conns))
    cands.sort(key=lambda c: PREFERRED_LIDAR.index(c.topic) if c.topic in PREFERRED_LIDAR else 99)
    return cands[0]


POSE_TYPES = {"nav_msgs/msg/Odometry": "odom", "tf2_msgs/msg/TFMessage": "tf"}


def _pick_pose(conns, topic, kind) -> tuple[str | None, str]:
    """The pose topic and its kind (odom, tf), or (None, "none") for a static sensor."""
    if kind not in values(PoseSource):
        raise BagError(f"pose source must be one of {', '.join(values(PoseSource))}, got {kind!r}")
    if kind == "none":
        return None, "none"
    if topic is not None:
        c = next((c for c in conns if c.topic == topic), None)
        if c is None:
            raise BagError(f"no pose topic {topic!r} in the bag")
        if c.msgtype not in POSE_TYPES:
            raise BagError(f"pose topic {topic} is {c.msgtype}; poses come from {' or '.join(POSE_TYPES)}")
        return c.topic, POSE_TYPES[c.msgtype]
    odoms = sorted({c.topic for c in conns if c.msgtype == "nav_msgs/msg/Odometry"},
                   key=lambda t: PREFERRED_POSE.index(t) if t in PREFERRED_POSE else 99)
    if kind in ("auto", "odom") and odoms:
        return odoms[0], "odom"
    if kind in ("auto", "tf") and any(c.topic == "/tf" for c in conns):
        return "/tf", "tf"
    if kind != "auto":
        raise BagError(f"the bag has no {kind} pose source")
    return None, "none"


def _recorded_sensor(stamps: list[float], summary: BagSummary) -> dict:
    """SensorConfig fields the recording itself gives: model, return mode, and the spin rate from
    the revolutions' stamps (one scan a revolution)."""
    out = {}
    if summary.lidar_model:
        out["model"] = summary.lidar_model
    if summary.return_mode:
        out["return_mode"] = summary.return_mode
    steps = np.diff(np.sort(np.asarray(stamps, np.float64)))
    steps = steps[steps > 0]
    if len(steps):
        rpm = 60.0 / float(np.median(steps))
        if RPM_RANGE[0] <= rpm <= RPM_RANGE[1]:
            out["rpm"] = round(rpm, 1)
    return out


DEFAULT_MOUNT_HEIGHT_M = SensorConfig().mount_xyz[2]


def _sensor(statics, gimbal_t, gimbal, scans, sensor_height, static, summary: BagSummary) -> SensorConfig:
    """The mount: the tilt from ``/tf_static`` (``lidar_mount`` → ``velodyne``) and the height from
    ``--sensor-height``, a static ``base_link`` → ``lidar_mount``/``velodyne`` transform, or (a static
    sensor) the floor fitted under it. What was assumed for want of them is said in ``summary``."""
    tilt = 0.0
    tr = statics.get(("lidar_mount", "velodyne"))
    if tr is not None:
        q = tr.rotation
        tilt = float(np.rad2deg(quat_to_rpy(q.w, q.x, q.y, q.z)[1]))
    else:
        summary.assume("no /tf_static lidar_mount -> velodyne: the puck untilted (tilt 0°)")
    mounted = statics.get(("base_link", "lidar_mount")) or statics.get(("base_link", "velodyne"))
    height = sensor_height if sensor_height is not None else (
        float(mounted.translation.z) if mounted is not None else None)
    if len(gimbal) >= 2:
        t, a = np.asarray(gimbal_t), np.unwrap(np.asarray(gimbal))
        rate, phase = np.polyfit(t, a, 1)
        if height is None:
            summary.assume(f"no --sensor-height or /tf_static base_link -> lidar_mount: the gimbal "
                           f"{DEFAULT_MOUNT_HEIGHT_M} m above base_link")
        return SensorConfig(tilt_deg=tilt, gimbal_rev_s=float(rate / (2 * np.pi)), gimbal_phase=float(phase),
                            mount_xyz=(0.0, 0.0, DEFAULT_MOUNT_HEIGHT_M if height is None else height))
    if static:
        h = height
        if h is None:  # put base_link on the ground plane under the sensor
            try:
                _, h, _ = fit_plane(np.concatenate([s.xyz for s in scans[:5]]).astype(np.float64), side="below")
                summary.assume(f"static sensor, no --sensor-height: base_link put on the floor fitted {h:.2f} m "
                               "below the sensor")
            except BagError:
                h = 0.0
                summary.assume("static sensor, no --sensor-height and no floor below it: base_link at the sensor")
        return SensorConfig(tilt_deg=tilt, gimbal_rev_s=0.0, mount_xyz=(0.0, 0.0, float(h)), range_min=0.0)
    default = SensorConfig()
    summary.assume(f"no /joint_states gimbal angles: gapperc's gimbal ({default.gimbal_rev_s} rev/s from "
                   f"phase {default.gimbal_phase})")
    if height is None:
        summary.assume(f"no --sensor-height or /tf_static base_link -> lidar_mount: the gimbal "
                       f"{DEFAULT_MOUNT_HEIGHT_M} m above base_link")
    return SensorConfig(tilt_deg=tilt, mount_xyz=(0.0, 0.0, DEFAULT_MOUNT_HEIGHT_M if height is None else height))


def bag_to_grid(paths, out: str | os.PathLike, *, lidar_topic=None, pose_topic=None, pose_source="auto",
                sensor_height=None, clouds_out=None, bag_out=None, storage="mcap", preview=True, overwrite=False,
                progress=None, lidar_model=None) -> BagGrids:
    """Fuse a bag's scans into grids at the pose of each scan's end; write ``out`` (.npz) and the
    optional extras. Every output is checked before the bag is read: none may be an input, and an
    existing one is replaced only with ``overwrite`` (a bag never). Returns the summary and the grids."""
    from gapperc.files import atomic_output, claim_output, claim_outputs
    from gapperc.sensors.scan import write_cloud

    paths = [Path(p) for p in paths]
    out = Path(out)
    claim_outputs([out, *([out.with_suffix(".png")] if preview else [])], inputs=paths, overwrite=overwrite)
    if clouds_out is not None:
        claim_output(clouds_out, inputs=paths, overwrite=overwrite, folder=True, what="--clouds-out")
    if bag_out is not None:
        claim_output(bag_out, inputs=paths, overwrite=False, folder=True, what="--bag-out (a bag is never overwritten)")
    written = []
    with open_bag(paths, lidar_topic=lidar_topic, pose_topic=pose_topic, pose_source=pose_source,
                  sensor_height=sensor_height, progress=progress, lidar_model=lidar_model) as stream, \
            contextlib.ExitStack() as outputs:
        tmp = outputs.enter_context(atomic_output(out))
        folder = outputs.enter_context(atomic_output(clouds_out, folder=True)) if clouds_out is not None else None
        traj, sensor, summary = stream.trajectory, stream.sensor, stream.summary

        def keep_cloud(i, s):
            write_cloud(s.xyz, s.points["intensity"], folder / f"scan_{i:05d}.pcd")
            written.append(Path(clouds_out) / f"scan_{i:05d}.pcd")

        fused = fuse_scans(stream, traj, sensor=sensor, each=keep_cloud if folder is not None else None)
        states, times = fused.states, fused.times
        if fused.stats["rejected_non_finite"]:
            summary.warn(f"{fused.stats['rejected_non_finite']} non-finite points rejected")
        if fused.stats["rejected_out_of_range"]:
            summary.warn(f"{fused.stats['rejected_out_of_range']} points rejected: farther than "
                         f"{MAX_POINT_RANGE_M:.0f} m, or timed outside their scan")
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **grids_arrays(fused))
        if bag_out is not None:
            written.append(_copy_with_grids(paths, bag_out, storage, times, states, summary))
    written.insert(0, out)
    if preview:
        from gapperc.render import write_strip

        written += write_strip(states, out.with_suffix(""), times=times)
    return BagGrids(states, times, sensor, summary, written)


def _copy_with_grids(paths, bag_out, storage, times, states, summary: BagSummary) -> Path:
    """Every message of the bags that decodes and that the target store can hold, plus
    ``/grid/bag_to_grid``; what is left out is counted in ``summary``."""
    from gapperc.bags.writer import BagWriter

    left_out: dict[str, int] = {}
    # damage was reported when the bags were read
    with BagSet(paths, warn=lambda text: None) as bags, BagWriter(bag_out, storage=storage) as bag:
        for conn, t_ns, raw in bags.messages(bags.connections):
            try:
                if not bags.intact(conn, t_ns, raw):
                    raise BagError("checksum mismatch")
                msg = bags.deserialize(raw, conn)
            except BagError:
                left_out[conn.topic] = left_out.get(conn.topic, 0) + 1
                continue
            try:
                bag.write(conn.topic, conn.msgtype, msg, t_ns)
            except BagError:  # the disk: the copy is removed
                raise
            except Exception:  # noqa: BLE001  a type the target store lacks
                left_out[conn.topic] = left_out.get(conn.topic, 0) + 1
        for t, st in zip(times, states):
            bag.write("/grid/bag_to_grid", "nav_msgs/msg/OccupancyGrid", C.grid_msg(bag.ts, st, C.to_ns(t)), C.to_ns(t))
    if left_out:
        summary.warn("--bag-out left out " + ", ".join(f"{n} x {t}" for t, n in sorted(left_out.items()))
                     + " (damaged, undecodable, or of a type the target storage cannot hold)")
    return Path(bag_out)


__all__ = ["bag_to_grid", "fit_plane", "read_bag"]

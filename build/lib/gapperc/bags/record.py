"""Episodes as bags: the robot drives through a doorway (scripted gap behaviour by default) with
the simulated lidar and perception stack running, every topic written with its standard type.

Topics: ``/velodyne_points`` (PointCloud2, XYZIRT per revolution, frame ``velodyne``, stamped at
the revolution start), ``/velodyne_points/no_return`` (the same revolution's beams that returned
nothing: x, y, z their unit direction, intensity 0; a separate topic so viewers never draw them
as points, and mappers can clear along them), ``/tf`` (``odom`` → ``base_link`` believed,
``base_link`` → ``lidar_mount`` with the gimbal angle), ``/tf_static`` (``map`` → ``odom`` identity, ``lidar_mount`` →
``velodyne`` tilt), ``/joint_states`` (``gimbal``), ``/odom`` (believed) and
``/ground_truth/odom`` (true) as Odometry, ``/cmd_vel`` (Twist), ``/grid/perceived`` and
``/grid/ground_truth`` (OccupancyGrid, robot-centric in ``base_link``), ``/markers``
(MarkerArray), ``/labels`` (``gapperc_msgs/msg/Labels``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gapperc import robot
from gapperc.bags import convert as C
from gapperc.bags.types import BagError
from gapperc.bags.writer import BagWriter
from gapperc.grid import tau_label
from gapperc.perception import PerceptionStack, ground_truth_grids
from gapperc.sensors import LidarSimulator, SensorConfig, Trajectory, drifted, odometry_preset, preset
from gapperc.sim.labels import aux_labels
from gapperc.sim.physics import CONTROL_DT, RobotSim
from gapperc.sim.scripted import Context, scripted_gap
from gapperc.world.world import World

MAX_EPISODE_S = 3600.0
"""Longest episode ``record`` rolls out, s (its grids are kept in memory for the summary)."""

TOPICS = {
    "cloud": ("/velodyne_points", "sensor_msgs/msg/PointCloud2"),
    "no_return": ("/velodyne_points/no_return", "sensor_msgs/msg/PointCloud2"),
    "tf": ("/tf", "tf2_msgs/msg/TFMessage"),
    "tf_static": ("/tf_static", "tf2_msgs/msg/TFMessage"),
    "joints": ("/joint_states", "sensor_msgs/msg/JointState"),
    "odom": ("/odom", "nav_msgs/msg/Odometry"),
    "gt_odom": ("/ground_truth/odom", "nav_msgs/msg/Odometry"),
    "cmd": ("/cmd_vel", "geometry_msgs/msg/Twist"),
    "grid": ("/grid/perceived", "nav_msgs/msg/OccupancyGrid"),
    "gt_grid": ("/grid/ground_truth", "nav_msgs/msg/OccupancyGrid"),
    "markers": ("/markers", "visualization_msgs/msg/MarkerArray"),
    "labels": ("/labels", "gapperc_msgs/msg/Labels"),
}


@dataclass(frozen=True, eq=False)
class RecordedEpisode:
    """What :func:`record_episode` wrote: the bag's ``path``, its ``steps`` of 0.1 s, the grids the
    simulation saw at each step's end ``times`` (T,): ``perceived`` (T, 80, 80) three-state and
    ``ground_truth`` (T, 80, 80), and the marker the robot was heading for at the end."""

    path: Path
    steps: int
    times: np.ndarray
    perceived: np.ndarray
    ground_truth: np.ndarray
    reached: str


def _write(bag, key, msg, t):
    topic, msgtype = TOPICS[key]
    bag.write(topic, msgtype, msg, C.to_ns(t))


def record_episode(world: World, out: str | Path, *, storage: str = "mcap", distro: str = "humble",
                   seconds: float = 15.0, noise: str = "default", odometry: str = "none", seed: int = 0,
                   start=None, warmup: int = 5, progress=None) -> RecordedEpisode:
    """Roll out one episode of the scripted gap behaviour and write it as a bag at ``out``.
    Returns a summary with the in-simulation grids (``perceived`` three-state, ``ground_truth``)."""
    if not (np.isfinite(seconds) and 0 < seconds <= MAX_EPISODE_S):
        raise BagError(f"an episode lasts 0-{MAX_EPISODE_S:.0f} s, got {seconds}")
    sensor = SensorConfig()
    rng = np.random.default_rng(seed)
    sim = RobotSim(world, seed=seed)
    if start is None:
        start = robot.start_pose(world.meta.markers, world.meta.normal)
    sim.reset(start)
    lidar = LidarSimulator(world, sensor, preset(noise), seed=seed, threads=1)
    stack = PerceptionStack(sensor=sensor)
    odo = odometry_preset(odometry)
    drift_dir = rng.uniform(-np.pi, np.pi)
    travelled = 0.0

    def believed(p6, dist):
        return drifted(p6, odo, dist, drift_dir)

    perceived, truth, times = [], [], []
    with BagWriter(out, storage=storage, distro=distro) as bag:
        ts = bag.ts
        tilt = np.deg2rad(sensor.tilt_deg)
        _write(bag, "tf_static", C.tf_msg(ts, [C.transform_msg(ts, "map", "odom", [0, 0, 0], [0, 0, 0], 0),
                                               C.transform_msg(ts, "lidar_mount", "velodyne", [0, 0, 0],
                                                               [0, tilt, 0], 0)]), 0.0)
        _write(bag, "markers", C.markers_msg(ts, np.asarray(world.meta.markers), 0), 0.0)
        pose_prev = sim.pose6()
        target = 0
        n_steps = warmup + int(round(seconds / CONTROL_DT))
        for k in range(n_steps):
            t0, t1 = k * CONTROL_DT, (k + 1) * CONTROL_DT
            if k >= warmup:
                ctx = Context(world, sim.pose2d(), np.asarray(world.meta.markers[3])[:2])
                a = scripted_gap(None, ctx)
                v, w = a[0] * sim.drive.v_max, a[1] * sim.drive.w_max
                sim.step(v, w)
            else:
                v = w = 0.0
            pose = sim.pose6()
            d_prev = travelled
            travelled += float(np.linalg.norm(pose[:2] - pose_prev[:2]))
            true_traj = Trajectory(np.array([t0, t1]), np.stack([pose_prev, pose]))
            bel = Trajectory(np.array([t0, t1]), np.stack([believed(pose_prev, d_prev), believed(pose, travelled)]))
            scan = lidar.scan(true_traj, t0, t1)
            stack.update(scan, bel)
            b_now = believed(pose, travelled)
            states = stack.states(bel.pose2d(np.array([scan.end])))[0]
            gt = ground_truth_grids(world, true_traj.pose2d(np.array([scan.end])))[0]
            perceived.append(states)
            truth.append(gt)
            times.append(t1)
            mk = np.asarray(world.meta.markers)
            while target < 3 and np.hypot(*(pose[:2] - mk[target, :2])) < robot.MARKER_REACH_M:
                target += 1
            label = tau_label(target)
            gimbal = float(sensor.gimbal_angle(np.array([t1]))[0])
            if k == 0:
                _write(bag, "odom", C.odom_msg(ts, believed(pose_prev, 0.0), [0, 0], 0), t0)
                _write(bag, "gt_odom", C.odom_msg(ts, pose_prev, [0, 0], 0, frame="map"), t0)
            _write(bag, "cloud", C.cloud_msg(ts, scan.points, C.to_ns(t0)), t0)
            _write(bag, "no_return", C.cloud_msg(ts, scan.no_return, C.to_ns(t0)), t0)
            _write(bag, "odom", C.odom_msg(ts, b_now, [v, w], C.to_ns(t1)), t1)
            _write(bag, "gt_odom", C.odom_msg(ts, pose, [v, w], C.to_ns(t1), frame="map"), t1)
            _write(bag, "tf", C.tf_msg(ts, [C.transform_msg(ts, "odom", "base_link", b_now[:3], b_now[3:], C.to_ns(t1)),
                                            C.transform_msg(ts, "base_link", "lidar_mount", sensor.mount_xyz,
                                                            [0, 0, gimbal], C.to_ns(t1))]), t1)
            _write(bag, "joints", C.joint_msg(ts, ["gimbal"], [gimbal], C.to_ns(t1)), t1)
            _write(bag, "cmd", C.twist_msg(ts, v, w), t1)
            _write(bag, "grid", C.grid_msg(ts, states, C.to_ns(t1)), t1)
            _write(bag, "gt_grid", C.grid_msg(ts, gt, C.to_ns(t1)), t1)
            _write(bag, "labels", C.labels_msg(ts, label, label, aux_labels(world, pose[[0, 1, 5]]), f"m{target + 1}",
                                               C.to_ns(t1)), t1)
            pose_prev = pose
            if progress is not None:
                progress(1)
    return RecordedEpisode(bag.final, n_steps, np.array(times), np.array(perceived), np.array(truth), f"m{target + 1}")

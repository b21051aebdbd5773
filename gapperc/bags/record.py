"""Episodes as bags: the robot drives through a doorway (the selection environment, its gap
behaviour the scripted one) with the simulated lidar and perception stack running, every topic
written with its standard type.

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
from gapperc.perception import ground_truth_grids
from gapperc.sim.envs import BehaviourSelectionEnv
from gapperc.sim.grid_source import LidarGridSource, Revolution
from gapperc.sim.labels import aux_labels
from gapperc.sim.physics import CONTROL_DT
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
    """Roll out one episode and write it as a bag at ``out``: ``BehaviourSelectionEnv`` with the
    lidar grid source, τ its own label (the scripted gap behaviour from m2 to m3, a plain controller
    to m1 and m4), from ``start`` (default 1.5 m before m1, facing the gap) for ``seconds`` after
    ``warmup`` revolutions standing still, or until m4. Every revolution the source simulates and
    fuses is written with what the environment saw. Returns the in-simulation grids too."""
    if not (np.isfinite(seconds) and 0 < seconds <= MAX_EPISODE_S):
        raise BagError(f"an episode lasts 0-{MAX_EPISODE_S:.0f} s, got {seconds}")
    revolutions: list[Revolution] = []
    source = LidarGridSource(noise=noise, odometry=odometry, warmup=warmup, seed=seed, on_revolution=revolutions.append)
    env = BehaviourSelectionEnv(worlds=[world], grid_source=source, behaviour_stack="go_to_goal",
                                max_steps=int(round(seconds / CONTROL_DT)))
    start = robot.start_pose(world.meta.markers, world.meta.approach) if start is None else np.asarray(start, float)
    steps = []

    def write_pending(command, tau=None):
        """The revolutions the source fused since the last call, with the command that moved them."""
        for rev in revolutions:
            steps.append(_write_revolution(bag, world, source.sensor, rev, command, env.target, tau=tau,
                                           first=not steps))
            if progress is not None:
                progress(1)
        revolutions.clear()

    with BagWriter(out, storage=storage, distro=distro) as bag:
        _write_statics(bag, world, source.sensor)
        env.reset(seed=seed, options={"world_index": 0, "pose": start})
        write_pending(np.zeros(2))  # the warm-up, standing still
        done = False
        while not done:
            tau = tau_label(env.target)
            _, _, term, trunc, info = env.step(np.array([tau], np.float32))
            done = term or trunc
            write_pending(info["command"] * np.array([env.drive.v_max, env.drive.w_max]), tau)
    t, perceived, truth = (np.array(v) for v in zip(*steps))
    return RecordedEpisode(bag.final, len(steps), t, perceived, truth, f"m{env.target + 1}")


def _write_statics(bag, world: World, sensor) -> None:
    """``/tf_static`` (map → odom, the puck's tilt) and ``/markers``, at t = 0."""
    ts = bag.ts
    tilt = np.deg2rad(sensor.tilt_deg)
    _write(bag, "tf_static", C.tf_msg(ts, [C.transform_msg(ts, "map", "odom", [0, 0, 0], [0, 0, 0], 0),
                                           C.transform_msg(ts, "lidar_mount", "velodyne", [0, 0, 0],
                                                           [0, tilt, 0], 0)]), 0.0)
    _write(bag, "markers", C.markers_msg(ts, np.asarray(world.meta.markers), 0), 0.0)


def _write_revolution(bag, world: World, sensor, rev: Revolution, command, target: int, *, tau: float | None = None,
                      first: bool = False):
    """One revolution's topics: the clouds at its start; at its end the odometry (believed and
    true), the transforms, the gimbal, the command, both grids and the labels. Returns (end time,
    perceived three-state grid, ground-truth grid)."""
    ts, scan = bag.ts, rev.scan
    t0, t1 = scan.stamp, scan.stamp + CONTROL_DT
    ends = np.array([t0, t1])
    (b_prev, b_now), (p_prev, pose) = rev.believed.at(ends), rev.true.at(ends)
    v, w = map(float, command)
    gt = ground_truth_grids(world, rev.true.pose2d(np.array([scan.end])))[0]
    label = tau_label(target)
    gimbal = float(sensor.gimbal_angle(np.array([t1]))[0])
    if first:
        _write(bag, "odom", C.odom_msg(ts, b_prev, [0, 0], C.to_ns(t0)), t0)
        _write(bag, "gt_odom", C.odom_msg(ts, p_prev, [0, 0], C.to_ns(t0), frame="map"), t0)
    _write(bag, "cloud", C.cloud_msg(ts, scan.points, C.to_ns(t0)), t0)
    _write(bag, "no_return", C.cloud_msg(ts, scan.no_return, C.to_ns(t0)), t0)
    _write(bag, "odom", C.odom_msg(ts, b_now, [v, w], C.to_ns(t1)), t1)
    _write(bag, "gt_odom", C.odom_msg(ts, pose, [v, w], C.to_ns(t1), frame="map"), t1)
    _write(bag, "tf", C.tf_msg(ts, [C.transform_msg(ts, "odom", "base_link", b_now[:3], b_now[3:], C.to_ns(t1)),
                                    C.transform_msg(ts, "base_link", "lidar_mount", sensor.mount_xyz, [0, 0, gimbal],
                                                    C.to_ns(t1))]), t1)
    _write(bag, "joints", C.joint_msg(ts, ["gimbal"], [gimbal], C.to_ns(t1)), t1)
    _write(bag, "cmd", C.twist_msg(ts, v, w), t1)
    _write(bag, "grid", C.grid_msg(ts, rev.states, C.to_ns(t1)), t1)
    _write(bag, "gt_grid", C.grid_msg(ts, gt, C.to_ns(t1)), t1)
    _write(bag, "labels", C.labels_msg(ts, label if tau is None else tau, label, aux_labels(world, pose[[0, 1, 5]]),
                                       f"m{target + 1}", C.to_ns(t1)), t1)
    return t1, rev.states, gt

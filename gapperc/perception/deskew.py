"""De-skew: every point into ``map`` with the believed pose at its own firing time."""
from __future__ import annotations

import numpy as np

from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.kernels import NO_OFFSET, planar_frames
from gapperc.sensors.scan import Scan
from gapperc.sensors.trajectory import Trajectory, rpy_to_matrix


def sensor_frames(times: np.ndarray, trajectory: Trajectory, sensor: SensorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (n, 3, 3) and origins (n, 3) of the ``velodyne`` frame in ``map`` at ``times`` (n,)."""
    r_bv, o_bv = sensor.base_from_velodyne(times)
    pose = trajectory.at(times)
    r_wb = rpy_to_matrix(pose[:, 3:])
    return r_wb @ r_bv, pose[:, :3] + np.einsum("kij,kj->ki", r_wb, o_bv)


def _planar(cloud: np.ndarray, stamp: float, trajectory: Trajectory, sensor: SensorConfig, to_points: bool):
    """Fast path for planar trajectories (:func:`~gapperc.sensors.kernels.planar_frames`) on a
    POINT_DTYPE cloud."""
    return planar_frames(cloud["x"], cloud["y"], cloud["z"], NO_OFFSET, cloud["time"], float(stamp), trajectory.times,
                         trajectory.poses, sensor.tilt_matrix(), float(sensor.gimbal_phase),
                         2 * np.pi * float(sensor.gimbal_rev_s), np.asarray(sensor.mount_xyz, np.float64), to_points,
                         np.empty((len(cloud), 3)), np.empty((len(cloud), 3)))


def deskew(scan: Scan, trajectory: Trajectory, sensor: SensorConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points and no-return beams of ``scan`` in ``map``.

    Returns ``(points (n, 3), origins (n, 3), nr_dirs (m, 3), nr_origins (m, 3))``: each return and
    the sensor origin at its firing, each no-return beam's unit direction and origin. float64, m.
    """
    if trajectory.planar:
        return (*_planar(scan.points, scan.stamp, trajectory, sensor, True),
                *_planar(scan.no_return, scan.stamp, trajectory, sensor, False))
    t = scan.stamp + scan.points["time"].astype(np.float64)
    tn = scan.stamp + scan.no_return["time"].astype(np.float64)
    xyz = np.column_stack([scan.points["x"], scan.points["y"], scan.points["z"]]).astype(np.float64)
    dn = np.column_stack([scan.no_return["x"], scan.no_return["y"], scan.no_return["z"]]).astype(np.float64)
    r, o = sensor_frames(t, trajectory, sensor)
    rn, on = sensor_frames(tn, trajectory, sensor)
    return o + np.einsum("kij,kj->ki", r, xyz), o, np.einsum("kij,kj->ki", rn, dn), on

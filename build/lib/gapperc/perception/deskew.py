"""De-skew: every point into ``map`` with the believed pose at its own firing time."""
from __future__ import annotations

import numpy as np

from gapperc.sensors.kernels import NO_OFFSET, frames
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.scan import Scan
from gapperc.sensors.trajectory import Trajectory


def _to_map(cloud: np.ndarray, stamp: float, trajectory: Trajectory, sensor: SensorConfig, to_points: bool):
    """A POINT_DTYPE cloud's vectors and sensor origins in map (:func:`~gapperc.sensors.kernels.frames`)."""
    return frames(cloud["x"], cloud["y"], cloud["z"], NO_OFFSET, cloud["time"], float(stamp), trajectory.knots,
                  sensor.kernel_params, to_points, np.empty((len(cloud), 3)), np.empty((len(cloud), 3)))


def deskew(scan: Scan, trajectory: Trajectory,
           sensor: SensorConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points and no-return beams of ``scan`` in ``map``.

    Returns ``(points (n, 3), origins (n, 3), nr_dirs (m, 3), nr_origins (m, 3))``: each return and
    the sensor origin at its firing, each no-return beam's unit direction and origin. float64, m.
    """
    return (*_to_map(scan.points, scan.stamp, trajectory, sensor, True),
            *_to_map(scan.no_return, scan.stamp, trajectory, sensor, False))

"""The Velodyne VLP-16: laser table and firing timing (VLP-16 user manual, docs/paper.md)."""
from __future__ import annotations

import numpy as np

ELEVATION_DEG = np.array([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15], np.float64)
"""(16,) vertical angle of each laser, in firing order (laser id 0..15)."""
VERTICAL_OFFSET_M = np.array([11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1,
                              5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7, -11.2], np.float64) * 1e-3
"""(16,) vertical offset of each laser's origin along the sensor's z axis (manual, table 9-1), m."""
RING = np.argsort(np.argsort(ELEVATION_DEG)).astype(np.uint16)
"""(16,) ROS driver ring number of each laser id: 0 is the lowest beam."""
FIRING_DT_S = 2.304e-6
"""Time between consecutive laser firings."""
CYCLE_S = 55.296e-6
"""One 16-laser firing cycle, recharge included."""
RPM_RANGE = (300.0, 1200.0)
RETURN_MODES = ("strongest", "last", "dual")


def azimuth_step_deg(rpm: float) -> float:
    """Azimuth advanced per firing cycle, degrees (0.2° at 600 RPM)."""
    return rpm / 60.0 * 360.0 * CYCLE_S


def points_per_revolution(rpm: float) -> float:
    """Firings per full turn of the puck (single return): 16 lasers x cycles per turn."""
    return 16 * (60.0 / rpm) / CYCLE_S


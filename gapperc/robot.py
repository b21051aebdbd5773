"""The robot's fixed facts (BIA5 Titan ATR), shared by every stage. SI units."""
from __future__ import annotations

import numpy as np

LENGTH_M = 1.40
"""Body length along x."""
WIDTH_M = 0.78
"""Body width along y."""
HEIGHT_M = 0.50
"""Body (tracks and hull) height above ground."""
TOP_M = 0.95
"""Highest point of robot plus payload (the lidar gimbal); obstacles above this are ignored."""
MASS_KG = 90.0
MARKER_REACH_M = 0.5
"""Reaching a marker means coming within this distance of it."""

TRACK_WIDTH_M = 0.20
"""Width of each track module (the belt and its frame) at the robot's sides; the hull lies between."""
SPROCKET_RADIUS_M = 0.20
"""Radius of the belt's turn round the front and rear sprockets (the track modules' rounded ends), m."""
SPROCKET_X_M = LENGTH_M / 2 - SPROCKET_RADIUS_M
"""The sprockets' axles lie at x = ±this in base_link, m."""
HUB_PROTRUSION_M = 0.015
"""How far each sprocket's hub (its axle housing, fixed to the track frame) stands out of the track
module's side, m: the hubs are the robot's widest points, the belt's side lies this far inside."""
HUB_SIZE_M = 0.12
"""Side of a hub's square face, m."""

BODY_BOXES = np.array([
    [[-LENGTH_M / 2, -WIDTH_M / 2, 0.0], [LENGTH_M / 2, WIDTH_M / 2, HEIGHT_M]],
    [[-0.35, -0.30, HEIGHT_M], [0.35, 0.30, 0.75]],
])
"""(2, 2, 3) body and payload boxes (lo, hi) in base_link, m: what occludes the lidar. The first is the
envelope of the track modules, hubs and hull (the physics' hull, :mod:`gapperc.sim.model`)."""
BODY_BOXES.flags.writeable = False

FOOTPRINT = np.array([[LENGTH_M / 2, WIDTH_M / 2], [LENGTH_M / 2, -WIDTH_M / 2],
                      [-LENGTH_M / 2, -WIDTH_M / 2], [-LENGTH_M / 2, WIDTH_M / 2]])
"""(4, 2) corners of the body's outline in base_link, m (front left, front right, rear right, rear left)."""
FOOTPRINT.flags.writeable = False

START_BACK_M = 1.5
"""How far before its first marker an episode starts, m (docs/paper.md)."""


def start_pose(markers, direction, *, marker: int = 0, back_m: float = START_BACK_M) -> np.ndarray:
    """(3,) x, y, yaw: ``back_m`` before marker ``marker`` (0..3 = m1..m4) of ``markers`` (4, 3)
    along ``direction`` (3,), facing it: where the default drives and episodes start. Pass the
    world's approach (``DoorwayMeta.approach``: its normal unless a corridor comes in at an angle)."""
    n = np.asarray(direction, float)
    p = np.asarray(markers, float)[marker] - back_m * n
    return np.array([p[0], p[1], np.arctan2(n[1], n[0])])


def footprint_corners(pose) -> np.ndarray:
    """(..., 4, 2) map xy of the footprint's corners at ``pose`` (..., 3) x, y, yaw."""
    pose = np.asarray(pose, float)
    c, s = np.cos(pose[..., 2, None]), np.sin(pose[..., 2, None])
    fx, fy = FOOTPRINT[:, 0], FOOTPRINT[:, 1]
    return np.stack([pose[..., 0, None] + c * fx - s * fy, pose[..., 1, None] + s * fx + c * fy], axis=-1)

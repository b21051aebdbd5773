"""The robot-centric grid and the labels read with it, shared by every stage (docs/design.md).

``grid[r, c]`` (``GRID_SIZE`` square, ``GRID_RES`` cells) has its centre at
x = (GRID_CENTRE - r) * GRID_RES, y = (GRID_CENTRE - c) * GRID_RES in ``base_link``: row 0 is 4 m
ahead, column 0 is 4 m to the left, the robot's centre is the corner shared by cells 39 and 40.
0 = known free, 1 = unknown or occupied.
"""
from __future__ import annotations

import math

import numpy as np

GRID_SIZE = 80
"""Cells per side."""
GRID_RES = 0.1
"""Cell side, m."""
GRID_CENTRE = (GRID_SIZE - 1) / 2
"""39.5: the (fractional) row and column index of the robot's centre."""
GRID_HALF_M = GRID_SIZE * GRID_RES / 2
"""4 m: from the robot's centre to the grid's edge."""
CELL_X = ((GRID_CENTRE - np.arange(GRID_SIZE)) * GRID_RES).astype(np.float64)
"""(80,) x of row centres in base_link, m."""
CELL_Y = CELL_X.copy()
"""(80,) y of column centres in base_link, m."""


FREE, OCCUPIED, UNKNOWN = 0, 1, 2
"""The three states the perception stack keeps per cell (the policies see 0 for FREE, 1 otherwise)."""


def cell_of(x, y):
    """Fractional (row, column) of base_link points ``x``, ``y`` (m): the inverse of CELL_X, CELL_Y."""
    return GRID_CENTRE - np.asarray(x) / GRID_RES, GRID_CENTRE - np.asarray(y) / GRID_RES


TAU_TARGETS = (1, 2)
"""Marker indices (m2, m3) during which τ's label is 1: the gap behaviour's stretch."""
GAP_ENTRY, GAP_EXIT = TAU_TARGETS
"""World marker indices the gap behaviour works between: m2 (entrance) and m3 (exit)."""


def tau_label(target: int) -> float:
    """τ's label while the robot heads for marker ``target`` (0..3 = m1..m4)."""
    return float(target in TAU_TARGETS)


AUX_FIELDS = ("w", "m2_dist", "m2_angle", "m3_dist", "m3_angle")
"""The auxiliary labels (5,) float32: gap width, m, and the polar coordinates of m2 and m3."""
AUX_WIDTH = AUX_FIELDS.index("w")
AUX_DISTANCES = [AUX_FIELDS.index("m2_dist"), AUX_FIELDS.index("m3_dist")]
AUX_ANGLES = [AUX_FIELDS.index("m2_angle"), AUX_FIELDS.index("m3_angle")]


def wrap_angle(a):
    """Angles (numbers, numpy arrays or torch tensors) to [-pi, pi]: the angle of exp(i a), i.e.
    atan2(sin a, cos a)."""
    if type(a).__module__.startswith("torch"):
        import torch

        return torch.atan2(torch.sin(a), torch.cos(a))
    return np.angle(np.exp(1j * np.asarray(a)))


def wrap_scalar(a: float) -> float:
    """One angle to [-pi, pi] by ``math.remainder``: for the physics' and the reward's per-step
    scalars, without numpy's per-call cost (a few µs, 5-10 % of a ground-truth env step)."""
    return math.remainder(a, 2 * math.pi)

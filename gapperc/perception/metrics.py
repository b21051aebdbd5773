"""Perceived grids against ground truth at the same true pose: the numbers the sim-to-real
reports stand on. Grids follow docs/design.md; perceived grids come as three states
(FREE / OCCUPIED / UNKNOWN from :mod:`.mapper`), ground truth as 0 free / 1 occupied."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from gapperc import robot
from gapperc.grid import CELL_X, CELL_Y, FREE, GRID_RES, OCCUPIED, UNKNOWN
from gapperc.world.world import DoorwayMeta

BANDS_M = (0.0, 1.0, 2.0, 3.0, 4.0, math.inf)
"""Distance bands from the robot's centre, m."""
_DIST = np.hypot(CELL_X[:, None], CELL_Y[None, :])


@dataclass(frozen=True)
class Scores:
    """Agreement of one class on observed cells: ``n`` true cells, ``n_pred`` predicted."""

    iou: float
    precision: float
    recall: float
    f1: float
    n: int
    n_pred: int


def _div(a: float, b: float) -> float:
    return float(a / b) if b else float("nan")


def scores(pred: np.ndarray, truth: np.ndarray) -> Scores:
    """Scores of boolean masks ``pred`` against ``truth`` (same shape). NaN where undefined."""
    tp = int((pred & truth).sum())
    fp, fn = int((pred & ~truth).sum()), int((~pred & truth).sum())
    p, r = _div(tp, tp + fp), _div(tp, tp + fn)
    return Scores(_div(tp, tp + fp + fn), p, r, _div(2 * tp, 2 * tp + fp + fn), int(truth.sum()), int(pred.sum()))


def compare(states: np.ndarray, truth: np.ndarray, bands=BANDS_M) -> dict:
    """Perceived three-state grid (80, 80) against the ground-truth grid (80, 80).

    Occupied and free scores count observed (not UNKNOWN) cells only; ``unknown_fraction`` is over
    all cells. The same per distance band in ``by_band`` ("0-1 m", ...).
    """
    def one(mask):
        known = (states != UNKNOWN) & mask
        return {"occupied": asdict(scores((states == OCCUPIED) & known, (truth == 1) & known)),
                "free": asdict(scores((states == FREE) & known, (truth == 0) & known)),
                "unknown_fraction": _div(((states == UNKNOWN) & mask).sum(), mask.sum()),
                "cells": int(mask.sum())}

    out = one(np.ones(states.shape, bool))
    out["by_band"] = {f"{lo:g}-{hi:g} m": one((_DIST >= lo) & (_DIST < hi)) for lo, hi in zip(bands[:-1], bands[1:])}
    return out


@dataclass(frozen=True)
class GapReading:
    """The gap as a grid shows it. ``channel_cells`` free cells between the nearest blocking cells
    either side of the gap's axis in the wall's slab; ``open`` when that is at least
    ``floor(0.78 / 0.1) = 7`` cells (any gap of at least 0.80 m shows at least 7 whole free cells
    under the conservative ground-truth rule); ``cells_short`` how many cells it lacks."""

    channel_cells: int
    width_m: float
    open: bool
    cells_short: int


def gap_coordinates(pose: np.ndarray, meta: DoorwayMeta) -> tuple[np.ndarray, np.ndarray]:
    """Every cell centre of the grid at ``pose`` (3,) in the gap's frame, m, (80, 80) each: ``u``
    along the wall's normal from its mid-plane, ``v`` along the wall from the gap's centre."""
    x, y, yaw = pose
    bx, by = np.meshgrid(CELL_X, CELL_Y, indexing="ij")
    c, s = np.cos(yaw), np.sin(yaw)
    wx, wy = x + c * bx - s * by, y + s * bx + c * by
    n, t = np.asarray(meta.normal)[:2], meta.tangent[:2]
    rel_x, rel_y = wx - meta.gap_centre[0], wy - meta.gap_centre[1]
    return rel_x * n[0] + rel_y * n[1], rel_x * t[0] + rel_y * t[1]


def read_gap(free: np.ndarray, pose: np.ndarray, meta: DoorwayMeta, res: float = GRID_RES) -> GapReading:
    """Measure the gap's free channel in a grid at ``pose`` (3,). ``free`` (80, 80) bool: known free.

    Cells whose centres lie within the wall's slab (half thickness plus half a cell) are projected
    on the wall's tangent; the channel is bounded by the nearest non-free slab cell on each side
    of the gap's centre line (edges, not centres: one cell width is subtracted)."""
    u, v = gap_coordinates(pose, meta)
    slab = np.abs(u) <= meta.wall_thickness / 2 + res / 2
    block = slab & ~free
    left = v[block & (v > 0)]
    right = v[block & (v <= 0)]
    if not len(left) or not len(right):
        width = math.inf
    else:
        width = max(0.0, float(left.min() - right.max()) - res)
    need = int(math.floor(robot.WIDTH_M / res))
    cells = int(round(width / res)) if math.isfinite(width) else 10**6
    return GapReading(cells, width, cells >= need, max(0, need - cells))

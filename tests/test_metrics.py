"""Grid metrics on hand-made grids with known answers."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gapperc.grid import FREE, OCCUPIED, UNKNOWN
from gapperc.perception.metrics import compare, read_gap, scores
from gapperc.world.world import DoorwayMeta


def test_scores_known_answer():
    truth = np.zeros((4, 4), bool)
    truth[0, :] = True  # 4 true
    pred = np.zeros((4, 4), bool)
    pred[0, :2] = True
    pred[1, 0] = True  # 2 tp, 1 fp, 2 fn
    s = scores(pred, truth)
    assert s.iou == pytest.approx(2 / 5) and s.precision == pytest.approx(2 / 3)
    assert s.recall == pytest.approx(0.5) and s.f1 == pytest.approx(4 / 7)
    assert math.isnan(scores(np.zeros(3, bool), np.zeros(3, bool)).iou)


def test_compare_ignores_unknown_and_bands():
    truth = np.zeros((80, 80), np.uint8)
    truth[10, :] = 1  # a wall 2.95 m ahead
    states = np.full((80, 80), FREE, np.uint8)
    states[10, :40] = OCCUPIED
    states[10, 40:] = UNKNOWN  # half the wall unseen
    states[39, 39] = OCCUPIED  # a false obstacle at the robot
    out = compare(states, truth)
    assert out["occupied"]["iou"] == pytest.approx(40 / 41)
    assert out["unknown_fraction"] == pytest.approx(40 / 6400)
    assert out["by_band"]["0-1 m"]["occupied"]["precision"] == 0.0
    assert out["by_band"]["2-3 m"]["occupied"]["recall"] == 1.0
    assert out["free"]["recall"] == pytest.approx(6319 / 6320)


def meta(width=0.8, centre_y=0.0, t=0.1):
    return DoorwayMeta((0.0, centre_y, 0.0), (1.0, 0.0, 0.0), width, ((0, 0, 0),) * 4, "plain", 0, True, t,
                       ((-10, -10), (10, 10)))


def wall_grid(free_cols):
    """A robot at (-2, 0) facing +x; the wall row at x = 0.05 (row 19) blocked except free_cols."""
    free = np.ones((80, 80), bool)
    free[19, :] = False
    free[19, free_cols] = True
    return free


def test_read_gap_counts_free_channel():
    g = read_gap(wall_grid(list(range(36, 44))), np.array([-2.0, 0.0, 0.0]), meta(t=0.1))
    assert g.channel_cells == 8 and g.width_m == pytest.approx(0.8) and g.open and g.cells_short == 0
    g = read_gap(wall_grid(list(range(37, 42))), np.array([-2.0, 0.0, 0.0]), meta(t=0.1))
    assert g.channel_cells == 5 and not g.open and g.cells_short == 2
    g = read_gap(wall_grid([]), np.array([-2.0, 0.0, 0.0]), meta(t=0.1))
    assert g.channel_cells == 0 and g.cells_short == 7

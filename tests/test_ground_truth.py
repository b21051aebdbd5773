"""Ground-truth grids: the partial-cover rule, the crop conventions, the gap seen as free cells."""
from __future__ import annotations

import numpy as np
import pytest

from gapperc.grid import CELL_X, CELL_Y
from gapperc.perception import Raster, crop, ground_truth_grids, rasterize
from gapperc.perception.crop import crop_many
from gapperc.perception.ground_truth import ground_truth_grids_many
from gapperc.world.doorway import DoorwayConfig, make_doorway
from helpers import box_world


def test_partial_cover_rule_exact():
    # x edges 0.23 and 0.57 (inside cells), y edges exactly on cell borders 1.0 and 1.3
    r = rasterize(box_world([((0.23, 1.0, 0), (0.57, 1.3, 0.5))]))
    occ = np.argwhere(r.values)
    x_cells = set(np.round(r.origin[0] + occ[:, 0] * 0.1, 6))
    y_cells = set(np.round(r.origin[1] + occ[:, 1] * 0.1, 6))
    assert x_cells == {0.2, 0.3, 0.4, 0.5}  # partly covered cells count
    assert y_cells == {1.0, 1.1, 1.2}  # touching a border does not
    assert len(occ) == 12


def test_band_low_and_high_things_ignored():
    r = rasterize(box_world([((1, 1, 0), (2, 2, 0.05)), ((-2, -2, 1.2), (-1, -1, 2.0)), ((3, 3, 0), (3.5, 3.5, 0.3))]))
    assert r.values.sum() == 25  # only the 0.5 x 0.5 box in the band


def test_obstacle_ahead_left_at_documented_cell():
    # box centred at (1.25, 0.85), robot at the origin facing +x: row 39.5-12.5=27, column 39.5-8.5=31
    w = box_world([((1.21, 0.81, 0), (1.29, 0.89, 0.5))])
    g = ground_truth_grids(w, np.zeros((1, 3)))[0]
    assert np.argwhere(g).tolist() == [[27, 31]]
    # turned left by 90°, the box is now to the robot's right and ahead: rotated crop
    g90 = ground_truth_grids(w, np.array([[0, 0, np.pi / 2]]))[0]
    np.testing.assert_array_equal(g90, np.rot90(g, k=-1))


def test_rotating_pose_rotates_crop(smoke_worlds):
    w = smoke_worlds[1]
    pose = np.array([-2.0, 0.05, 0.0])  # on a cell corner so the rotations are exact
    poses = np.array([[pose[0], pose[1], k * np.pi / 2] for k in range(4)])
    g = ground_truth_grids(w, poses)
    for k in range(1, 4):
        np.testing.assert_array_equal(g[k], np.rot90(g[0], k=-k))


def test_gap_free_cells_match_width(smoke_worlds):
    for w in smoke_worlds + [make_doorway(DoorwayConfig(), seed=s, door_type="frame") for s in range(3)]:
        m = w.meta
        y_lo, y_hi = m.gap_centre[1] - m.width / 2, m.gap_centre[1] + m.width / 2
        pose = np.array([-1.0, 0.0, 0.0])
        g = ground_truth_grids(w, pose[None])[0]
        row = 30  # centre at x = -0.05: the raster cell [-0.1, 0] holds the entrance face and any frame
        free = np.flatnonzero(g[row] == 0)
        expected = [c for c in range(80) if y_lo <= pose[1] + CELL_Y[c] - 0.05 and pose[1] + CELL_Y[c] + 0.05 <= y_hi]
        assert free.tolist() == expected, w.name
        assert int(np.floor(m.width / 0.1)) - 1 <= len(free) <= int(np.floor(m.width / 0.1))


def test_outside_world_is_occupied(smoke_worlds):
    w = smoke_worlds[0]
    g = ground_truth_grids(w, np.array([[100.0, 100.0, 0.3]]))
    assert g.all()


def test_batch_equals_one_by_one(smoke_worlds):
    rng = np.random.default_rng(0)
    w = smoke_worlds[2]
    poses = np.column_stack([rng.uniform(-8, 6, 64), rng.uniform(-5, 5, 64), rng.uniform(-np.pi, np.pi, 64)])
    batch = ground_truth_grids(w, poses)
    for p, g in zip(poses, batch):
        np.testing.assert_array_equal(ground_truth_grids(w, p[None])[0], g)


def _naive_cell(r: Raster, p: np.ndarray, i: int, j: int) -> int:
    """The raster value under grid cell (i, j) at pose ``p``, one cell at a time."""
    c, s = np.cos(p[2]), np.sin(p[2])
    x = p[0] + c * CELL_X[i] - s * CELL_Y[j]
    y = p[1] + s * CELL_X[i] + c * CELL_Y[j]
    ix, iy = int(np.floor((x - r.origin[0]) / r.res)), int(np.floor((y - r.origin[1]) / r.res))
    nx, ny = r.values.shape
    return r.values[ix, iy] if 0 <= ix < nx and 0 <= iy < ny else r.fill


def test_crop_matches_naive_reference():
    rng = np.random.default_rng(1)
    r = Raster(rng.integers(0, 2, (50, 60)).astype(np.uint8), (-2.0, -3.0), 0.1)
    poses = np.column_stack([rng.uniform(-3, 4, 20), rng.uniform(-4, 4, 20), rng.uniform(-4, 4, 20)])
    got = crop(r, poses)
    for p, g in zip(poses, got):
        for i in range(0, 80, 7):
            for j in range(0, 80, 7):
                assert g[i, j] == _naive_cell(r, p, i, j)


def test_crop_many_rasters_matches_naive_reference():
    """Poses reading rasters of different shapes, origins and resolutions, in one call and one by one."""
    rng = np.random.default_rng(2)
    rasters = [Raster(rng.integers(0, 2, (50, 60)).astype(np.uint8), (-2.0, -3.0), 0.1),
               Raster(rng.integers(0, 2, (33, 21)).astype(np.uint8), (1.0, 0.5), 0.2),
               Raster(rng.integers(0, 2, (90, 70)).astype(np.uint8), (-4.5, -1.0), 0.05, fill=0)]
    which = rng.integers(0, 3, 40)
    poses = np.column_stack([rng.uniform(-4, 5, 40), rng.uniform(-4, 5, 40), rng.uniform(-4, 4, 40)])
    got = crop_many(rasters, poses, which)
    assert np.array_equal(got, np.stack([crop(rasters[w], p[None])[0] for p, w in zip(poses, which)]))
    for p, w, g in zip(poses, which, got):
        for i in range(0, 80, 9):
            for j in range(0, 80, 9):
                assert g[i, j] == _naive_cell(rasters[w], p, i, j)
    with pytest.raises(ValueError):
        crop_many(rasters, poses, np.full(40, 3))


def test_ground_truth_grids_many_equals_world_by_world(smoke_worlds):
    rng = np.random.default_rng(3)
    worlds = [smoke_worlds[i] for i in rng.integers(0, len(smoke_worlds), 12)]
    poses = np.column_stack([rng.uniform(-8, 6, 12), rng.uniform(-5, 5, 12), rng.uniform(-np.pi, np.pi, 12)])
    got = ground_truth_grids_many(worlds, poses)
    for w, p, g in zip(worlds, poses, got):
        np.testing.assert_array_equal(ground_truth_grids(w, p[None])[0], g)


def test_non_finite_pose_rejected(smoke_worlds):
    with pytest.raises(ValueError):
        ground_truth_grids(smoke_worlds[0], np.array([[np.nan, 0, 0]]))

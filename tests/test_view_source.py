"""``gt+view``: the 2-D raycast grid source, checked against a second raycaster (trimesh's), a wall
at a known distance, and the full lidar and perception stack on the same poses."""
import numpy as np
import pytest
import trimesh

from gapperc.grid import FREE, OCCUPIED, UNKNOWN
from gapperc.sim.physics import RobotSim
from gapperc.sim.grid_source import ViewedGroundTruthSource
from gapperc.sim.view_source import ViewConfig, band_rectangles, floor_masks, rectangle_ranges
from gapperc.world.doorway import assemble
from gapperc.world.world import scene_meta


def _world(walls):
    """A floor with upright wall boxes ``walls``: (centre x, y, size x, y, yaw) each."""
    floor_tf = trimesh.transformations.translation_matrix([0.0, 0.0, -0.025])
    boxes = [("floor", "floor", (20.0, 20.0, 0.05), floor_tf, 0.3, None)]
    for i, (x, y, sx, sy, yaw) in enumerate(walls):
        tf = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])
        tf[:3, 3] = [x, y, 0.6]
        boxes.append((f"wall{i}", "wall", (sx, sy, 1.2), tf, 0.5, None))
    mesh = trimesh.util.concatenate([trimesh.creation.box(extents=b[2], transform=b[3]) for b in boxes])
    return assemble("walls", boxes, scene_meta(mesh))


def test_rays_end_where_trimesh_finds_the_faces():
    """Ranges and incidence of the slab test against trimesh's ray caster on the same boxes, rays
    at 0.5 m height from random origins in any direction."""
    world = _world([(2.0, 0.3, 0.2, 3.0, 0.0), (-1.5, -2.0, 1.0, 0.4, 0.7), (0.5, 3.0, 0.3, 0.3, -0.3)])
    rng = np.random.default_rng(0)
    origin = np.array([0.1, -0.2])
    a = rng.uniform(-np.pi, np.pi, 400)
    d = np.stack([np.cos(a), np.sin(a)], -1)
    ranges, cos = rectangle_ranges(origin, d, band_rectangles(world))
    walls = trimesh.util.concatenate([trimesh.creation.box(extents=p.size, transform=np.asarray(p.transform))
                                      for p in world.parts if p.kind == "wall"])
    o3 = np.tile([*origin, 0.5], (len(d), 1))
    d3 = np.column_stack([d, np.zeros(len(d))])
    loc, ray, tri = walls.ray.intersects_location(o3, d3, multiple_hits=True)
    expect = np.full(len(d), np.inf)
    expect_cos = np.ones(len(d))
    dist = np.linalg.norm(loc[:, :2] - origin, axis=1)
    for k in np.argsort(-dist):  # the nearest hit of each ray written last
        expect[ray[k]] = dist[k]
        expect_cos[ray[k]] = abs(float(walls.face_normals[tri[k]] @ d3[ray[k]]))
    assert np.isfinite(expect).sum() > 50 and np.isinf(expect).sum() > 50
    np.testing.assert_allclose(ranges, expect, atol=1e-6)
    hit = np.isfinite(expect)
    np.testing.assert_allclose(cos[hit], expect_cos[hit], atol=1e-6)


def test_the_grid_walk_marks_the_cells_a_dense_march_finds():
    """``fuse_scan`` on a random raster, no faces and no losses: each ray ends where a march in
    0.1 mm steps first meets an occupied cell (or the raster's edge), the band's hits are those
    cells, its misses the cells the march crosses before the end less half the margin."""
    from gapperc.perception.mapper import logit
    from gapperc.sim.view_kernels import fuse_scan

    rng = np.random.default_rng(3)
    nx, ny, res, origin = 40, 30, 0.1, np.array([-2.0, -1.5])
    occ = (rng.random((nx, ny)) < 0.04).astype(np.uint8)
    px, py = 0.137, -0.052
    occ[int((px - origin[0]) / res), int((py - origin[1]) / res)] = 0
    a = rng.uniform(-np.pi, np.pi, 200)
    d = np.stack([np.cos(a), np.sin(a)], -1)
    band, floor = np.zeros(nx * ny, np.float32), np.zeros(nx * ny, bool)
    l_miss, l_hit = float(logit(0.4)), float(logit(0.7))
    zeros, empty = np.zeros(len(d)), np.zeros((0, 2))
    end = fuse_scan(occ.reshape(-1), nx, ny, *origin, res, True, px, py, 0.0, np.array([px, py, 0.0]), d, 6.0,
                    0.05, empty, np.zeros((0, 2, 2)), empty, zeros, np.ones(len(d)), zeros, 0.0, 0.0, np.zeros((0, 4)),
                    empty,
                    band, floor, np.zeros(nx * ny, np.uint8), np.empty(nx * ny, np.intp), l_miss, l_hit, -2.0, 3.5)
    t = np.arange(0, 6.0, 1e-4)
    i = np.floor((px + t[None, :] * d[:, :1] - origin[0]) / res).astype(int)
    j = np.floor((py + t[None, :] * d[:, 1:] - origin[1]) / res).astype(int)
    inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    blocked = ~inside | (occ[np.clip(i, 0, nx - 1), np.clip(j, 0, ny - 1)] == 1)
    first = blocked.argmax(1)
    np.testing.assert_allclose(end, t[first], atol=2e-4)
    hit_cells = {(i[r, f], j[r, f]) for r, f in enumerate(first) if inside[r, f]}
    crossed = {(i[r, k], j[r, k]) for r in range(len(d)) for k in np.flatnonzero(t < end[r] - 0.025 - 2e-4)}
    hits = {tuple(c) for c in np.argwhere(band.reshape(nx, ny) == l_hit)}
    misses = {tuple(c) for c in np.argwhere(band.reshape(nx, ny) == l_miss)}
    assert hits == hit_cells and len(hits) > 10
    assert crossed - hit_cells <= misses <= crossed | {(i[r, k], j[r, k]) for r in range(len(d)) for k in
                                                       np.flatnonzero(t < end[r] - 0.025 + 2e-4)}


def _still(world, pose, source, steps):
    """``source``'s grids of a robot standing at ``pose`` for ``steps`` control steps."""
    sim = RobotSim(world)
    sim.reset(np.asarray(pose, float), seed=0)
    source.reset(world, sim, np.random.default_rng(0))
    out = [source.states().copy()]
    for _ in range(steps):
        sim.step(0.0, 0.0)
        source.observe(sim)
        out.append(source.states().copy())
    return np.stack(out)


def test_a_wall_at_a_known_distance_its_shadow_and_the_blind_ring():
    """A wall whose face is 3.53 m ahead, the robot still for a gimbal turn: along its row the cell
    holding the face is occupied, everything behind it unknown, the floor from the blind ring's edge
    to the face free; the floor under the robot free and the ring around the body unknown."""
    from gapperc.grid import CELL_X, CELL_Y

    world = _world([(3.63, 0.0, 0.2, 4.0, 0.0)])
    last = _still(world, (0.0, 0.0, 0.0), ViewedGroundTruthSource(), 20)[-1]
    row = np.abs(CELL_Y) < 0.5

    def cells(lo, hi):
        return last[np.ix_((CELL_X > lo) & (CELL_X < hi), row)]

    assert np.all(cells(3.5, 3.6) == OCCUPIED)  # the world cell [3.5, 3.6) holds the face
    assert np.all(cells(3.6, 9.0) == UNKNOWN)
    assert np.all(cells(1.9, 3.5) == FREE)
    assert np.all(last[np.ix_(np.abs(CELL_X) < 0.6, np.abs(CELL_Y) < 0.35)] == FREE)  # under the body
    assert np.all(cells(0.9, 1.7) == UNKNOWN)


def test_a_scan_goes_into_the_map_at_the_pose_odometry_believes():
    """Scans fused at a believed pose 0.3 m (three cells) ahead of the true one put the wall 0.3 m
    further in the map, and the grid read at the believed pose is the grid the true pose gives."""
    from gapperc.perception.ground_truth import world_raster
    from gapperc.sim.view_source import ViewMap

    world = _world([(3.63, 0.0, 0.2, 4.0, 0.0)])
    true, believed = np.array([0.0, 0.0, 0.0]), np.array([0.3, 0.0, 0.0])
    maps = [ViewMap(world_raster(world), ViewConfig(drop_rate=0.0, drop_grazing=0.0)) for _ in range(2)]
    for _ in range(20):
        maps[0].scan(world, true, np.random.default_rng(0))
        maps[1].scan(world, true, np.random.default_rng(0), believed)
    lattice = maps[0].lattice
    wall_x = [lattice.origin[0] + (np.flatnonzero((m.band > 0).reshape(lattice.values.shape).any(1)) + 0.5) * 0.1
              for m in maps]
    np.testing.assert_allclose(wall_x[1], wall_x[0] + 0.3, atol=1e-9)
    assert (maps[0].grid(true) == maps[1].grid(believed)).mean() > 0.99
    assert (maps[0].grid(true) != maps[1].grid(true)).mean() > 0.05


def test_the_source_fuses_at_the_pose_its_odometry_preset_reports():
    """Driving 30 steps: with ``none`` the believed pose is the true one; with ``harsh`` it has
    drifted about ``drift_per_m`` per metre driven (within its jitter), and the grids differ."""
    from gapperc.sensors.noise import odometry_preset

    world = _world([(4.0, 0.0, 0.2, 4.0, 0.0)])
    out = {}
    for name in ("none", "harsh"):
        sim = RobotSim(world)
        sim.reset(np.zeros(3), seed=0)
        src = ViewedGroundTruthSource(odometry=name)
        src.reset(world, sim, np.random.default_rng(4))
        for _ in range(30):
            sim.step(0.6, 0.0)
            src.observe(sim)
        out[name] = (src.believed - sim.pose2d(), float(np.hypot(*sim.pose2d()[:2])), src.states().copy())
    np.testing.assert_array_equal(out["none"][0], 0.0)
    err, dist, grid = out["harsh"]
    n = odometry_preset("harsh")
    assert dist > 1.0
    assert abs(np.hypot(*err[:2]) - n.drift_per_m * dist) < 4 * n.jitter_xy
    assert (grid != out["none"][2]).mean() > 0.01


def test_the_floor_sweep_is_the_lidars_on_an_empty_floor():
    """Standing still on an empty floor for a gimbal turn, ``gt+view`` knows the cells free that the
    full lidar and perception stack know free, step by step (the sweep history and blind ring)."""
    from gapperc.sim.grid_source import LidarGridSource

    world = _world([])
    turn = len(floor_masks())
    assert turn == 20  # 0.5 turns per second, 10 revolutions per second
    view = _still(world, (0.3, -0.2, 0.4), ViewedGroundTruthSource(), turn)
    lidar = _still(world, (0.3, -0.2, 0.4), LidarGridSource(noise="none"), turn)
    agree = ((view == FREE) == (lidar == FREE)).mean(axis=(1, 2))
    assert agree.min() > 0.97, agree
    assert (view[-1] == FREE).mean() > 1.4 * (view[0] == FREE).mean()  # the sweep fills in after the warm-up


def test_in_a_vector_env_the_batch_gives_each_members_grids(smoke_worlds):
    """A vector env's batched ``gt+view`` members see what each env alone sees, to the byte."""
    from gapperc.sim.envs import GapBehaviourEnv
    from gapperc.sim.vector import GapVectorEnv

    vec = GapVectorEnv(3, worlds=smoke_worlds, grid_source="gt+view")
    obs, _ = vec.reset(seed=5)
    singles = [GapBehaviourEnv(worlds=smoke_worlds, grid_source="gt+view") for _ in range(3)]
    first = [e.reset(seed=5 + i)[0]["grid"] for i, e in enumerate(singles)]
    assert np.array_equal(obs["grid"], np.stack(first))
    rng = np.random.default_rng(1)
    for _ in range(12):
        a = rng.uniform(-1, 1, (3, 2))
        obs, _, term, trunc, _ = vec.step(a)
        alone = [e.step(x)[0]["grid"] for e, x in zip(singles, a)]
        assert not (term.any() or trunc.any())
        assert np.array_equal(obs["grid"], np.stack(alone))


def test_impossible_configs_and_what_the_registry_gives():
    from gapperc.errors import ConfigError
    from gapperc.learn.online import OnlineConfig
    from gapperc.learn.registry import recommended, resolve

    with pytest.raises(ConfigError):
        ViewConfig(azimuths=2)
    with pytest.raises(ConfigError):
        ViewConfig(prob_hit=0.3)
    assert resolve(None, "gap_policy", "gt+view") == str(recommended("gap_policy", "lidar").checkpoint)
    assert OnlineConfig(grid_source="gt+view").test_sources == ("gt", "gt+noise", "lidar", "gt+view")
    assert OnlineConfig(grid_source="mix").test_sources == ("gt", "gt+noise", "lidar")

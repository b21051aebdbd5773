"""The perception stack against ground truth and against known edits of the world."""
from __future__ import annotations

import numpy as np
import pytest

from gapperc.perception import FREE, OCCUPIED, UNKNOWN, PerceptionConfig, PerceptionStack
from gapperc.perception.deskew import deskew
from gapperc.perception.run import fuse_scans
from gapperc.sensors import LidarSimulator, SensorConfig, Trajectory, preset
from gapperc.sensors.run import default_trajectory
from helpers import box_world, cli, sensor_frames


def test_noise_off_matches_ground_truth_and_gap_open(smoke_worlds):
    for w in smoke_worlds:
        traj = default_trajectory(w)
        scans = LidarSimulator(w, seed=0).simulate(traj, 4.0)
        res = fuse_scans(scans, traj, world=w)
        m = res.metrics[-1]
        assert m["occupied"]["iou"] >= 0.9, (w.name, m["occupied"])
        assert m["gap"]["open"], (w.name, m["gap"])
        assert m["unknown_fraction"] < 0.5


def fuse_static(world, pose, n, stack=None, sensor=SensorConfig(), cfg=PerceptionConfig(), t0=0.0):
    traj = Trajectory.static(pose)
    stack = stack or PerceptionStack(cfg, sensor)
    for s in LidarSimulator(world, sensor, seed=1).simulate(traj, n * sensor.revolution_s, t_start=t0):
        stack.update(s, traj)
    return stack


def test_removed_box_is_cleared():
    box = ((1.5, -0.3, 0), (2.0, 0.3, 0.5))
    wall = ((4.0, -7, 0), (4.2, 7, 2.5))
    pose = (0.0, 0.0, 0.0)
    stack = fuse_static(box_world([box, wall]), pose, 10)
    g = stack.states(np.array([pose]))[0]
    rows, cols = slice(20, 25), slice(37, 43)  # x 1.5..2.0, y -0.3..0.3
    assert (g[rows, cols] == OCCUPIED).sum() >= 5
    # a clamped cell (logit 0.97 = 3.48) needs ceil(3.48 / -logit(0.4)) = 9 misses, one per scan at
    # most; the spinning gimbal sweeps a given cell's layers only in part of its 2 s (20 scan) period
    need = int(np.ceil(np.log(0.97 / 0.03) / -np.log(0.4 / 0.6)))
    gimbal_scans = int(round(1 / SensorConfig().gimbal_rev_s / SensorConfig().revolution_s))
    for k in range(1, 3 * gimbal_scans):
        fuse_static(box_world([wall]), pose, 1, stack=stack, t0=(10 + k) * 0.1)
        if (stack.states(np.array([pose]))[0][rows, cols] == OCCUPIED).sum() == 0:
            break
    print(f"box cleared after {k} puck revolutions")
    assert need <= k <= 2 * gimbal_scans, f"box gone after {k} revolutions, expected {need} to {2 * gimbal_scans}"
    # its far half is seen free again (the near half's lowest layer lies in the body's shadow)
    assert (stack.states(np.array([pose]))[0][20:22, cols] == FREE).mean() > 0.8


def test_no_return_beams_clear_free_space():
    w = box_world([])
    sensor = SensorConfig(range_max=2.0)  # the floor beyond 2 m returns nothing
    pose = (0.0, 0.0, 0.0)
    ring = (np.hypot(*np.meshgrid(np.arange(80) - 39.5, np.arange(80) - 39.5, indexing="ij")) * 0.1)
    band = (ring > 2.5) & (ring < 4.0)
    on = fuse_static(w, pose, 20, sensor=sensor).states(np.array([pose]))[0]
    off = fuse_static(w, pose, 20, sensor=sensor,
                      cfg=PerceptionConfig(no_return_clear_m=0.0)).states(np.array([pose]))[0]
    assert (on[band] == FREE).mean() > 0.5
    assert (off[band] == FREE).mean() < 0.05


def test_non_finite_points_rejected(smoke_worlds):
    w = smoke_worlds[0]
    traj = default_trajectory(w)
    scan = LidarSimulator(w, seed=0).scan(traj, 0.0)
    bad = scan.points.copy()
    bad["x"][:5] = np.nan
    bad["y"][5:8] = np.inf
    from gapperc.sensors import Scan

    dirty = Scan(scan.stamp, np.concatenate([scan.points, bad[:8]]), scan.no_return, scan.world)
    a, b = PerceptionStack(), PerceptionStack()
    a.update(scan, traj)
    b.update(dirty, traj)
    assert b.stats.rejected_non_finite == 8 and a.stats.rejected_non_finite == 0
    np.testing.assert_array_equal(a.logodds, b.logodds)
    assert np.isfinite(b.logodds).all()


def test_pose_drift_shifts_map_by_drift():
    w = box_world([((3.0, -7, 0), (3.2, 7, 2.5))])
    pose = (0.0, 0.0, 0.0)
    exact = fuse_static(w, pose, 10)
    drifted = PerceptionStack()
    traj = Trajectory.static(pose)
    believed = Trajectory.static((0.3, 0.0, 0.0))  # the robot thinks it is 0.3 m further on
    for s in LidarSimulator(w, seed=1).simulate(traj, 1.0):
        drifted.update(s, believed)
    # in the map frame the wall appears 0.3 m = 3 cells further
    e = exact.state_raster()
    d = drifted.state_raster()
    row_e = np.flatnonzero((e.values == OCCUPIED).sum(1) > 20)[0] + round(e.origin[0] / 0.1)
    row_d = np.flatnonzero((d.values == OCCUPIED).sum(1) > 20)[0] + round(d.origin[0] / 0.1)
    assert row_d - row_e == 3


def test_deskew_undoes_known_motion():
    wall_x = 5.0
    w = box_world([((wall_x, -7, 0), (wall_x + 0.2, 7, 2.5))])
    sensor = SensorConfig(tilt_deg=0.0, gimbal_rev_s=0.0)
    traj = Trajectory.straight((0, 0), 0.0, 2.0, 1.0)
    scan = LidarSimulator(w, sensor, seed=0).scan(traj, 0.0)
    face = (np.abs(scan.world[:, 0] - wall_x) < 0.01) & (np.abs(scan.world[:, 1]) < 6) & (scan.world[:, 2] > 0.05)
    pts, _, _, _ = deskew(scan, traj, sensor)
    np.testing.assert_allclose(pts[face, 0], wall_x, atol=1e-3)
    naive, _, _, _ = deskew(scan, Trajectory.static((0, 0, 0)), sensor)  # ignoring the motion
    assert np.abs(naive[face, 0] - wall_x).max() > 0.15


def test_cli_fuse(tmp_path, smoke_worlds):
    from gapperc.world import save_world_set

    save_world_set(smoke_worlds[:1], tmp_path / "w", info={})
    world = str(tmp_path / "w" / "smoke_000.json")
    assert cli("raycast-world", world, "--out", str(tmp_path / "c.npz"), "--duration", "1.0").returncode == 0
    r = cli("fuse", str(tmp_path / "c.npz"), "--out", str(tmp_path / "g.npz"), "--world", world)
    assert r.returncode == 0, r.stderr
    for f in ("g.npz", "g.png", "g.mp4", "g.metrics.json"):
        assert (tmp_path / f).stat().st_size > 0
    with np.load(tmp_path / "g.npz") as f:
        grids = np.unpackbits(f["grids"], axis=-1)
        assert grids.shape == (10, 80, 80) and set(np.unique(f["states"])) <= {FREE, OCCUPIED, UNKNOWN}
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    r = cli("fuse", str(tmp_path / "junk.npz"), "--out", str(tmp_path / "x.npz"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.npz").exists()


def _turning(lean: float = 0.0) -> Trajectory:
    """A drive that turns, rolling and pitching by up to ``lean`` rad."""
    t = np.linspace(0.0, 2.0, 9)
    poses = np.column_stack([-3 + t, 0.3 * np.sin(t), np.zeros_like(t), lean * np.cos(3 * t), lean * np.sin(t),
                             0.4 * t])
    return Trajectory(t, poses)


@pytest.mark.parametrize("lean", [0.0, 0.2])
def test_deskew_matches_rotation_matrices(smoke_worlds, lean):
    """The compiled de-skew against rotation matrices composed in numpy (tests/helpers.py)."""
    sensor = SensorConfig(mount_xyz=(0.15, -0.05, 0.85))
    scan = LidarSimulator(smoke_worlds[1], sensor, seed=0).scan(_turning(lean), 0.7)
    pts, org, nr_d, nr_o = deskew(scan, _turning(lean), sensor)
    for cloud, vec, o, is_point in ((scan.points, pts, org, True), (scan.no_return, nr_d, nr_o, False)):
        assert len(cloud) > 1000
        r, o_ref = sensor_frames(scan.stamp + cloud["time"].astype(np.float64), _turning(lean), sensor)
        v = np.einsum("kij,kj->ki", r, np.column_stack([cloud["x"], cloud["y"], cloud["z"]]).astype(np.float64))
        np.testing.assert_allclose(o, o_ref, atol=1e-9)
        np.testing.assert_allclose(vec, v + o_ref if is_point else v, atol=1e-9)


class _EveryBeam(PerceptionStack):
    def _may_clear(self, no_return, poses):
        return np.ones(len(no_return), bool)


@pytest.mark.parametrize("lean", [0.0, 0.06])
def test_skipping_hopeless_no_returns_changes_nothing(smoke_worlds, lean):
    """The stack drops, before de-skewing, no-return beams that climb out of the band or land on the
    body; fusing every beam must give the same map."""
    sensor = SensorConfig()
    traj = default_trajectory(smoke_worlds[1])
    traj = Trajectory(traj.times, traj.poses + lean * np.array([0, 0, 0, 1.0, -0.5, 0]))
    scans = LidarSimulator(smoke_worlds[1], sensor, preset("default"), seed=0).simulate(traj, 1.0)  # drops clear
    a, b = PerceptionStack(sensor=sensor), _EveryBeam(sensor=sensor)
    for s in scans:
        a.update(s, traj)
        b.update(s, traj)
    assert (a.logodds != 0).sum() > 5000
    assert a.stats.points == b.stats.points
    np.testing.assert_array_equal(a.logodds, b.logodds)


def test_bearing_bins_match_arctan2():
    from gapperc.perception.kernels import bearing_bin

    xy = np.random.default_rng(0).normal(size=(20000, 2))
    xy[::2, 1] *= 1e-3  # near the axes too
    bins = (np.arctan2(xy[:, 1], xy[:, 0]) + np.pi) / (2 * np.pi) * 720
    got = np.array([bearing_bin(x, y, 720) for x, y in xy])
    edge = np.abs(bins - np.round(bins)) < 2e-3  # the polynomial's 1e-5 rad is 1e-3 of a bin
    assert edge.sum() < 1000
    np.testing.assert_array_equal(got[~edge], np.floor(bins[~edge]).astype(int) % 720)
    assert (np.abs(got[edge] - bins[edge]) < 1.01).all()
    assert bearing_bin(1.0, 0.0, 720) == 360 and bearing_bin(-1.0, -1e-12, 720) == 0
    assert bearing_bin(0.0, 0.0, 720) == 360

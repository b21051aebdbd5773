"""The simulated VLP-16 against analytic geometry, an independent raycaster and its noise model."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from gapperc.sensors import LidarSimulator, NoiseConfig, SensorConfig, Trajectory, preset, vlp16
from gapperc.sensors.noise import OdometryNoise, believed_trajectory
from helpers import body_mesh, box_world, cli, embree_ranges, sensor_frames

FIXED = SensorConfig(tilt_deg=0.0, gimbal_rev_s=0.0)
WALL_X = 5.0


@pytest.fixture(scope="module")
def wall():
    return box_world([((WALL_X, -7, 0), (WALL_X + 0.2, 7, 2.5))])


def on_face(scan):
    """Returns on the wall's front face, away from its ends and top (the geometry says so)."""
    w = scan.world
    return (np.abs(w[:, 0] - WALL_X) < 0.01) & (np.abs(w[:, 1]) < 6.9) & (w[:, 2] > 0.01) & (w[:, 2] < 2.49)


def ranges(scan):
    xyz = scan.xyz.astype(np.float64)
    xyz[:, 2] -= vlp16.VERTICAL_OFFSET_M[np.argsort(vlp16.RING)][scan.points["ring"]]
    return np.linalg.norm(xyz, axis=1), xyz


def test_wall_at_known_distance_within_1mm(wall):
    scan = LidarSimulator(wall, FIXED, self_occlusion=False).scan(Trajectory.static((0, 0, 0)), 0.0)
    r, xyz = ranges(scan)
    d = xyz / r[:, None]
    z_at_wall = 0.85 + WALL_X * d[:, 2] / np.maximum(d[:, 0], 1e-9)
    y_at_wall = WALL_X * d[:, 1] / np.maximum(d[:, 0], 1e-9)
    on_wall = (d[:, 0] > 0.3) & (z_at_wall > 0.01) & (z_at_wall < 2.49) & (np.abs(y_at_wall) < 6.99)
    expected = WALL_X / d[on_wall, 0]
    assert on_wall.sum() > 3000
    np.testing.assert_allclose(r[on_wall], expected, atol=1e-3)
    np.testing.assert_allclose(scan.world[on_wall, 0], WALL_X, atol=1e-3)


def test_ring_elevations_match_table(wall):
    scan = LidarSimulator(wall, FIXED).scan(Trajectory.static((0, 0, 0)), 0.0)
    r, xyz = ranges(scan)
    el = np.rad2deg(np.arcsin(xyz[:, 2] / r))
    table = np.sort(vlp16.ELEVATION_DEG)
    np.testing.assert_allclose(el, table[scan.points["ring"]], atol=1e-3)
    assert set(np.unique(scan.points["ring"])) <= set(range(16))


@pytest.mark.parametrize("rpm", [300, 600, 1200])
def test_points_per_revolution_theory(wall, rpm):
    cfg = SensorConfig(rpm=rpm)
    scan = LidarSimulator(wall, cfg).scan(Trajectory.static((0, 0, 0)), 0.0)
    firings = len(scan) + len(scan.no_return)
    theory = 16 * (60 / rpm) / 55.296e-6
    assert abs(firings - theory) <= 16
    assert vlp16.azimuth_step_deg(rpm) == pytest.approx({300: 0.1, 600: 0.2, 1200: 0.4}[rpm], rel=0.01)


def test_hits_on_mesh_and_independent_raycaster(smoke_worlds):
    w = smoke_worlds[1]
    sim = LidarSimulator(w, SensorConfig(), self_occlusion=False)
    traj = Trajectory.straight((-3.0, 0.1), 0.2, 0.5, 1.0)
    scan = sim.scan(traj, 0.3)
    idx = np.random.default_rng(0).choice(len(scan), 3000, replace=False)
    _, dist, _ = trimesh.proximity.closest_point(w.mesh, scan.world[idx].astype(np.float64))
    assert dist.max() < 1e-4
    # the same rays through trimesh + embreex
    b = sim.beams(traj, 0.3, 0.3 + sim.sensor.revolution_s)
    t_o3d = sim._cast(b.rays)[0]
    t_emb = embree_ranges(w.mesh, b.rays[:, :3], b.rays[:, 3:])
    assert np.array_equal(np.isfinite(t_o3d), np.isfinite(t_emb))
    f = np.isfinite(t_o3d)
    np.testing.assert_allclose(t_o3d[f], t_emb[f], atol=1e-4)


def test_gimbal_period_covers_sphere_above_tilt_limit(wall):
    sim = LidarSimulator(wall, SensorConfig())  # 45°, 0.5 rev/s
    b = sim.beams(Trajectory.static((0, 0, 0)), 0.0, 2.0)
    _, d = b.base_ray(np.arange(len(b.t)))
    el = np.rad2deg(np.arcsin(np.clip(d[:, 2], -1, 1)))
    az = np.rad2deg(np.arctan2(d[:, 1], d[:, 0]))
    limit = 45 + 15  # the puck's ±15° band about a spin axis tilted 45° from vertical
    assert el.min() >= -limit - 0.01 and el.max() <= limit + 0.01
    hist, _, _ = np.histogram2d(az, el, bins=[np.linspace(-180, 180, 37), np.linspace(-limit + 1, limit - 1, 30)])
    assert (hist > 0).all()


def test_motion_skew_matches_motion(wall):
    v = 1.0
    traj = Trajectory.straight((0, 0), 0.0, v, 1.0)
    scan = LidarSimulator(wall, FIXED).scan(traj, 0.0)
    r, xyz = ranges(scan)
    front = on_face(scan)
    # undistorted cloud: on the wall; raw cloud read at the start pose: short by v * time
    np.testing.assert_allclose(scan.world[front, 0], WALL_X, atol=1e-3)
    x_naive = xyz[front, 0] + vlp16.VERTICAL_OFFSET_M[0] * 0  # sensor at x = 0 at t = 0
    slope = np.polyfit(scan.points["time"][front], x_naive - WALL_X, 1)[0]
    assert slope == pytest.approx(-v, rel=0.01)


def paired(world, noise, seed=3, sensor=FIXED):
    traj = Trajectory.static((0, 0, 0))
    clean = LidarSimulator(world, sensor, NoiseConfig(), seed=seed).scan(traj, 0.0)
    noisy = LidarSimulator(world, sensor, noise, seed=seed).scan(traj, 0.0)
    return clean, noisy


def test_range_noise_changes_ranges_only(wall):
    clean, noisy = paired(wall, NoiseConfig(range_sigma=0.02))
    assert len(clean) == len(noisy)
    rc, xc = ranges(clean)
    rn, xn = ranges(noisy)
    np.testing.assert_allclose(xn / rn[:, None], xc / rc[:, None], atol=1e-5)
    dr = rn - rc
    assert abs(dr.mean()) < 0.002 and dr.std() == pytest.approx(0.02, rel=0.05)
    np.testing.assert_array_equal(noisy.points["ring"], clean.points["ring"])


def test_per_laser_bias_is_constant_per_laser(wall):
    clean, noisy = paired(wall, NoiseConfig(range_bias_sigma=0.01))
    dr = ranges(noisy)[0] - ranges(clean)[0]
    for ring in range(16):
        m = noisy.points["ring"] == ring
        if m.sum() > 10:
            assert np.ptp(dr[m]) < 1e-5
    ring = noisy.points["ring"]
    assert np.std([dr[ring == k].mean() for k in range(16) if (ring == k).sum() > 10]) > 1e-3


def test_angular_jitter_rms(wall):
    sigma = 2e-3
    clean, noisy = paired(wall, NoiseConfig(angle_sigma=sigma))
    key = lambda s: s.points["time"].astype(np.float64) * 1e7 + s.points["ring"]  # noqa: E731
    _, ic, i_n = np.intersect1d(key(clean), key(noisy), return_indices=True)
    assert len(ic) > 0.99 * len(clean)
    dc = (ranges(clean)[1] / ranges(clean)[0][:, None])[ic]
    dn = (ranges(noisy)[1] / ranges(noisy)[0][:, None])[i_n]
    ang = np.arccos(np.clip((dc * dn).sum(1), -1, 1))
    assert np.sqrt(np.mean(ang**2)) == pytest.approx(sigma * np.sqrt(2), rel=0.05)


def test_divergence_makes_mixed_pixels_at_an_edge():
    # a plate ending at y = 0 at x = 3, a wall behind it at x = 3.5: edge beams fall between
    w = box_world([((3.0, 0.0, 0), (3.05, 5, 2.5)), ((3.5, -7, 0), (3.7, 7, 2.5))])
    div = NoiseConfig(divergence=(3e-3, 1.5e-3), subrays=3, divergence_adaptive=False)
    clean, noisy = paired(w, div)
    between = lambda s: ((s.world[:, 0] > 3.06) & (s.world[:, 0] < 3.49) & (s.world[:, 2] > 0.05)).sum()  # noqa: E731
    assert between(clean) == 0 and between(noisy) > 5
    # away from the edge the footprint gives the central range
    wn = noisy.world
    face = (wn[:, 1] < -0.5) & (wn[:, 1] > -6) & (wn[:, 2] > 0.05) & (wn[:, 2] < 2.4) & (wn[:, 0] > 3.2)
    assert face.sum() > 1000 and np.abs(wn[face, 0] - 3.5).max() < 1e-3
    # at the vertical edge (below the tops) the adaptive footprint finds the same mixed pixels
    def vertical_edge(s):
        return between(s) - ((s.world[:, 0] > 3.06) & (s.world[:, 0] < 3.49) & (s.world[:, 2] > 2.3)).sum()

    _, adaptive = paired(w, div.replace(divergence_adaptive=True))
    assert vertical_edge(noisy) > 3 and vertical_edge(adaptive) == vertical_edge(noisy)
    # dual mode reports both surfaces where the edge splits a footprint more than merge_distance apart
    _, dual = paired(w, div.replace(merge_distance=0.2),
                     sensor=SensorConfig(tilt_deg=0, gimbal_rev_s=0, return_mode="dual"))
    _, strongest = paired(w, div.replace(merge_distance=0.2))
    assert len(dual) > len(strongest)


def test_drop_removes_returns_and_flags_them(wall):
    clean, noisy = paired(wall, NoiseConfig(drop_rate=0.3))
    n_hits = len(clean)
    assert len(noisy) == pytest.approx(0.7 * n_hits, rel=0.05)
    assert len(noisy) + len(noisy.no_return) == len(clean) + len(clean.no_return)
    kept = set(zip(noisy.points["time"].round(7), noisy.points["ring"]))
    assert kept <= set(zip(clean.points["time"].round(7), clean.points["ring"]))
    nr = noisy.no_return
    np.testing.assert_allclose(np.linalg.norm(np.column_stack([nr["x"], nr["y"], nr["z"]]), axis=1), 1, atol=1e-5)
    assert (nr["intensity"] == 0).all()


def test_drop_grows_with_grazing_incidence(wall):
    _, noisy = paired(wall, NoiseConfig(drop_grazing=0.3))
    r, xyz = ranges(noisy)
    cos = np.abs(xyz[:, 0] / r)  # wall normal is x
    front = noisy.world[:, 0] > WALL_X - 0.01
    assert cos[front].min() > 0.05  # the most grazing beams are gone


def test_intensity_from_incidence_and_reflectivity():
    w = box_world([((WALL_X, -7, 0), (WALL_X + 0.2, 7, 2.5))], reflectivity=0.8)
    scan = LidarSimulator(w, FIXED).scan(Trajectory.static((0, 0, 0)), 0.0)
    r, xyz = ranges(scan)
    front = on_face(scan)
    np.testing.assert_allclose(scan.points["intensity"][front], 255 * 0.8 * np.abs(xyz[front, 0] / r[front]), rtol=1e-4)


def test_no_return_beams_are_flagged_not_ranged(wall):
    scan = LidarSimulator(wall, FIXED).scan(Trajectory.static((0, 0, 0)), 0.0)
    nr = scan.no_return
    d = np.column_stack([nr["x"], nr["y"], nr["z"]])
    assert len(nr) > 1000 and np.allclose(np.linalg.norm(d, axis=1), 1, atol=1e-5)
    assert (d[:, 0] < 0.3).mean() > 0.99 or (d[:, 2] > 0).any()  # away from the wall, or to the sky


def test_body_occludes_beams(wall):
    cfg = SensorConfig(tilt_deg=45.0, gimbal_rev_s=0.5)
    with_body = LidarSimulator(wall, cfg, self_occlusion=True).simulate(Trajectory.static((0, 0, 0)), 0.5)
    without = LidarSimulator(wall, cfg, self_occlusion=False).simulate(Trajectory.static((0, 0, 0)), 0.5)
    def on_floor(scans):
        return sum(((np.abs(s.world[:, 2]) < 1e-3) & (np.hypot(s.world[:, 0], s.world[:, 1]) < 1.0)).sum()
                   for s in scans)

    assert on_floor(without) > 100 and on_floor(with_body) == 0


def test_pose_error_goes_to_the_mapper_only():
    true = Trajectory.straight((0, 0), 0.0, 1.0, 10.0)
    b = believed_trajectory(true, OdometryNoise(drift_per_m=0.02), np.random.default_rng(0))
    err = np.linalg.norm(b.poses[-1, :2] - true.poses[-1, :2])
    assert err == pytest.approx(0.02 * 10, rel=1e-6)


def test_presets_and_determinism(smoke_worlds):
    w = smoke_worlds[0]
    traj = Trajectory.straight((-3, 0), 0.0, 0.5, 1.0)
    a = LidarSimulator(w, noise=preset("default"), seed=5).simulate(traj, 0.3)
    b = LidarSimulator(w, noise=preset("default"), seed=5).simulate(traj, 0.3)
    c = LidarSimulator(w, noise=preset("default"), seed=6).simulate(traj, 0.3)
    assert all(x.points.tobytes() == y.points.tobytes() for x, y in zip(a, b))
    assert a[0].points.tobytes() != c[0].points.tobytes()
    with pytest.raises(Exception):
        preset("loud")


def test_threads_do_not_change_bytes(smoke_worlds):
    w = smoke_worlds[2]
    traj = Trajectory.straight((-3, 0), 0.0, 0.5, 1.0)
    one = LidarSimulator(w, noise=preset("default"), seed=2, threads=1).simulate(traj, 0.6)
    two = LidarSimulator(w, noise=preset("default"), seed=2, threads=2).simulate(traj, 0.6)
    assert [s.points.tobytes() for s in one] == [s.points.tobytes() for s in two]
    # simulate's clouds share one block (dual returns: up to two a beam); each revolution alone gives the same bytes
    for mode in ("strongest", "dual"):
        sim = LidarSimulator(w, SensorConfig(return_mode=mode), preset("default"), seed=2, threads=2)
        scans = sim.simulate(traj, 0.55)
        for s in scans:
            alone = sim.scan(traj, s.stamp, min(s.stamp + sim.sensor.revolution_s, 0.55))
            for part in ("points", "no_return", "world"):
                assert getattr(s, part).tobytes() == getattr(alone, part).tobytes()
        if mode == "dual":
            assert sum(len(s) for s in scans[:5]) > sum(len(s) for s in two[:5])


def test_cli_raycast_outputs_and_bad_input(tmp_path, smoke_worlds):
    from gapperc.sensors import load_scans_npz
    from gapperc.world import save_world_set

    save_world_set(smoke_worlds[:1], tmp_path / "w", info={})
    world = str(tmp_path / "w" / "smoke_000.json")
    raycast = lambda *a: cli("raycast-world", world, *a)  # noqa: E731
    r = raycast("--out", str(tmp_path / "c.npz"), "--duration", "0.3")
    assert r.returncode == 0, r.stderr
    scans, extra = load_scans_npz(tmp_path / "c.npz")
    assert len(scans) == 3 and len(scans[0]) > 1000 and extra["trajectory_poses"].shape[1] == 6
    r = raycast("--out", str(tmp_path / "p"), "--duration", "0.2", "--format", "ply")
    assert r.returncode == 0 and len(list((tmp_path / "p").glob("*.ply"))) == 2
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0,0,0\n1,nan,0,0\n")
    for args in (["--rpm", "5000"], ["--trajectory", str(bad)], ["--noise", "loud"], ["--duration", "-1"]):
        r = raycast("--out", str(tmp_path / "bad.npz"), *args)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
        assert not (tmp_path / "bad.npz").exists()


def _curving_trajectory(lean: float = 0.0) -> Trajectory:
    """A drive that turns (yaw changes between knots), rolling and pitching by up to ``lean`` rad."""
    t = np.linspace(0.0, 1.0, 7)
    poses = np.column_stack([np.cos(t) * t, np.sin(2 * t), 0.02 * t, lean * np.sin(5 * t), -lean * t, 1.3 * t])
    return Trajectory(t, poses)


@pytest.mark.parametrize("lean", [0.0, 0.15])
def test_ray_kernel_matches_rotation_matrices(wall, lean):
    """The compiled rays against rotation matrices composed in numpy (tests/helpers.py), with the
    mount off the spin axis and the robot turning, flat and leaning."""
    cfg = SensorConfig(mount_xyz=(0.2, -0.1, 0.85), gimbal_phase=0.4)
    sim = LidarSimulator(wall, cfg, NoiseConfig(angle_sigma=1e-3), seed=3)
    traj = _curving_trajectory(lean)
    b = sim.beams(traj, 0.41, 0.51, np.random.default_rng(0))
    r, o = sensor_frames(b.t, traj, cfg)
    np.testing.assert_allclose(b.rays[:, 3:], np.einsum("kij,kj->ki", r, b.dv), atol=2e-6)
    np.testing.assert_allclose(b.rays[:, :3], o + r[:, :, 2] * b.ov_z[:, None], atol=2e-6)
    idx = np.arange(0, len(b.t), 7)
    sub = np.stack([b.dv[idx], b.dv[idx] * 0.5 + 0.1], 1)
    np.testing.assert_allclose(b.rotate(idx, sub), np.einsum("kij,ksj->ksi", r[idx], sub), atol=1e-9)


def test_body_range_matches_an_independent_raycaster(wall):
    """Each firing's range to the robot's body and payload against trimesh's ray caster (embreex)
    on the same boxes as meshes, in base_link."""
    sim = LidarSimulator(wall, SensorConfig(mount_xyz=(0.1, 0.05, 0.85)))
    b = sim.beams(Trajectory.static((0, 0, 0)), 0.0, 0.3)
    expect = embree_ranges(body_mesh(), *b.base_ray(np.arange(len(b.t))))
    hit = np.isfinite(expect)
    assert hit.sum() > 1000 and (~hit).sum() > 1000
    np.testing.assert_array_equal(np.isfinite(b.t_body), hit)
    np.testing.assert_allclose(b.t_body[hit], expect[hit], atol=1e-5)


@pytest.mark.parametrize("plank", [True, False])
def test_world_in_front_of_the_body_is_seen(plank):
    """A plank over the robot's payload, between the sensor and the body: the beams that would
    stop at the payload there hit the plank (the simulator only probes them for occlusion, and only
    when the world comes near), and every beam's first hit, world and body together, matches
    trimesh + embreex on one combined mesh, with the plank and without."""
    w = box_world([((5.0, -7, 0), (5.2, 7, 2.5))] + [((0.1, -0.2, 0.78), (0.3, 0.2, 0.8))] * plank)
    sim = LidarSimulator(w, SensorConfig(tilt_deg=45.0, gimbal_rev_s=0.5))
    b = sim.beams(Trajectory.static((0, 0, 0)), 0.0, 0.5)
    t_hit, prim, _, _ = sim.hits(b)
    body = np.isfinite(b.t_body)
    in_front = body & (prim != len(sim.face_reflectivity) - 1)
    assert body.sum() > 5000 and (in_front.sum() > 100 if plank else in_front.sum() == 0)
    expect = embree_ranges(trimesh.util.concatenate([w.mesh, body_mesh()]), b.rays[:, :3], b.rays[:, 3:])
    np.testing.assert_array_equal(np.isfinite(t_hit), np.isfinite(expect))
    np.testing.assert_allclose(t_hit[np.isfinite(t_hit)], expect[np.isfinite(expect)], atol=1e-4)


def test_a_fixed_per_laser_bias_alone_moves_each_lasers_ranges_by_it(wall):
    bias = tuple(0.01 * (k % 4) for k in range(16))
    scans = [LidarSimulator(wall, FIXED, NoiseConfig(range_bias=b), self_occlusion=False).scan(
        Trajectory.static((0, 0, 0)), 0.0) for b in ((), bias)]
    (r0, _), (r1, _) = (ranges(s) for s in scans)
    laser = np.argsort(vlp16.RING)[scans[1].points["ring"]]
    assert len(r0) == len(r1)
    np.testing.assert_allclose(r1 - r0, np.asarray(bias)[laser], atol=1e-5)


def test_a_firing_stride_simulates_exactly_every_kth_firing_cycle(smoke_worlds):
    """A stride of 2 gives, in noise-free simulation, exactly the returns of the full table's even
    firing cycles (the same point at the same time), and half of its beams (rounded up)."""
    w = smoke_worlds[0]
    traj = Trajectory.static((-2.5, 0.1, 0.2))
    full = LidarSimulator(w, seed=3).scan(traj, 0.0)
    half = LidarSimulator(w, SensorConfig(firing_stride=2), seed=3).scan(traj, 0.0)
    cycle = SensorConfig().lidar.cycle_s  # a point's time is its cycle's start plus its laser's offset
    kept = np.floor(full.points["time"] / cycle + 1e-3).astype(int) % 2 == 0
    cycles = (len(full.points) + len(full.no_return)) // SensorConfig().lidar.lasers
    assert len(half.points) + len(half.no_return) == (cycles + 1) // 2 * SensorConfig().lidar.lasers
    np.testing.assert_array_equal(np.sort(full.points[kept], order=["time", "ring"]),
                                  np.sort(half.points, order=["time", "ring"]))
    with pytest.raises(Exception, match="firing_stride"):
        SensorConfig(firing_stride=0)


def test_the_training_profile_casts_fewer_rays_whatever_noise_is_drawn():
    """``profile="train"`` (the central ray of every 4th firing cycle, no jitter) applies to the noise
    the source holds when it builds its simulator (a randomised episode's too); ``full`` changes nothing."""
    from gapperc.sim.grid_source import LIDAR_PROFILES, LidarGridSource

    harsh = preset("harsh")
    noise, sensor = LIDAR_PROFILES["train"].apply(harsh, SensorConfig())
    assert noise.subrays == 1 and noise.angle_sigma == 0 and noise.range_sigma == harsh.range_sigma
    assert sensor.firing_stride == 4
    assert LIDAR_PROFILES["full"].apply(harsh, SensorConfig()) == (harsh, SensorConfig())
    src = LidarGridSource(noise="default", profile="train")
    src.noise = harsh  # as a randomised episode sets it before the reset
    src.world, src._seed = box_world([]), 0
    sim = src._simulator()
    assert sim.noise.subrays == 1 and sim.noise.drop_rate == harsh.drop_rate and sim.sensor.firing_stride == 4
    with pytest.raises(Exception, match="unknown lidar profile"):
        LidarGridSource(profile="fastest")

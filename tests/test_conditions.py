"""Conditions the tools can ask for: each physics, drive and start preset does to the MuJoCo robot
what its fields say, the condition travels into the results, and the robustness suite runs the
same episodes under each and renders its heat map in a real browser."""
from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from gapperc.errors import ConfigError
from gapperc.sim.conditions import SUITES, Condition
from gapperc.sim.physics import DRIVE_PRESETS, PHYSICS_PRESETS, RobotSim
from gapperc.sim.recovery import RecoveryConfig
from helpers import box_world, cli, refused
from test_evaluate import screenshot

OPEN = box_world([])
"""An open floor: nothing but the robot's own physics."""


def _drive(physics="nominal", drive="nominal", v=0.0, w=0.0, seconds=1.0) -> RobotSim:
    sim = RobotSim(OPEN, PHYSICS_PRESETS[physics], DRIVE_PRESETS[drive])
    sim.reset((0.0, 0.0, 0.0))
    for _ in range(int(round(seconds / 0.1))):
        sim.step(v, w)
    return sim


def test_worn_tracks_turn_slower_and_each_preset_reaches_the_model():
    """Spinning on the spot from rest for 0.3 s: worn tracks (60 % of the traction against 75 % of
    the turning resistance) leave the robot at least 10 % behind (later, both follow the command).
    Every preset's limits are the compiled model's actuator limits and yaw friction, for the load the
    last step measured."""
    from gapperc.sim.model import track_limits

    nominal, worn = (_drive(p, w=1.0, seconds=0.3).robot_state()[6] for p in ("nominal", "worn"))
    assert worn < 0.9 * nominal, (worn, nominal)
    for name, params in PHYSICS_PRESETS.items():
        sim = _drive(name, v=0.3, seconds=0.3)
        load = sim.track_loads()
        sim.step(0.3, 0.0)  # applies the limits of ``load``
        lim = track_limits(params, load)
        for i, track in enumerate(("track_left", "track_right")):
            assert sim.model.actuator(track).forcerange[1] == pytest.approx(lim.traction[i], rel=1e-4), name
        assert sim.model.actuator("lateral_grip").forcerange[1] == pytest.approx(lim.lateral, rel=1e-4)
        assert sim.model.dof_frictionloss[sim._dadr + 5] == pytest.approx(lim.turn), name
        if params.contact_traction:
            assert lim.traction[0] == pytest.approx(params.mu_long * load[0]) and load.sum() > 800, name


def test_a_heavy_payload_adds_its_mass_high_up():
    light, heavy = (RobotSim(OPEN, PHYSICS_PRESETS[p]) for p in ("nominal", "heavy"))
    body = light.model.body("base_link").id
    extra = float(heavy.model.body_subtreemass[body] - light.model.body_subtreemass[body])
    assert extra == pytest.approx(PHYSICS_PRESETS["heavy"].payload_mass - PHYSICS_PRESETS["nominal"].payload_mass)
    for s in (light, heavy):
        mujoco.mj_forward(s.model, s.data)
    assert heavy.data.subtree_com[body][2] > light.data.subtree_com[body][2] + 0.1


def test_a_laggy_drive_reaches_its_speed_later():
    """0.5 s of a full forward command: the laggy reference (0.5 s lag, half the acceleration)
    leaves the robot slower, and its speed never exceeds what its acceleration limit allows."""
    fast, slow = (_drive(drive=d, v=1.0, seconds=0.5).robot_state()[0] for d in ("nominal", "laggy"))
    assert slow < 0.75 * fast
    assert slow <= DRIVE_PRESETS["laggy"].accel_max * 0.5 + 0.05


def test_close_and_wide_starts_are_closer_and_wider(smoke_worlds):
    from gapperc.grid import GAP_ENTRY
    from gapperc.sim.envs import GapBehaviourEnv

    poses = {}
    for start in ("nominal", "close", "wide"):
        c = Condition(start=start)
        env = GapBehaviourEnv(worlds=smoke_worlds[:1], start=c.start_config)
        poses[start] = np.array([env.reset(seed=s)[1]["pose"] for s in range(60)])
    entry = np.asarray(smoke_worlds[0].meta.markers[GAP_ENTRY])[:2]
    dist = {k: np.linalg.norm(p[:, :2] - entry, axis=1).mean() for k, p in poses.items()}
    assert dist["close"] < dist["nominal"] - 0.3
    spread = {k: np.abs(np.angle(np.exp(1j * (p[:, 2] - np.median(p[:, 2]))))).max() for k, p in poses.items()}
    assert spread["wide"] > spread["nominal"] + 0.2


def test_the_condition_is_recorded_and_unknown_presets_refused(untrained):
    r = cli("evaluate-policy", untrained, "--worlds", "smoke", "--episodes", "1", "--physics", "worn", "--drive",
            "laggy", "--start", "close")
    assert r.returncode == 0, r.stderr
    cond = json.loads(r.stdout.strip().splitlines()[-1])["condition"]
    assert cond["presets"] == {"physics": "worn", "drive": "laggy", "noise": "default", "odometry": "none",
                               "start": "close"}
    assert cond["physics"]["mu_long"] == pytest.approx(0.6 * PHYSICS_PRESETS["nominal"].mu_long)
    assert cond["drive"]["lag_s"] == 0.5 and cond["start"]["closer_m"] == 0.5
    refused(cli("evaluate-policy", untrained, "--worlds", "smoke", "--physics", "icy"), "icy")
    refused(cli("evaluate-policy", untrained, "--worlds", "smoke", "--suite", "robust"), "--out")
    # a condition the grids cannot show: refused, not measured without it and recorded with it
    refused(cli("evaluate-policy", untrained, "--worlds", "smoke", "--noise", "harsh"), "--noise harsh cannot shape gt")
    refused(cli("evaluate-policy", untrained, "--worlds", "smoke", "--grid-source", "gt+view", "--noise", "harsh"),
            "gt+view grids")
    refused(cli("evaluate", "--worlds", "smoke", "--grid-source", "gt+noise", "--odometry", "harsh", "--out",
                "never"), "--odometry harsh cannot shape gt+noise")


@pytest.mark.slow
def test_the_robust_suite_runs_the_same_episodes_under_each_condition_and_renders(untrained, tmp_path):
    out = tmp_path / "suite"
    r = cli("evaluate-policy", untrained, "--worlds", "smoke", "--episodes", "1", "--suite", "robust", "--out", out,
            "--workers", "2")
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "suite.json").read_text())
    assert list(res["conditions"]) == list(SUITES["robust"]) and res["recovery"] is None
    worlds = None
    for label, c in res["conditions"].items():
        runs = c["runs"]
        assert c["successes"] == sum(e["success"] for e in runs) and c["episodes"] == len(runs) == 1
        lo, hi = c["interval_95"]
        assert 0 <= lo <= c["success_rate"] <= hi <= 1
        for t, v in c["by_door_type"].items():
            mine = [e["success"] for e in runs if e["door_type"] == t]
            assert v["success_rate"] == sum(mine) / len(mine)
        assert c["condition"]["presets"] == {k: getattr(SUITES["robust"][label], k) for k in c["condition"]["presets"]}
        seen = [(e["world"], e["seed"]) for e in runs]
        assert worlds is None or seen == worlds  # the same episodes in every condition
        worlds = seen
        assert f"  {label}" in r.stderr
        cond = SUITES["robust"][label]
        expect = [f"--noise {cond.noise}"] * (cond.noise != "default") + [f"--odometry {cond.odometry}"] * (
            cond.odometry != "none")  # gt grids take neither
        assert c["unreached"] == expect, label
    worst = res["conditions"]["worst case"]["condition"]
    assert worst["physics"]["turn_scale"] == PHYSICS_PRESETS["worn"].turn_scale
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") == 1 and "worst case" in page and "not on gt grids" in page
    img = screenshot(out / "report.html", tmp_path / "page.png", height=1200)
    assert img.shape[0] >= 1000 and (img.std(axis=2) > 30).mean() > 0.01  # the coloured heat map is drawn


def test_table_one_runs_under_a_condition_and_records_it(tmp_path):
    r = cli("evaluate", "--out", tmp_path / "ev", "--modes", "manual", "--grid-source", "gt", "--trials", "1",
            "--worlds", "smoke", "--gap-policy", "scripted", "--time-limit", "20", "--physics", "heavy", "--drive",
            "noisy")
    assert r.returncode == 0, r.stderr
    cond = json.loads((tmp_path / "ev" / "summary.json").read_text())["condition"]
    assert cond["presets"]["physics"] == "heavy" and cond["presets"]["drive"] == "noisy"
    assert cond["physics"]["payload_mass"] == PHYSICS_PRESETS["heavy"].payload_mass and cond["drive"]["noise"] == 0.1


def test_randomised_episodes_draw_their_condition_within_its_ranges_reproducibly(smoke_worlds):
    """Each episode of a randomised env draws physics, drive, start and (lidar) noise and odometry
    from the ranges, the same draws for the same seeds; without randomisation nothing is drawn."""
    from gapperc.sim.conditions import RANDOMISATIONS
    from gapperc.sim.envs import GapBehaviourEnv
    from gapperc.sim.grid_source import LidarGridSource

    dr = RANDOMISATIONS["robust"]
    nominal = PHYSICS_PRESETS["nominal"]

    def draws(seed_base):
        env = GapBehaviourEnv(worlds=smoke_worlds, grid_source=LidarGridSource(warmup=1), randomise=dr)
        out = []
        for s in range(6):
            _, info = env.reset(seed=seed_base + s)
            p, d = env.sim.params, env.sim.drive
            out.append((p.mu_long / nominal.mu_long, p.mu_lat / nominal.mu_lat,
                        p.turn_scale / nominal.turn_scale, p.payload_mass, d.lag_s, env.source.noise.range_sigma,
                        env.source.odometry.jitter_xy, *map(float, info["pose"])))
        return np.array(out)

    a, b = draws(0), draws(0)
    np.testing.assert_array_equal(a, b)
    for col, (lo, hi) in enumerate((dr.traction, dr.lateral_grip, dr.turn_resistance, dr.payload_mass_kg, dr.lag_s)):
        assert np.all((a[:, col] >= lo - 1e-9) & (a[:, col] <= hi + 1e-9)) and np.ptp(a[:, col]) > 0, col
    assert len(set(a[:, 5])) > 1 or len(set(a[:, 6])) > 1  # noise or odometry presets change
    plain = GapBehaviourEnv(worlds=smoke_worlds)
    plain.reset(seed=0)
    assert plain.sim.params == nominal and plain.sim.drive == DRIVE_PRESETS["nominal"]


def test_a_nominal_share_runs_that_share_of_episodes_nominal_with_the_sources_own_lidar(smoke_worlds):
    """``nominal_share`` of the episodes run the nominal physics, drive and start whole, and give the
    grid source back its own noise and odometry after a randomised episode changed them."""
    from dataclasses import replace

    from gapperc.sensors.noise import odometry_preset, preset
    from gapperc.sim.conditions import RANDOMISATIONS, START_PRESETS, Randomisation
    from gapperc.sim.envs import GapBehaviourEnv
    from gapperc.sim.grid_source import LidarGridSource

    dr = RANDOMISATIONS["suite"]
    rng = np.random.default_rng(0)
    draws = [dr.draw(rng) for _ in range(400)]
    whole = [d for d in draws if d[0] == PHYSICS_PRESETS["nominal"] and d[1] == DRIVE_PRESETS["nominal"]]
    assert 160 <= len(whole) <= 240  # binomial(400, 0.5): outside this with p < 1e-4
    assert all(d[2] == START_PRESETS["nominal"] and d[3] is None and d[4] is None for d in whole)
    assert all(d[3] is not None for d in draws if d not in whole)

    own_noise, own_odo = preset("default"), odometry_preset("none")
    always = replace(dr, noise=("harsh",), odometry=("harsh",), nominal_share=0.5)
    env = GapBehaviourEnv(worlds=smoke_worlds, grid_source=LidarGridSource(warmup=1), randomise=always)
    seen = set()
    for s in range(8):
        env.reset(seed=s)
        nominal = env.sim.params == PHYSICS_PRESETS["nominal"] and env.sim.drive == DRIVE_PRESETS["nominal"]
        lidar = (env.source.noise, env.source.odometry)
        assert lidar == ((own_noise, own_odo) if nominal else (preset("harsh"), odometry_preset("harsh")))
        seen.add(nominal)
    assert seen == {True, False}
    with pytest.raises(ConfigError, match="nominal_share"):
        Randomisation(nominal_share=1.5)


def test_a_randomised_training_config_reaches_every_member(smoke_worlds):
    """``randomise`` (and ``success_bonus``, ``contact_penalty``, ``recovery``) in the training config is
    the env's (every member of the rollout draws its own); an unknown name is refused in one line."""
    from gapperc.learn.online import OnlineConfig, make_sampler
    from gapperc.sim.conditions import RANDOMISATIONS

    sampler = make_sampler(OnlineConfig(worlds="smoke", envs=2, workers=1, randomise="robust", success_bonus=5.0,
                                        contact_penalty=0.3, recovery="backoff"), smoke_worlds)
    try:
        assert [e.randomise for e in sampler.env.envs] == [RANDOMISATIONS["robust"]] * 2
        assert [(e.success_bonus, e.contact_penalty) for e in sampler.env.envs] == [(5.0, 0.3)] * 2
        assert [e.watchdog.config for e in sampler.env.envs] == [RecoveryConfig()] * 2
    finally:
        sampler.close()
    nominal = make_sampler(OnlineConfig(worlds="smoke", envs=1, workers=1), smoke_worlds)
    assert nominal.env.envs[0].randomise is None and nominal.env.envs[0].watchdog is None
    nominal.close()


def test_an_unknown_randomisation_is_refused(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('randomise = "everything"\n')
    refused(cli("train", "gap-policy", "--out", tmp_path / "x", "--config", bad, "--worlds", "smoke"), "everything")

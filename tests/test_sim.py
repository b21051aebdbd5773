"""MuJoCo robot, environments and scripted behaviours against physics and geometry we know."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gapperc.perception
import gapperc.sim  # noqa: F401  (registers the environments)
from gapperc import robot
from gapperc.sim import BehaviourSelectionEnv, GapBehaviourEnv, RobotSim
from gapperc.grid import wrap_angle
from gapperc.sim.labels import polar
from gapperc.sim.passability import attempt_gap
from gapperc.sim.rewards import COEFFS, gap_reward, gap_reward_terms
from gapperc.sim.scripted import Context, scripted_gap
from gapperc.sim.vector import make_vector_env
from gapperc.world import DoorwayConfig, make_doorway
from helpers import assert_stopped_at_face, box_world, facing_the_wall_beside


@pytest.mark.parametrize("env_id", ["gapperc/GapBehaviour-v0", "gapperc/BehaviourSelection-v0"])
def test_check_env_and_determinism(env_id, smoke_worlds):
    env = gym.make(env_id, worlds=smoke_worlds)
    check_env(env.unwrapped, skip_render_check=True)

    def rollout(seed):
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        poses = []
        for _ in range(15):
            obs, *_ , info = env.step(env.action_space.sample())
            poses.append(info["pose"])
        return np.array(poses), obs["grid"]

    a, ga = rollout(3)
    b, gb = rollout(3)
    c, _ = rollout(4)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ga, gb)
    assert not np.allclose(a, c)


def test_drives_into_wall_and_stops():
    wall_x = 3.0
    sim = RobotSim(box_world([((wall_x, -5, 0), (wall_x + 0.2, 5, 2.5))]))
    sim.reset((0.0, 0.0, 0.0))
    for _ in range(80):
        sim.step(1.0, 0.0)
    assert_stopped_at_face(sim, wall_x, (1.0, 0.0))


def test_pure_yaw_rate_turns_on_the_spot():
    sim = RobotSim(box_world([]))
    sim.reset((1.0, -1.0, 0.3))
    for _ in range(30):
        sim.step(0.0, 1.0)
    p = sim.pose2d()
    assert np.hypot(p[0] - 1.0, p[1] + 1.0) < 0.03
    assert wrap_angle(p[2] - 0.3) > 1.5


def test_pushed_leaf_swings_and_springs_back():
    w = make_doorway(DoorwayConfig(leaf_angle_deg=(90, 90)), seed=2, door_type="single")
    leaf = next(p for p in w.parts if p.kind == "leaf")
    hinge = np.asarray(leaf.hinge[0])
    side = 1.0 if w.meta.params["hinge_side"] == "left" else -1.0
    # the leaf stands along +x from its hinge; push its face sideways, from beyond its free end's side
    sim = RobotSim(w)
    sim.reset((hinge[0] + 0.6, hinge[1] + side * 1.2, -side * np.pi / 2))
    for _ in range(25):
        sim.step(0.4, 0.0)
    pushed = sim.leaf_angles()[0]
    assert abs(pushed) > 0.1
    for _ in range(15):
        sim.step(-0.5, 0.0)
    for _ in range(40):
        sim.step(0.0, 0.0)
    assert abs(sim.leaf_angles()[0]) < abs(pushed) * 0.5


def test_a_leaf_holds_against_its_closer_as_its_parameters_say():
    """A torque about the hinge below the hinge's dry friction does not move a leaf; a larger one
    holds it where the closer's spring and the friction balance it, (torque - friction) / stiffness,
    and it gets there at the rate the damping allows."""
    from gapperc.sim.model import RobotParams

    w = make_doorway(DoorwayConfig(leaf_angle_deg=(90, 90)), seed=2, door_type="single")
    leaf = next(p for p in w.parts if p.kind == "leaf")
    prm = RobotParams()
    for torque, expect in ((0.8 * prm.leaf_friction, 0.0), (20.0, (20.0 - prm.leaf_friction) / prm.leaf_stiffness)):
        sim = RobotSim(w)
        sim.reset((-4.0, 0.0, 0.0))  # far from the door
        body = sim.model.body(leaf.name).id
        axis = np.asarray(leaf.hinge[1], float)
        sim.data.xfrc_applied[body, 3:] = np.sign(leaf.hinge[2]) * torque * axis  # further open (its angle grows)
        sim.step(0.0, 0.0)
        early = abs(sim.leaf_angles()[0])
        for _ in range(200):
            sim.step(0.0, 0.0)
        assert abs(abs(sim.leaf_angles()[0]) - expect) < 0.03, (torque, sim.leaf_angles(), expect)
    # from rest, 0.1 s in, the damping has let it move at most (torque - friction) / damping rad/s
    assert early <= (20.0 - prm.leaf_friction) / prm.leaf_damping * 0.1 + 1e-3


def test_narrow_gap_blocked_wide_gap_passed():
    narrow = make_doorway(DoorwayConfig(width=(0.72, 0.74)), seed=5, door_type="plain")
    wide = make_doorway(DoorwayConfig(width=(0.85, 0.85)), seed=5, door_type="plain")
    assert not attempt_gap(narrow).success
    r = attempt_gap(wide)
    assert r.success and r.pose[0] > 0


def test_reward_terms_known_transition():
    # one step of 0.1 m straight at a target 2 m ahead, heading 0.2 rad off, turning 0.5 rad/s
    t = gap_reward_terms((0, 0), (0.1, 0), 0.2, (2.0, 0.0), 0.5, 0.1, -0.05, [0.5, 0.5], [0.5, 0.0], -0.2)
    assert t["r_v"] == pytest.approx(1.0)
    assert t["r_theta"] == pytest.approx(0.2)
    assert t["r_a"] == pytest.approx(0.5)
    assert t["r_phi"] == pytest.approx(0.15)
    assert t["r_s"] == pytest.approx(0.25)
    assert t["r_back"] == pytest.approx(0.2)
    assert gap_reward(t) == pytest.approx(1.5 - 0.02 - 0.025 - 0.1125 - 0.00025 - 0.05)
    assert COEFFS == {"r_v": 1.5, "r_theta": -0.1, "r_a": -0.05, "r_phi": -0.75, "r_s": -0.001, "r_back": -0.25}


def test_start_distribution_and_target_switch(smoke_worlds):
    env = GapBehaviourEnv(worlds=smoke_worlds)
    for seed in range(20):
        _, info = env.reset(seed=seed)
        assert info["target"] == "m2"
        w = env.world
        n = np.asarray(w.meta.normal)
        c = np.asarray(w.meta.markers[1])[:2] - 1.5 * n[:2]  # 1.5 m before the entrance, world m2
        p = info["pose"]
        assert np.hypot(*(p[:2] - c)) <= 1.5 + 1e-6
        assert abs(wrap_angle(p[2] - np.arctan2(n[1], n[0]))) <= 1.5 + 1e-6
    # put the robot on m2: the target becomes m3, through the gap
    m2 = np.asarray(env.world.meta.markers[1])
    env.reset(seed=0, options={"pose": [m2[0] - 0.3, m2[1], 0.0]})
    _, _, _, _, info = env.step([0.5, 0.0])
    assert info["target"] == "m3"


def test_command_observation_is_the_last_command_applied(smoke_worlds):
    env = GapBehaviourEnv(worlds=smoke_worlds)
    obs, _ = env.reset(seed=0)
    assert obs["command"].tolist() == [0.0, 0.0]
    obs, *_ = env.step([2.0, -0.25])  # v beyond the range: the drive gets 1.0
    assert obs["command"].tolist() == [1.0, -0.25] and obs["command"].dtype == np.float32
    assert env.observation_space.contains(obs)
    obs, *_ = env.step([-0.5, 0.75])
    assert obs["command"].tolist() == [-0.5, 0.75]
    obs, _ = env.reset(seed=1)
    assert obs["command"].tolist() == [0.0, 0.0]
    # the selection env shows the command whichever behaviour gave it
    sel = BehaviourSelectionEnv(worlds=smoke_worlds, behaviour_stack="go_to_goal")
    sel.reset(seed=0)
    obs, _, _, _, info = sel.step([0.0])
    assert np.array_equal(obs["command"], info["command"]) and np.abs(info["command"]).max() > 0


def _rear_past_wall(world, pose) -> bool:
    """The footprint's rearmost corner beyond the wall's exit face (the gap's normal is +x here)."""
    m = world.meta
    assert np.allclose(m.normal, (1, 0, 0))
    c, s = np.cos(pose[2]), np.sin(pose[2])
    xs = [pose[0] + c * dx - s * dy for dx in (-0.7, 0.7) for dy in (-0.39, 0.39)]
    return min(xs) > m.gap_centre[0] + m.wall_thickness / 2


def test_gap_episode_succeeds_only_once_the_footprint_has_crossed_the_wall():
    w = make_doorway(DoorwayConfig(width=(0.86, 0.86)), seed=3, door_type="plain")
    m3 = np.asarray(w.meta.markers[2])
    env = GapBehaviourEnv(worlds=[w])
    # within reach of m3 but the rear still in the wall's thickness: not yet a success
    for back in (0.45, 0.3, 0.15):
        env.reset(seed=0, options={"pose": [m3[0] - back, m3[1], 0.0]})
        env.target = 2
        *_, term, _, info = env.step([0.0, 0.0])
        assert not _rear_past_wall(w, info["pose"]) and not info["success"] and not term
    # driven by the scripted behaviour from its start distribution: success comes, and only past the wall
    successes = 0
    for seed in range(4):
        _, info = env.reset(seed=seed)
        for _ in range(env.max_steps):
            ctx = Context(w, env.sim.pose2d(), m3[:2])
            _, _, term, trunc, info = env.step(scripted_gap(None, ctx))
            if info["success"]:
                assert _rear_past_wall(w, info["pose"]) and info["target"] == "m3"
                successes += 1
            if term or trunc:
                break
    assert successes >= 3


def test_a_success_bonus_is_paid_once_on_the_step_that_gets_through():
    """The same scripted drive with and without ``success_bonus``: the rewards are the paper's on
    every step but the successful one, which carries the bonus on top; a negative bonus is refused."""
    from gapperc.errors import ConfigError
    from gapperc.learn.online import OnlineConfig

    w = make_doorway(DoorwayConfig(width=(0.86, 0.86)), seed=3, door_type="plain")
    m3 = np.asarray(w.meta.markers[2])

    def drive(env):
        env.reset(seed=1)
        rewards, success = [], []
        for _ in range(env.max_steps):
            _, r, term, trunc, info = env.step(scripted_gap(None, Context(w, env.sim.pose2d(), m3[:2])))
            rewards.append(r)
            success.append(info["success"])
            if term or trunc:
                break
        return np.array(rewards), np.array(success)

    paper, ok = drive(GapBehaviourEnv(worlds=[w]))
    bonus, ok2 = drive(GapBehaviourEnv(worlds=[w], success_bonus=20.0))
    assert ok[-1] and ok.sum() == 1 and np.array_equal(ok, ok2)
    np.testing.assert_array_equal(bonus[:-1], paper[:-1])
    assert bonus[-1] == pytest.approx(paper[-1] + 20.0)
    with pytest.raises(ConfigError, match="success_bonus"):
        OnlineConfig(success_bonus=-1.0)
    with pytest.raises(ConfigError, match="success_bonus"):
        OnlineConfig(task="selector", success_bonus=5.0)


def test_a_contact_penalty_is_taken_from_every_step_that_touches_the_world():
    """Full forward from beside the opening into the wall, with and without ``contact_penalty``: the
    rewards differ by the penalty on exactly the steps on which the robot touched the wall."""
    w = make_doorway(DoorwayConfig(width=(0.82, 0.82)), seed=3, door_type="plain")
    pose = facing_the_wall_beside(w)
    runs = []
    for penalty in (0.0, 0.3):
        env = GapBehaviourEnv(worlds=[w], contact_penalty=penalty)
        env.reset(seed=1, options={"pose": pose})
        runs.append(np.array([(env.step([1.0, 0.0])[1], env.sim.touched) for _ in range(60)]))
    (paper, touched), (penalised, touched2) = runs[0].T, runs[1].T
    assert np.array_equal(touched, touched2) and 0 < touched.sum() < len(touched)
    np.testing.assert_allclose(paper - penalised, 0.3 * touched)


def test_footprint_corners_match_rotation():
    pose = np.array([[1.0, 2.0, np.pi / 2]])
    c = robot.footprint_corners(pose)[0]
    np.testing.assert_allclose(c, [[1 - 0.39, 2.7], [1 + 0.39, 2.7], [1 + 0.39, 1.3], [1 - 0.39, 1.3]], atol=1e-9)


def test_selection_labels_match_geometry(smoke_worlds):
    env = BehaviourSelectionEnv(worlds=smoke_worlds)
    obs, info = env.reset(seed=1)
    for _ in range(40):
        obs, r, term, trunc, info = env.step([1.0 if info["tau_label"] else 0.0])
        w, p = env.world, info["pose"]
        m = np.asarray(w.meta.markers)
        np.testing.assert_allclose(info["aux"][0], w.meta.width)
        np.testing.assert_allclose(info["aux"][1], np.hypot(*(m[1, :2] - p[:2])), atol=1e-4)
        np.testing.assert_allclose(info["aux"][4], wrap_angle(np.arctan2(*(m[2, :2] - p[:2])[::-1]) - p[2]), atol=1e-4)
        assert r == pytest.approx(1.0)  # τ equal to its label scores 1
        goal = m[0] if info["target"] == "m1" else m[3]
        np.testing.assert_allclose(obs["goal"], polar(p, goal), atol=1e-4)


def test_vector_env_truncates_at_180_steps_with_final_obs(smoke_worlds):
    env = make_vector_env(2, worlds=smoke_worlds)
    env.reset(seed=0)
    for t in range(180):
        obs, rew, term, trunc, info = env.step(np.zeros((2, 2)))  # standing still: never succeeds
    assert trunc.all() and not term.any()
    assert info["_final_obs"].all() and info["final_obs"][0]["grid"].shape == (1, 80, 80)
    assert obs["state"].shape == (2, 5, 7) and rew.shape == (2,)


def test_subprocess_vector_env_matches_in_process(smoke_worlds):
    a = make_vector_env(4, workers=1, worlds=smoke_worlds)
    b = make_vector_env(4, workers=2, worlds=smoke_worlds)
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    acts = np.tile([[0.6, 0.2]], (4, 1))
    for _ in range(5):
        oa, ra, *_ = a.step(acts)
        ob, rb, *_ = b.step(acts)
    np.testing.assert_array_equal(oa["grid"], ob["grid"])
    np.testing.assert_allclose(ra, rb)
    b.close()


@pytest.mark.parametrize("source", ["lidar", "gt+noise"])
def test_other_grid_sources(source, smoke_worlds):
    env = GapBehaviourEnv(worlds=smoke_worlds[:1], grid_source=source)
    m2 = np.asarray(smoke_worlds[0].meta.markers[1])
    obs, _ = env.reset(seed=0, options={"pose": [m2[0] - 1.0, m2[1], 0.0]})
    for _ in range(3):
        obs, *_ = env.step([0.5, 0.0])
    g = obs["grid"][0]
    gt = gapperc.perception.ground_truth_grids(env.world, env.sim.pose2d()[None])[0]
    assert g.shape == (80, 80) and 0.05 < g.mean() < 0.9
    # both see the wall ahead where the ground truth has it
    wall_rows = np.flatnonzero(gt[:, :30].mean(1) > 0.5)
    assert len(wall_rows) and g[wall_rows.min():wall_rows.max() + 1, :30].mean() > 0.5


def test_merged_infos_keep_one_entry_per_member_when_a_worker_lacks_a_key():
    from gapperc.sim.vector import _merge_infos

    a = {"command": np.ones((2, 2)), "success": np.array([False, True])}
    b = {"success": np.array([False])}  # this worker's only member was just reset: no command yet
    out = _merge_infos([a, b], [2, 1])
    assert len(out["command"]) == 3 and out["command"][2] is None
    np.testing.assert_array_equal(out["command"][1], [1.0, 1.0])
    np.testing.assert_array_equal(out["success"], [False, True, False])


def test_odometry_presets_give_the_pose_error_their_fields_say():
    """Over many runs of each preset: the position drift grows at ``drift_per_m`` in a direction
    drawn per run, the heading drift at ``yaw_drift_per_m`` with either sign, and what is left about
    those lines is white noise of ``jitter_xy`` and ``jitter_yaw``."""
    from gapperc.sensors.noise import ODOMETRY_PRESETS, OdometryRun

    d = np.linspace(0.0, 20.0, 201)
    design = np.c_[np.ones_like(d), d]
    for name, n in ODOMETRY_PRESETS.items():
        rates, yaw_rates, res_xy, res_yaw, dirs = [], [], [], [], []
        for run in range(300):
            o = OdometryRun(n, np.random.default_rng(run))
            err = np.array([o.believed(np.zeros(6), x) for x in d])  # (201, 6): the true pose is 0
            coef, *_ = np.linalg.lstsq(design, err[:, [0, 1, 5]], rcond=None)
            rates.append(np.hypot(*coef[1, :2]))
            dirs.append(np.arctan2(coef[1, 1], coef[1, 0]))
            yaw_rates.append(coef[1, 2])
            res = err[:, [0, 1, 5]] - design @ coef
            res_xy.append(res[:, :2].std())
            res_yaw.append(res[:, 2].std())
        assert np.mean(rates) == pytest.approx(n.drift_per_m, abs=0.002 * n.jitter_xy + 1e-12), name
        assert np.mean(np.abs(yaw_rates)) == pytest.approx(n.yaw_drift_per_m, abs=0.002 * n.jitter_yaw + 1e-12)
        assert np.mean(res_xy) == pytest.approx(n.jitter_xy, rel=0.05, abs=1e-12), name
        assert np.mean(res_yaw) == pytest.approx(n.jitter_yaw, rel=0.05, abs=1e-12), name
        if n.yaw_drift_per_m:  # either way, about as often; the direction anywhere on the circle
            assert 0.35 < np.mean(np.asarray(yaw_rates) > 0) < 0.65, name
            assert 0.2 < np.mean(np.cos(dirs) > 0) < 0.8 and 0.2 < np.mean(np.sin(dirs) > 0) < 0.8, name


@pytest.mark.parametrize("preset", ["none", "harsh"])
def test_the_lidar_grid_source_fuses_with_the_presets_pose_error(preset, smoke_worlds):
    """The poses the lidar source fuses with: exact under ``none``; under ``harsh`` off the true
    ones by jitter that changes from revolution to revolution, on top of the drift."""
    from gapperc.sensors.noise import odometry_preset
    from gapperc.sim.grid_source import LidarGridSource

    revs = []
    src = LidarGridSource(noise="none", odometry=preset, warmup=1, on_revolution=revs.append)
    env = GapBehaviourEnv(worlds=smoke_worlds[:1], grid_source=src)
    env.reset(seed=3)
    for _ in range(30):
        env.step([0.6, 0.0])
    ends = np.array([r.scan.end for r in revs[1:]])
    err = np.array([r.believed.at(np.array([t]))[0] - r.true.at(np.array([t]))[0] for r, t in zip(revs[1:], ends)])
    if preset == "none":
        assert np.all(err == 0.0)
        return
    n = odometry_preset(preset)
    step = np.diff(err[:, [0, 1, 5]], axis=0)  # the drift adds < 1 mm a step; the jitter is new each step
    assert np.std(step[:, :2]) == pytest.approx(np.sqrt(2) * n.jitter_xy, rel=0.35)
    assert np.std(step[:, 2]) == pytest.approx(np.sqrt(2) * n.jitter_yaw, rel=0.35)
    # each revolution starts where the last one's believed pose ended
    for a, b in zip(revs[1:], revs[2:]):
        np.testing.assert_allclose(a.believed.poses[-1], b.believed.poses[0])


def test_the_lidar_grid_source_fuses_each_revolution_once(smoke_worlds):
    """The warm-up's revolutions, then one per control step: none fused twice (the reset's
    observation used to re-simulate the warm-up's last revolution and fuse it again)."""
    from gapperc.sim.grid_source import LidarGridSource

    revs = []
    src = LidarGridSource(noise="none", warmup=3, on_revolution=revs.append)
    env = GapBehaviourEnv(worlds=smoke_worlds[:1], grid_source=src)
    env.reset(seed=1)
    assert len(revs) == 3
    first = env.grid.copy()
    for _ in range(4):
        env.step([0.5, 0.0])
    stamps = np.array([r.scan.stamp for r in revs])
    np.testing.assert_allclose(stamps, np.arange(7) * 0.1, atol=1e-9)
    assert np.array_equal(first, (revs[2].states != 0).astype(np.uint8))

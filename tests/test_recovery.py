"""The recovery watchdog in the real MuJoCo model: a robot pushing against a jamb backs off, a robot
driving freely (even one slow to accelerate) never does, and the watchdog judges only by the speed
the robot measures."""
from __future__ import annotations

import numpy as np
import pytest

from gapperc import robot
from gapperc.errors import ConfigError
from gapperc.sim.envs import GapBehaviourEnv
from gapperc.sim.physics import DRIVE_PRESETS, RobotSim
from gapperc.sim.recovery import Recovery, RecoveryConfig, WithRecovery, recovery_preset
from helpers import box_world, facing_the_wall_beside
from test_track_physics import WALL_X, gap_world


def drive(sim: RobotSim, action, seconds: float, watchdog: Recovery | None = None):
    """Drive the constant normalised ``action`` for ``seconds``, through ``watchdog`` when given;
    each step's x (m) and the [v, w] that reached the robot."""
    xs, sent = [], []
    for _ in range(int(round(seconds / 0.1))):
        a = np.asarray(action, np.float32)
        if watchdog is not None:
            a = watchdog.filter({"state": sim.robot_state()[None]}, a)
        sim.step(float(a[0]) * sim.drive.v_max, float(a[1]) * sim.drive.w_max)
        xs.append(sim.pose2d()[0])
        sent.append(a)
    return np.array(xs), np.array(sent)


def jamb_sim() -> RobotSim:
    """The robot 0.8 m before a 1.08 m opening, 0.3 m off its centre line: driven straight, its front
    left hub strikes the jamb and the robot stays pressed against it, half-turned."""
    sim = RobotSim(gap_world(robot.WIDTH_M + 0.3))
    sim.reset((WALL_X - robot.LENGTH_M / 2 - 0.8, 0.3, 0.0))
    return sim


def test_a_robot_pushing_against_a_jamb_backs_off_and_tries_again():
    """Full forward into a jamb for 20 s. Alone, the robot stays pressed against it. With the
    watchdog it backs off a back-off's worth (0.5 normalised for 1.5 s: at least 0.3 m) and drives in
    again, as many times as ``max_tries`` allows and no more."""
    cfg = RecoveryConfig(max_tries=3)
    pressed, _ = drive(jamb_sim(), (1.0, 0.0), 20.0)
    assert np.ptp(pressed[-100:]) < 0.02

    watchdog = Recovery(cfg)
    xs, sent = drive(jamb_sim(), (1.0, 0.0), 20.0, watchdog)
    assert watchdog.tries == cfg.max_tries
    starts = np.flatnonzero(np.diff((sent[:, 0] < 0).astype(int)) == 1) + 1
    assert len(starts) == cfg.max_tries
    for s in starts:
        assert np.all(sent[s:s + cfg.back_steps, 0] == cfg.back_command)
        assert xs[s - 1] - xs[s:s + cfg.back_steps + 5].min() > 0.3  # it moved back
        assert xs[s + cfg.back_steps + 20] > xs[s:s + cfg.back_steps + 5].min() + 0.2  # and in again
    assert np.all(sent[starts[-1] + cfg.back_steps:, 0] == 1.0)  # tries spent: the behaviour keeps it


@pytest.mark.parametrize("drive_preset", ["nominal", "laggy"])
def test_a_robot_driving_freely_never_backs_off(drive_preset):
    """Full forward on an open floor from standstill, and a slow forward crawl: the robot moves as
    commanded, so the watchdog never fires, even with half the acceleration and 0.5 s of lag."""
    for action in ((1.0, 0.0), (0.35, 0.8)):
        sim = RobotSim(box_world([]), drive=DRIVE_PRESETS[drive_preset])
        sim.reset((-6.0, 0.0, 0.0))
        watchdog = Recovery()
        _, sent = drive(sim, action, 10.0, watchdog)
        assert watchdog.tries == 0 and np.array_equal(sent, np.tile(np.float32(action), (len(sent), 1)))


def test_the_back_off_turns_against_the_behaviours_turn():
    """With ``back_turn`` the back-off steers opposite to the mean turn that led into the wall (here
    an opening 0.5 cm narrower than the hull, straight ahead)."""
    for w in (0.2, -0.2):
        watchdog = Recovery(RecoveryConfig(back_turn=0.5))
        sim = RobotSim(gap_world(robot.WIDTH_M - 0.005))
        sim.reset((WALL_X - robot.LENGTH_M / 2 - 0.3, 0.0, 0.0))
        _, sent = drive(sim, (1.0, w), 8.0, watchdog)
        backing = sent[sent[:, 0] < 0]
        assert watchdog.tries >= 1 and np.all(backing[:, 1] == -0.5 * np.sign(w))


def test_impossible_recoveries_are_refused():
    with pytest.raises(ConfigError, match="back_command"):
        RecoveryConfig(back_command=0.5)
    with pytest.raises(ConfigError, match="window_steps"):
        RecoveryConfig(window_steps=0)
    with pytest.raises(ConfigError, match="unknown recovery preset 'reverse'; known: none, backoff"):
        recovery_preset("reverse")


def test_under_a_selector_the_watch_starts_over_when_the_stack_drove_in_between():
    """The selection env runs the gap behaviour only while τ > 0.5. Forced on at a gap too narrow
    for the robot, the watched scripted behaviour backs off; a step of something else (the previous
    command, ``obs["command"]``, not the watchdog's) drops any back-off under way and the window."""
    from gapperc.sim.envs import BehaviourSelectionEnv
    from gapperc.sim.scripted import scripted_gap
    from gapperc.world import DoorwayConfig, make_doorway

    world = make_doorway(DoorwayConfig(width=(0.72, 0.72), door_types=("plain",), clutter=(0, 0)), seed=5)
    behaviour = WithRecovery(scripted_gap, RecoveryConfig(max_tries=2))
    env = BehaviourSelectionEnv(worlds=[world], gap_behaviour=behaviour, max_steps=400)
    env.reset(seed=1)
    sent, xs = [], []
    for _ in range(400):
        _, _, term, trunc, info = env.step(np.ones(1, np.float32))
        sent.append(info["command"])
        xs.append(env.sim.pose2d()[0])
        if term or trunc:
            break
    sent = np.array(sent)
    assert behaviour.watchdog.tries == 2 and (sent[:, 0] == RecoveryConfig().back_command).sum() == 2 * 15
    env.reset(seed=1)
    assert behaviour.watchdog.tries == 0  # a new episode resets the behaviour's memory

    watchdog = behaviour.watchdog
    obs = {"state": np.zeros((5, 7), np.float32), "command": np.zeros(2, np.float32)}
    for _ in range(RecoveryConfig().window_steps):
        a = watchdog.filter(obs, np.array([1.0, 0.0], np.float32))
        obs["command"] = a
    assert watchdog.backing and a[0] < 0
    obs["command"] = np.array([0.3, 0.1], np.float32)  # the stack drove the last step
    assert np.array_equal(watchdog.filter(obs, np.array([1.0, 0.0], np.float32)), [1.0, 0.0])
    assert not watchdog.backing


def test_evaluate_policy_records_the_recovery_and_refuses_an_unknown_one(tmp_path, untrained):
    import csv
    import json

    from helpers import cli, refused

    out = tmp_path / "ev"
    r = cli("evaluate-policy", untrained, "--worlds", "smoke", "--episodes", "2", "--recovery", "backoff",
            "--out", out)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["recovery"] == RecoveryConfig().record()
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    assert [int(x["backoffs"]) for x in rows] == [e["backoffs"] for e in summary["episodes"]]
    refused(cli("evaluate-policy", untrained, "--worlds", "smoke", "--recovery", "reverse"), "reverse")
    suite = tmp_path / "suite"
    r = cli("evaluate-policy", untrained, "--worlds", "smoke", "--episodes", "1", "--suite", "robust",
            "--recovery", "backoff", "--out", suite)
    assert r.returncode == 0, r.stderr
    assert json.loads((suite / "suite.json").read_text())["recovery"] == RecoveryConfig().record()
    assert "Recovery watchdog: window_steps 20, " in (suite / "report.html").read_text()


def test_the_watch_spans_only_its_window():
    """A robot that moved, then stopped while pushing, is wedged after ``window_steps`` steps of it,
    whatever came before, for any window down to one step."""
    for window in (1, 5):
        watchdog = Recovery(RecoveryConfig(window_steps=window))
        moving = {"state": np.full((5, 7), 1.0, np.float32)}
        for _ in range(30):
            assert watchdog.filter(moving, np.array([1.0, 0.0], np.float32))[0] == 1.0
        still = {"state": np.zeros((5, 7), np.float32)}
        sent = [watchdog.filter(still, np.array([1.0, 0.0], np.float32))[0] for _ in range(window)]
        assert sent[-1] < 0 and all(v == 1.0 for v in sent[:-1]) and watchdog.tries == 1


def test_in_the_training_env_a_back_off_is_one_step_with_the_rewards_it_drove(smoke_worlds):
    """``GapBehaviourEnv(recovery=...)``, driven full forward into the wall beside the opening: the step
    on which the watchdog fires runs the whole back-off inside it. A plain env given the same actions
    as they reached the robot (forward, then ``back_steps`` of the back-off's command) lands on the
    same pose at the same step count, and its rewards over those steps sum to the one step's."""
    cfg = RecoveryConfig(max_tries=1)
    w = smoke_worlds[0]
    pose = facing_the_wall_beside(w)
    watched, plain = GapBehaviourEnv([w], recovery=cfg), GapBehaviourEnv([w])
    for env in (watched, plain):
        env.reset(seed=1, options={"world_index": 0, "pose": pose})
    forward, back = np.array([1.0, 0.0]), np.array([cfg.back_command, 0.0])
    fired = 0
    while watched.steps < 120:
        _, reward, *_, info = watched.step(forward)
        n = info.get("backoff_steps", 0)
        fired += n > 0
        expected = sum(plain.step(back if n else forward)[1] for _ in range(max(n, 1)))
        assert plain.steps == watched.steps and np.allclose(plain.sim.pose2d(), watched.sim.pose2d())
        assert reward == pytest.approx(expected)
        if n:
            assert n == cfg.back_steps and np.allclose(watched._obs()["command"], back)
    assert fired == 1 and watched.watchdog.tries == 1
    watched.reset(seed=1)
    assert watched.watchdog.tries == 0


def test_a_training_config_names_a_known_recovery_for_the_gap_policy():
    from gapperc.learn.online import OnlineConfig

    assert OnlineConfig(recovery="backoff").recovery == "backoff"
    with pytest.raises(ConfigError, match="unknown recovery preset 'sometimes'"):
        OnlineConfig(recovery="sometimes")
    with pytest.raises(ConfigError, match="recovery is for the gap policy"):
        OnlineConfig(task="selector", recovery="backoff")

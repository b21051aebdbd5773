"""`gapperc evaluate`: Table I's trials, their replay, the stack's reason to fail, the outputs and
the report page in a real headless browser."""
from __future__ import annotations

import csv
import json
import shutil
import subprocess
from dataclasses import replace

import numpy as np
import pytest

from gapperc.evaluate.table1 import read_trials
from gapperc.evaluate.trials import EvalConfig, Operator, chooser, run_trial
from helpers import cli, digest, refused


def _env(worlds, grid_source="gt", gap_behaviour=None):
    from gapperc.sim.envs import BehaviourSelectionEnv
    from gapperc.sim.scripted import scripted_gap

    return BehaviourSelectionEnv(worlds=worlds, grid_source=grid_source, gap_behaviour=gap_behaviour or scripted_gap,
                                 max_steps=2000)


@pytest.fixture(scope="module")
def test_worlds():
    from gapperc.world import make_world_set

    return make_world_set("test")[:2]


class Forced:
    """τ fixed for the whole trial."""

    actions = 1

    def __init__(self, tau):
        self.value = tau

    def tau(self, env, obs):
        return self.value


@pytest.mark.slow
def test_a_trial_replays_byte_for_byte_from_its_seed(test_worlds, untrained):
    cfg = EvalConfig(grid_source="gt", time_limit_s=20, stall_s=5, gap_policy=str(untrained))
    a_env, b_env = _env(test_worlds), _env(test_worlds)
    run_trial(b_env, "stack", Operator("stack"), 1, 7, cfg)  # another trial first: nothing may carry over
    a, ta = run_trial(a_env, "manual", Operator("manual"), 0, 11, cfg)
    b, tb = run_trial(b_env, "manual", Operator("manual"), 0, 11, cfg)
    assert a == b
    assert ta.poses.tobytes() == tb.poses.tobytes() and ta.behaviours.tobytes() == tb.behaviours.tobytes()
    # a different seed starts elsewhere
    _, tc = run_trial(_env(test_worlds), "manual", Operator("manual"), 0, 12, cfg)
    assert not np.allclose(tc.poses[0], ta.poses[0])


@pytest.mark.parametrize("grid_source", ["gt", "lidar"])
def test_the_stack_reaches_m1_and_then_finds_no_path(test_worlds, grid_source):
    """On the paper's gaps (0.80-0.85 m, narrower than the footprint plus its margin) the stack,
    planning on the three-state map, drives to m1 and stops there for want of a path: the paper's
    reason, with lidar grids as with ground truth."""
    cfg = EvalConfig(grid_source=grid_source, time_limit_s=40, stall_s=4)
    env = _env(test_worlds, grid_source)
    row, trace = run_trial(env, "stack", Operator("stack"), 0, 3, cfg)
    assert row.reached_m1 and not row.success and not row.through_gap
    assert row.cause == "no_path"
    assert row.gap_behaviour_s == 0 and row.path_follow_s > 0
    m1 = np.asarray(test_worlds[0].meta.markers[0])[:2]
    assert np.hypot(*(trace.poses[:, :2] - m1).T).min() < 0.5  # the trace agrees with the flag


class BinaryStack:
    """The behaviour stack handed the policies' binary grid instead of the three states."""

    def __init__(self):
        from gapperc.sim.behaviours import StackController

        self.inner, self.last = StackController(), None

    def __call__(self, obs, ctx):
        action = self.inner({k: v for k, v in obs.items() if k != "states"}, ctx)
        self.last = self.inner.last
        return action


def test_the_stack_on_the_binary_lidar_grid_stays_boxed_in(test_worlds):
    """The failure the three states fix: on the binary grid the body's unknown ring reads as fatal
    cost in the footprint, decollide finds no free pose, and the stack never reaches m1."""
    from gapperc.sim.envs import BehaviourSelectionEnv

    env = BehaviourSelectionEnv(worlds=test_worlds, grid_source="lidar", behaviour_stack=BinaryStack(),
                                max_steps=2000)
    row, trace = run_trial(env, "stack", Operator("stack"), 0, 3, EvalConfig(time_limit_s=20, stall_s=4))
    assert not row.reached_m1 and row.cause == "stuck" and row.decollide_s == row.time_s
    assert np.hypot(*(trace.poses[-1, :2] - trace.poses[0, :2])) < 0.3


def test_forced_scripted_gap_behaviour_passes_and_disabled_fails():
    """τ = 1 from the start with the scripted gap behaviour passes a gap the stack cannot; the same
    trial with the gap behaviour disabled (it commands nothing) does not."""
    from gapperc.world import DoorwayConfig, make_doorway

    world = make_doorway(DoorwayConfig(width=(0.86, 0.86), door_types=("plain",), clutter=(0, 0)), seed=5)
    cfg = EvalConfig(grid_source="gt", time_limit_s=40, stall_s=5)
    on, _ = run_trial(_env([world]), "forced", Forced(1.0), 0, 1, cfg)
    assert on.success and on.through_gap and on.gap_behaviour_s == on.time_s
    off, _ = run_trial(_env([world], gap_behaviour=lambda obs, ctx: np.zeros(2)), "forced", Forced(1.0), 0, 1, cfg)
    assert not off.success and not off.through_gap and off.cause == "stuck"
    stack, _ = run_trial(_env([world]), "stack", Forced(0.0), 0, 1, cfg)
    assert not stack.success and stack.cause == "no_path"


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.fail("chromium is not installed (tools/setup_system.sh installs it)")
    return exe


def screenshot(html_path, png_path, height=4000) -> np.ndarray:
    """The page as headless Chromium renders it, (h, w, 3) uint8."""
    import cv2

    r = subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                        f"--screenshot={png_path}", f"--window-size=1400,{height}", html_path.as_uri()],
                       capture_output=True, text=True, timeout=120)
    assert png_path.is_file(), r.stderr
    return cv2.imread(str(png_path))[..., ::-1]


@pytest.mark.slow
def test_cli_writes_the_table_the_summary_matches_its_csv_and_the_page_renders(tmp_path):
    out = tmp_path / "ev"
    r = cli("evaluate", "--out", out, "--modes", "stack,manual", "--grid-source", "gt", "--trials", "3",
            "--workers", "2", "--stall", "5", "--gap-policy", "scripted")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == [".gapperc-output", "report.html", "summary.json", "table.md",
                                                     "trials.csv"]
    summary = json.loads((out / "summary.json").read_text())
    rows = read_trials(out / "trials.csv")
    with open(out / "trials.csv", newline="") as f:
        raw = list(csv.DictReader(f))
    assert len(rows) == len(raw) == 6
    for mode in ("stack", "manual"):
        mine = [r for r in raw if r["mode"] == mode]
        assert summary["modes"][mode]["success_rate"] == sum(r["success"] == "True" for r in mine) / len(mine)
        assert summary["modes"][mode]["mean_time_s"] == pytest.approx(np.mean([float(r["time_s"]) for r in mine]))
        causes = {}
        for r in mine:
            causes[r["cause"]] = causes.get(r["cause"], 0) + 1
        assert summary["modes"][mode]["causes"] == causes
        contact = summary["modes"][mode]["contact"]
        assert contact["clean_success_rate"] == sum(r["clean"] == "True" for r in mine) / len(mine)
        assert contact["mean_contact_s"] == pytest.approx(np.mean([float(r["contact_s"]) for r in mine]))
    assert all(r.clean <= r.success for r in rows)
    assert summary["modes"]["stack"]["operator_actions"] == 1
    assert summary["recovery"] is None
    assert all(r.operator_actions == 3 for r in rows if r.mode == "manual" and r.through_gap)
    # paired: every mode faces the same starts
    assert [r.seed for r in rows if r.mode == "stack"] == [r.seed for r in rows if r.mode == "manual"]
    table = (out / "table.md").read_text()
    assert "| behaviour stack |" in table and "93.3" in table
    # the same trials at one worker: the same bytes
    again = tmp_path / "ev1"
    assert cli("evaluate", "--out", again, "--modes", "stack,manual", "--grid-source", "gt", "--trials", "3",
               "--stall", "5", "--gap-policy", "scripted").returncode == 0
    assert (again / "trials.csv").read_bytes() == (out / "trials.csv").read_bytes()
    assert (again / "report.html").read_bytes() == (out / "report.html").read_bytes()

    img = screenshot(out / "report.html", tmp_path / "page.png")
    # the success bars (#4c72b0), a path-follow trajectory (#1f77b4) and the manual trials'
    # gap-behaviour stretches (#2ca02c) must be on screen: the figures decoded and were drawn
    for rgb in ((0x4c, 0x72, 0xb0), (0x1f, 0x77, 0xb4), (0x2c, 0xa0, 0x2c)):
        assert (np.abs(img.astype(int) - rgb).sum(axis=2) < 30).sum() > 50, rgb


def test_bad_input_is_refused_and_writes_nothing(tmp_path):
    out = tmp_path / "ev"
    refused(cli("evaluate", "--out", out, "--modes", "stack,fly"), "unknown mode 'fly'")
    refused(cli("evaluate", "--out", out, "--worlds", "narrow", "--modes", "auto", "--grid-source", "gt"),
            "no passable gap")
    refused(cli("evaluate", "--out", out, "--modes", "auto", "--selector", "policies/gap_policy_lidar_building.pt"),
            "expected a selector")
    refused(cli("evaluate", "--out", out, "--modes", "manual", "--gap-policy", "policies/selector_rl.pt"),
            "expected a gap_policy")
    assert not out.exists()
    # an earlier evaluation survives a refused one over it
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "notes.txt").write_text("mine")
    before = digest(keep)
    refused(cli("evaluate", "--out", keep, "--modes", "stack", "--overwrite"), "gapperc did not write")
    assert digest(keep) == before


def test_config_refuses_impossible_values():
    from gapperc.errors import ConfigError

    for bad in (dict(modes=()), dict(modes=("stack", "stack")), dict(trials=0), dict(grid_source="radar"),
                dict(stall_s=0), dict(recovery="reverse")):
        with pytest.raises(ConfigError):
            replace(EvalConfig(), **bad)
    assert chooser("manual").actions == 1


def test_the_gap_guard_refuses_a_gap_too_narrow_instead_of_wedging():
    """Forced into a 0.72 m gap, the unguarded gap behaviour wedges against the frame; the guarded
    one stops making progress, backs out and stops clear of the wall."""
    from gapperc.evaluate.trials import GapGuard
    from gapperc.sim.scripted import scripted_gap
    from gapperc.world import DoorwayConfig, make_doorway

    world = make_doorway(DoorwayConfig(width=(0.72, 0.72), door_types=("plain",), clutter=(0, 0)), seed=5)
    assert not world.meta.passable
    cfg = EvalConfig(grid_source="gt", time_limit_s=40, stall_s=8, refuse_after_s=5)
    bare, _ = run_trial(_env([world]), "forced", Forced(1.0), 0, 1, replace(cfg, refuse_after_s=None))
    assert bare.wedged and not bare.success and bare.cause in ("collision", "stuck")
    guard = GapGuard(scripted_gap, cfg.refuse_after_s, cfg.progress_m)
    kept, trace = run_trial(_env([world], gap_behaviour=guard), "forced", Forced(1.0), 0, 1, cfg)
    assert guard.refused and kept.cause == "refused" and not kept.wedged
    x = trace.poses[:, 0]  # the wall's mid-plane is x = 0, travel +x
    assert x[-1] < x.max() - 0.5  # it backed out of the opening
    assert np.hypot(*(trace.poses[-1, :2] - trace.poses[-2, :2])) < 0.01  # and has nearly stopped


@pytest.mark.slow
def test_auto_gets_past_the_open_leaf_where_decollide_and_path_follow_took_turns():
    """Trial 5 of Table I on lidar (a double-leaf door): the selector hands back just past the gap,
    beside an open leaf. Pure pursuit once turned on the spot there towards a target behind the
    plan's own turn, decollide turned it back, and the two took turns until the trial stalled
    (80 switches); the stack now drives the plan and reaches m4."""
    from gapperc.evaluate.trials import BEHAVIOURS, OSCILLATION_SWITCHES, _init, _one, check_inputs

    cfg = EvalConfig(modes=("auto",), worlds="test", grid_source="lidar", trials=30,
                     gap_policy="policies/archive/gap_policy_lidar.pt",  # Table I's pair then
                     selector="policies/archive/selector_lidar.pt")
    _init(cfg, check_inputs(cfg))
    row, trace = _one(("auto", 5))
    assert row.world == "test_005" and row.door_type == "double" and row.through_gap
    assert row.success and row.cause == "success"
    into_decollide = np.diff((trace.behaviours == BEHAVIOURS.index("decollide")).astype(int)) == 1
    assert into_decollide.sum() < OSCILLATION_SWITCHES


def test_the_report_draws_every_cause():
    """Every cause a trial can end with has its colour in the report's cause chart: a page with one
    trial of each renders."""
    from gapperc.evaluate.trial_report import CAUSE_COLOURS, report_html
    from gapperc.evaluate.trials import CAUSES, Trace, Trial, summarise
    from gapperc.world import make_world_set

    assert set(CAUSE_COLOURS) == set(CAUSES)
    world = make_world_set("smoke")[0]
    rows = [Trial("auto", k, world.name, world.meta.door_type, world.meta.width, True, k, cause == "success",
                  10.0 + k, cause, 1, 0, True, False, 0, 10.0, 0.0, 0.0, 0.0, False, 0.0, 0.0, 0.0, 0.0,
                  cause == "success") for k, cause in enumerate(CAUSES)]
    m = np.asarray(world.meta.markers)
    poses = np.column_stack([m[:, 0], m[:, 1], np.zeros(4)]).astype(np.float32)
    traces = [Trace(poses, np.zeros(3, np.uint8)) for _ in rows]
    cfg = EvalConfig(modes=("auto",), grid_source="gt", trials=len(rows))
    page = report_html(summarise(rows, cfg), rows, traces, [world])
    assert page.count("data:image/png;base64,") == 4
    for cause in CAUSES:
        assert f"<th>{cause}</th>" in page

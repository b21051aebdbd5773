"""``evaluate-policy``, ``evaluate``, ``noise-report``, ``twin`` and ``demo``: what the policies and
the perception are worth, and the main job end to end."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from gapperc.choices import Suite
from gapperc.commands.bags import LidarSource
from gapperc.commands.common import Conditioned, Parallel
from gapperc.console import bar, say
from gapperc.errors import ConfigError
from gapperc.evaluate.trials import EvalConfig
from gapperc.sim.conditions import Condition


@dataclass(frozen=True, kw_only=True)
class EvaluatePolicy(Conditioned):
    checkpoint: str = field(metadata={"argument": True})
    """A policy checkpoint (train gap-policy / train selector --rl) or a model's name (`gapperc models`)."""
    worlds: str = "test"
    """World set (a name or a folder), or several comma-separated."""
    grid_source: str = "gt"
    """Grids the policy sees: gt, gt+noise, gt+view or lidar."""
    episodes: int = field(default=30, metadata={"min": 1})
    """Episodes (episode k on world k mod the set's size)."""
    seed: int = field(default=0, metadata={"min": 0})
    """Seed of every random draw."""
    gap_policy: Optional[str] = None
    """Selector: the gap policy underneath, a checkpoint or registry name [default: its own]."""
    stack: Optional[str] = None
    """Selector: the behaviour stack, stack or go_to_goal [default: its own]."""
    sampled: bool = False
    """Actions drawn from the policy (seeded per episode) instead of its mean or most likely τ."""
    recovery: str = "none"
    """A gap policy's watchdog: none, or backoff (back off and try again when it pushes and the robot does not
    move)."""
    suite: Optional[Suite] = None
    """Run a fixed matrix of conditions instead (each alone, then all together): needs --out, writes suite.json
    and report.html."""
    out: Optional[Path] = None
    """Also write DIR/episodes.csv and DIR/summary.json (with --suite: DIR/suite.json and DIR/report.html)."""
    overwrite: bool = False
    """Replace an earlier --out folder."""


def evaluate_policy(a: EvaluatePolicy) -> None:
    """Roll a trained policy out (deterministic actions unless --sampled) under one condition, or a suite of
    them: a summary on stderr, one JSON line of the whole result on stdout."""
    from gapperc.files import claim_output, strict_json
    from gapperc.learn.policy_eval import evaluate_policy as run
    from gapperc.learn.policy_eval import summary_lines, write_episodes
    from gapperc.sim.conditions import suite as suite_conditions
    from gapperc.sim.recovery import recovery_preset
    from gapperc.world import world_set

    suite = a.suite.value if a.suite is not None else None
    if suite is not None:
        if a.out is None:
            raise ConfigError("--suite writes a folder: give --out DIR")
        if a.condition != Condition():
            raise ConfigError("--suite sets every condition itself: leave out --physics, --drive, --noise, "
                              "--odometry and --start")
        n_conditions = len(suite_conditions(suite))
    else:
        a.condition.check(a.grid_source)
    if a.out is not None:
        claim_output(a.out, overwrite=a.overwrite, folder=True, what="--out")
    kw = dict(worlds=world_set(a.worlds), grid_source=a.grid_source, episodes=a.episodes, seed=a.seed,
              backend=a.backend, gap_policy=a.gap_policy, stack=a.stack, sampled=a.sampled,
              recovery=recovery_preset(a.recovery))
    if suite is not None:
        from gapperc.evaluate.robustness import run_suite, suite_lines, write_suite

        with bar(total=a.episodes * n_conditions, desc=f"suite {suite}", unit="ep") as b:
            res = run_suite(a.checkpoint, suite, progress=b.update, **kw)
        for line in suite_lines(res):
            say(line, err=True)
        write_suite(res, a.out)
        say(f"wrote {a.out}/ (suite.json, report.html)", err=True)
    else:
        with bar(total=a.episodes, desc="episodes", unit="ep") as b:
            res = run(a.checkpoint, condition=a.condition, progress=b.update, **kw)
        for line in summary_lines(res):
            say(line, err=True)
        if a.out is not None:
            write_episodes(res, a.out)
            say(f"wrote {a.out}/ (episodes.csv, summary.json)", err=True)
    say(json.dumps(strict_json(res), allow_nan=False))


@dataclass(frozen=True, kw_only=True)
class Evaluate(Parallel):
    out: Path
    """Output folder: trials.csv, summary.json, table.md, report.html."""
    eval: EvalConfig = field(default_factory=EvalConfig, metadata={"flags": {
        "time_limit_s": "--time-limit", "stall_s": "--stall", "refuse_after_s": "--refuse-after"}, "only": (
        "modes", "worlds", "grid_source", "trials", "seed", "gap_policy", "selector", "time_limit_s", "stall_s",
        "refuse_after_s", "condition", "recovery")})
    overwrite: bool = False
    """Replace an earlier evaluation folder."""


def evaluate(a: Evaluate) -> None:
    """The paper's Table I: paired trials of the behaviour stack, manual and autonomous selection."""
    from gapperc.evaluate.table1 import write_evaluation

    bars = []  # made when the first trial ends, after every check has passed

    def progress(n):
        if not bars:
            bars.append(bar(total=len(a.eval.modes) * a.eval.trials, unit="trial"))
        bars[0].update(n)

    try:
        summary = write_evaluation(a.eval, a.out, backend=a.backend, overwrite=a.overwrite, progress=progress)
    finally:
        for b in bars:
            b.close()
    for mode, s in summary["modes"].items():
        say(f"{mode}: success {s['success_rate']:.1%} over {s['trials']} trials, mean time {s['mean_time_s']:.1f} s, "
            f"causes {s['causes']}")
    say(f"wrote {a.out}/ (trials.csv, summary.json, table.md, report.html)")


@dataclass(frozen=True, kw_only=True)
class NoiseReport(Parallel):
    out: Path
    """Report folder: report.html, report.json, episodes.npz."""
    worlds: str = "test"
    """World set (train, val, test, smoke, ...) or a world-set folder, or several comma-separated."""
    episodes: Optional[int] = field(default=None, metadata={"min": 1})
    """Scripted episodes [default: one per world]."""
    max_steps: int = field(default=150, metadata={"min": 1})
    """Steps per episode."""
    seed: int = field(default=3, metadata={"min": 0})
    """Seed of every random draw."""
    real: Optional[list[Path]] = None
    """A real recording (bag folder or file; repeat for split bags): its twin, compared and fitted
    (real-MODEL.json, named after the model found: real-vlp16.json, ...)."""
    models: Optional[list[str]] = None
    """A checkpoint or registry name (aux regressor, selector or gap policy; repeat for more) to measure on each
    test grid source."""
    ablation: bool = True
    """Roll out each lidar noise source alone and each one off."""
    condition: Condition = field(default_factory=Condition, metadata={"only": ("physics", "drive")})
    overwrite: bool = False
    """Replace an earlier report folder."""


def noise_report(a: NoiseReport) -> None:
    """The perception gap: every grid source against ground truth on the same episodes, what each noise source
    costs, what the gap costs the models given, and a real recording against its simulated twin."""
    from gapperc.evaluate.noise_report import run_noise_report

    with bar(desc="episodes (every lidar setup)", unit="ep") as b:
        def progress(n, total):
            b.total = total
            b.update(n)

        path = run_noise_report(a.worlds, a.out, episodes=a.episodes, max_steps=a.max_steps, seed=a.seed,
                                backend=a.backend, real=a.real, models=a.models or (), ablation=a.ablation,
                                overwrite=a.overwrite, progress=progress, condition=a.condition)
    say(f"wrote {path / 'report.html'}")


@dataclass(frozen=True, kw_only=True)
class Twin(LidarSource):
    bags: list[Path] = field(metadata={"argument": True})
    """The recording: bag folder(s) or file(s)."""
    out: Path
    """World folder to write (twin.ply, twin.json)."""
    overwrite: bool = False
    """Replace an earlier world folder."""


def twin(a: Twin) -> None:
    """Rebuild a recording's scene as a gapperc world (its digital twin)."""
    from gapperc.evaluate.twin import twin as make_twin
    from gapperc.evaluate.twin import twin_summary

    world, side = make_twin(a.bags, a.out, lidar_topic=a.lidar_topic,
                            pose_topic=a.pose_topic, lidar_model=a.lidar_model, overwrite=a.overwrite)
    say(f"wrote {side}: {twin_summary(world)}")


@dataclass(frozen=True, kw_only=True)
class Demo:
    out: Path = "demo_out"
    """Output folder."""
    overwrite: bool = False
    """Replace the folder of an earlier demo (never one gapperc did not write)."""


def demo(a: Demo) -> None:
    """The main job on the embedded default (the smoke world set), end to end."""
    from gapperc.evaluate.demo import run_demo

    for p in run_demo(a.out, overwrite=a.overwrite):
        say(f"wrote {p}")

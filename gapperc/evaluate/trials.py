"""The paper's Table I experiment: paired trials of the behaviour stack, manual gap-behaviour
selection and autonomous selection, each trial a pure function of (mode, world, seed).

A trial is ``BehaviourSelection-v0`` from its start distribution (a 1.5 m disc 4.5 m before m2, any
heading) to m4, run by one *mode*'s τ:

- ``stack``: τ = 0 throughout, the behaviour stack alone with a waypoint behind the gap (1 action).
- ``manual``: a simulated operator, as the paper's protocol has it: one waypoint; the gap
  behaviour switched on when the robot has reached m1 (it waits near the gap, 1.5 m before its
  entrance, where the stack hands over) and back to the stack once the whole footprint is past
  the wall's exit face (3 actions). The operator watches the robot, not the grid.
- ``auto``: the selector's greedy τ on every step (1 action).

Every mode ends on success (m4 reached), on tipping over, after ``stall_s`` without progress (the
distance to m4 not shrinking by ``progress_m``: the stack gives up) or at ``time_limit_s``. Seeds
are paired: trial k of every mode starts from the same pose on the same world with the same sensor
noise. The gap behaviour runs under :class:`GapGuard`, which refuses a gap it cannot get through
instead of wedging in it (``refuse_after_s`` None: bare, as in the paper).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gapperc import robot
from gapperc.errors import ConfigError
from gapperc.grid import GAP_ENTRY
from gapperc.choices import GRID_SOURCES
from gapperc.parallel import Backend, run_tasks
from gapperc.sim.conditions import Condition
from gapperc.sim.contact_log import ContactLog, contact_summary
from gapperc.sim.labels import in_wall, through_gap, wall_depth
from gapperc.sim.physics import CONTROL_DT
from gapperc.sim.recovery import WithRecovery, recovery_preset
from gapperc.stats import wilson
from gapperc.world import world_set

MODES = ("stack", "manual", "auto")
BEHAVIOURS = ("path_follow", "decollide", "orientation_correction", "gap_behaviour")
CAUSES = ("success", "diverged", "tipped", "refused", "oscillation", "switched_too_early", "switched_too_late",
          "no_path", "collision", "stuck", "timeout")
"""Why a trial ended, the first rule that holds (see :func:`failure_cause`)."""
OSCILLATION_SWITCHES = 5
"""Hand-overs to decollide (from the gap behaviour or path follow) in one trial from which it counts
as oscillation."""


@dataclass(frozen=True)
class EvalConfig:
    modes: tuple[str, ...] = MODES
    """Modes run, each on the same trials: stack, manual, auto."""
    worlds: str = "test"
    """World sets (names or folders), comma-separated, taken together; trial k runs on world k mod
    their total size."""
    grid_source: str = "lidar"
    """Grids the stack and the policies see: gt, gt+noise or lidar."""
    trials: int = 30
    """Trials per mode (trial k on world k mod the set's size)."""
    seed: int = 0
    """Seed of every random draw."""
    gap_policy: str | None = None
    """The gap policy: a checkpoint, a registry name (`gapperc models`; a grid source names its
    recommended one), or 'scripted' (the privileged scripted gap behaviour) [default: the recommended
    one for the grid source]."""
    selector: str | None = None
    """The selector of auto mode (RL or supervised): a checkpoint or registry name [default: the
    recommended one for the grid source]."""
    time_limit_s: float = 90.0
    """Seconds a trial may take."""
    stall_s: float = 30.0
    """Seconds without progress_m of progress after which a trial gives up."""
    progress_m: float = 0.1
    refuse_after_s: float | None = 10.0
    """The gap behaviour's guard (:class:`GapGuard`): seconds of it running without progress after
    which it backs out and stops, refusing the gap; 0 or None runs it unguarded, as the paper did."""
    condition: Condition = Condition()
    """Physics, drive, lidar noise, odometry and start of every trial (:mod:`gapperc.sim.conditions`)."""
    recovery: str = "none"
    """The gap behaviour's watchdog: none, or backoff (back off when it pushes and the robot does not
    move; :mod:`gapperc.sim.recovery`)."""

    def __post_init__(self):
        if self.refuse_after_s == 0:
            object.__setattr__(self, "refuse_after_s", None)
        bad = [m for m in self.modes if m not in MODES]
        if bad or not self.modes:
            raise ConfigError(f"unknown mode {', '.join(map(repr, bad)) or '(none given)'}; known: {', '.join(MODES)}")
        if len(set(self.modes)) != len(self.modes):
            raise ConfigError(f"a mode is named twice in {','.join(self.modes)}")
        if self.grid_source not in GRID_SOURCES:
            raise ConfigError(f"unknown grid source {self.grid_source!r}; known: {', '.join(GRID_SOURCES)}")
        self.condition.check(self.grid_source)
        recovery_preset(self.recovery)
        if self.trials < 1:
            raise ConfigError(f"need at least one trial, got {self.trials}")
        if not (self.time_limit_s > 0 and self.stall_s > 0 and self.progress_m >= 0) or \
                (self.refuse_after_s is not None and not self.refuse_after_s > 0):
            raise ConfigError("time_limit_s, stall_s and refuse_after_s must be > 0 and progress_m >= 0")

    @property
    def gap_policy_path(self) -> str | None:
        """The gap policy checkpoint the trials use (None: the scripted gap behaviour)."""
        from gapperc.learn.registry import resolve

        if self.gap_policy == "scripted":
            return None
        return resolve(self.gap_policy, "gap_policy", self.grid_source)

    @property
    def selector_path(self) -> str:
        from gapperc.learn.registry import resolve

        return resolve(self.selector, "selector", self.grid_source)


@dataclass(frozen=True)
class Trial:
    """One trial's row of ``trials.csv``. Times in s; ``*_s`` the time each behaviour ran."""

    mode: str
    trial: int
    world: str
    door_type: str
    width: float
    passable: bool
    seed: int
    success: bool
    time_s: float
    cause: str
    operator_actions: int
    switches: int
    reached_m1: bool
    through_gap: bool
    contact_steps: int
    path_follow_s: float
    decollide_s: float
    orientation_correction_s: float
    gap_behaviour_s: float
    wedged: bool
    """Ended (unsuccessfully) with the robot touching the frame or leaves, or part of it inside the wall."""
    contact_s: float
    """Time touching walls, jambs, leaves or clutter, s (:class:`~gapperc.sim.contact_log.ContactStats`)."""
    peak_force_n: float
    mean_slip: float
    wedged_s: float
    clean: bool
    """A success with at most 0.5 s of contact."""


@dataclass(frozen=True)
class Trace:
    """What a trial did, step by step: ``poses`` (n + 1, 3) map x, y, yaw from the start;
    ``behaviours`` (n,) index into BEHAVIOURS of the behaviour that ran each step."""

    poses: np.ndarray
    behaviours: np.ndarray


RETREAT = np.array([-0.4, 0.0])
"""What the guard commands on refusing (normalised [v, w]): straight back out of the opening."""
RETREAT_S = 2.5


class GapGuard:
    """The gap behaviour with the refusal the paper's lacked: when it has run ``refuse_after_s``
    without bringing the robot ``progress_m`` closer to its goal (``obs["goal"]``, the waypoint
    behind the gap), the gap does not admit the robot; it backs out for ``RETREAT_S`` and stops,
    ``refused`` set, until :meth:`reset`. It watches only what the robot knows: its goal's distance."""

    def __init__(self, behaviour, refuse_after_s: float, progress_m: float):
        self.behaviour, self.progress_m = behaviour, progress_m
        self.patience = round(refuse_after_s / CONTROL_DT)
        self.reset()

    def reset(self) -> None:
        self.best, self.idle, self.back, self.refused = math.inf, 0, 0, False
        getattr(self.behaviour, "reset", lambda: None)()

    def __call__(self, obs, ctx) -> np.ndarray:
        if self.refused:
            self.back += 1
            return RETREAT if self.back <= round(RETREAT_S / CONTROL_DT) else np.zeros(2)
        d = float(obs["goal"][0])
        if d < self.best - self.progress_m or d > self.best + 1.0:  # progress, or a new goal
            self.best, self.idle = d, 0
        else:
            self.idle += 1
        if self.idle >= self.patience:
            self.refused = True
            return self(obs, ctx)
        return self.behaviour(obs, ctx)


class Operator:
    """τ of the ``stack`` and ``manual`` modes from what the operator sees; ``actions`` counts the
    operator's inputs (the waypoint is the first)."""

    def __init__(self, mode: str):
        self.mode, self.on, self.actions = mode, False, 1

    def tau(self, env, obs=None) -> float:
        if self.mode == "manual":
            if not self.on and self.actions == 1 and env.target >= GAP_ENTRY:
                self.on, self.actions = True, 2
            elif self.on and through_gap(env.world, env.sim.pose2d()):
                self.on, self.actions = False, 3
        return float(self.on)


def failure_cause(*, success: bool, tipped: bool, names: list[str], early_switch: bool, late_switch: bool,
                  no_path_end: bool, wedged: bool, gave_up: bool, refused: bool = False,
                  diverged: bool = False) -> str:
    """The first rule that holds, in the order of :data:`CAUSES`: the physics diverged; tipped; the
    gap guard refused the gap and the robot is clear of it; ``OSCILLATION_SWITCHES`` hand-overs to decollide; the gap
    behaviour handed back to the stack at the gap (within reach of m2 or past it) before the robot
    was through, and it never got through; the stack, not the gap behaviour, ran when the robot
    arrived there and the gap behaviour only later; the stack ran at the end with no contact-free
    path; the robot wedged against the frame or leaves; gave up without progress; out of time."""
    if success:
        return "success"
    if diverged:
        return "diverged"
    if tipped:
        return "tipped"
    if refused and not wedged:
        return "refused"
    if sum(a != "decollide" and b == "decollide" for a, b in zip(names, names[1:])) >= OSCILLATION_SWITCHES:
        return "oscillation"
    if early_switch:
        return "switched_too_early"
    if late_switch:
        return "switched_too_late"
    if no_path_end:
        return "no_path"
    if wedged:
        return "collision"
    return "stuck" if gave_up else "timeout"


class Selector:
    """τ of the ``auto`` mode: the selector network's greedy output for each observation."""

    actions = 1

    def __init__(self, net):
        self.net = net

    def tau(self, env, obs) -> float:
        from gapperc.learn.policies import greedy_action

        return float(greedy_action(self.net, obs)[0])


def chooser(mode: str, selector_net=None):
    """What sets τ in ``mode``: an :class:`Operator` (stack, manual) or a :class:`Selector` (auto)."""
    return Selector(selector_net) if mode == "auto" else Operator(mode)


def run_trial(env, mode: str, choose, trial: int, seed: int, cfg: EvalConfig) -> tuple[Trial, Trace]:
    """Trial ``trial`` of ``mode`` in ``env`` (a BehaviourSelectionEnv with the evaluation's gap
    behaviour and grid source): world ``trial mod len(env.worlds)``, seed ``seed``, τ from
    ``choose.tau(env, obs)`` (:func:`chooser`), its ``actions`` the operator's inputs."""
    obs, info = env.reset(seed=seed, options={"world_index": trial % len(env.worlds)})
    guard = env.gap_behaviour if isinstance(env.gap_behaviour, GapGuard) else None
    world, m4 = env.world, np.asarray(env.world.meta.markers[3])[:2]
    m2_depth = float(wall_depth(world, world.meta.markers[GAP_ENTRY]))
    poses, names, log = [env.sim.pose2d()], [], ContactLog()
    best, last_progress = float(np.hypot(*(poses[0][:2] - m4))), 0
    stall, limit = round(cfg.stall_s / CONTROL_DT), round(cfg.time_limit_s / CONTROL_DT)
    reached_m1 = passed = early = False
    arrived, late, reasons = None, False, []
    term = gave_up = False
    while True:
        tau = choose.tau(env, obs)
        was_on = bool(names) and names[-1] == "gap_behaviour"
        obs, _, term, _, info = env.step(np.array([tau], np.float32))
        pose = env.sim.pose2d()
        names.append(info["behaviour"])
        last = getattr(env.behaviour_stack, "last", None) if info["behaviour"] != "gap_behaviour" else None
        reasons.append(last.reason if last is not None else "")
        depth = float(wall_depth(world, poses[-1]))
        if arrived is None and depth > m2_depth - robot.MARKER_REACH_M:
            arrived = names[-1] == "gap_behaviour"  # whether the gap behaviour ran on arriving at the gap
        late |= arrived is False and names[-1] == "gap_behaviour"
        if was_on and names[-1] != "gap_behaviour" and not through_gap(world, poses[-1]) \
                and depth > m2_depth - robot.MARKER_REACH_M:
            early = True  # handed back at the gap, before the robot was through
        log.record(env.sim)
        poses.append(pose)
        reached_m1 |= env.target > 0
        passed |= through_gap(world, pose)
        d = float(np.hypot(*(pose[:2] - m4)))
        if d < best - cfg.progress_m:
            best, last_progress = d, env.steps
        if term or env.steps >= limit:
            break
        if env.steps - last_progress >= stall:
            gave_up = True
            break
    success = bool(info["success"])
    early = early and not passed
    tail = reasons[-stall // 2:]
    no_path_end = names[-1] != "gap_behaviour" and sum(r == "no contact-free path" for r in tail) > len(tail) / 2
    wedged = not success and (env.sim.touched or in_wall(world, poses[-1]))
    m = world.meta
    cause = failure_cause(success=success, tipped=term and not success, names=names, early_switch=early,
                          late_switch=late, no_path_end=no_path_end, wedged=wedged, gave_up=gave_up,
                          refused=guard is not None and guard.refused, diverged=env.sim.diverged)
    counts = {b: sum(n == b for n in names) for b in BEHAVIOURS}
    c = log.stats()
    row = Trial(mode, trial, world.name, m.door_type, round(float(m.width), 4), bool(m.passable), seed, success,
                round(env.steps * CONTROL_DT, 1), cause, choose.actions, sum(a != b for a, b in zip(names, names[1:])),
                reached_m1, passed, log.touching, *(round(counts[b] * CONTROL_DT, 1) for b in BEHAVIOURS), wedged,
                c.contact_s, c.peak_force_n, c.mean_slip, c.wedged_s, success and c.clean)
    trace = Trace(np.array(poses, np.float32), np.array([BEHAVIOURS.index(n) for n in names], np.uint8))
    return row, trace


@dataclass(frozen=True, eq=False)
class Inputs:
    """What every trial shares, loaded and checked once by the driver (:func:`check_inputs`): the
    worlds and the networks, handed to the workers whole, so a cluster's nodes need none of the
    files. ``gap_net`` None: the scripted gap behaviour; ``selector`` None: no ``auto`` mode."""

    worlds: list
    gap_net: object | None
    selector: object | None


_WORKER: dict = {}
"""Per process: the evaluation's env and selector, built once (:func:`_init`)."""


def _init(cfg: EvalConfig, inputs: Inputs) -> None:
    import torch

    from gapperc.learn.policies import PolicyController
    from gapperc.sim.envs import BehaviourSelectionEnv
    from gapperc.sim.scripted import scripted_gap

    torch.set_num_threads(1)
    behaviour = scripted_gap if inputs.gap_net is None else PolicyController(inputs.gap_net)
    if (recovery := recovery_preset(cfg.recovery)) is not None:
        behaviour = WithRecovery(behaviour, recovery)
    if cfg.refuse_after_s is not None:
        behaviour = GapGuard(behaviour, cfg.refuse_after_s, cfg.progress_m)
    env = BehaviourSelectionEnv(worlds=inputs.worlds, gap_behaviour=behaviour,
                                max_steps=round(cfg.time_limit_s / CONTROL_DT) + 1,
                                **cfg.condition.env_kwargs(cfg.grid_source))
    _WORKER.update(cfg=cfg, env=env, selector=inputs.selector)


def _one(pair: tuple[str, int]) -> tuple[Trial, Trace]:
    from gapperc.learn.policy_eval import derived_seed

    cfg = _WORKER["cfg"]
    mode, k = pair
    return run_trial(_WORKER["env"], mode, chooser(mode, _WORKER["selector"]), k, derived_seed(cfg.seed, k), cfg)


def check_inputs(cfg: EvalConfig) -> Inputs:
    """Refuse what would fail later, before any trial runs: the worlds (and, for ``auto``, that one
    of them has a passable gap), the checkpoints and their kinds. Returns them loaded."""
    from gapperc.learn.policies import load_policy

    worlds = world_set(cfg.worlds)
    if not worlds:
        raise ConfigError(f"world set {cfg.worlds!r} holds no worlds")
    if "auto" in cfg.modes and not any(w.meta.passable for w in worlds):
        raise ConfigError(f"world set {cfg.worlds!r} has no passable gap: the auto mode's selector has nothing to "
                          f"select; run stack and manual on it")
    gap_net = selector = None
    if cfg.gap_policy_path is not None:
        gap_net = load_policy(cfg.gap_policy_path, "gap_policy")[0]
    if "auto" in cfg.modes:
        selector, ck = load_policy(cfg.selector_path)
        if ck["kind"] == "gap_policy":
            raise ConfigError(f"{cfg.selector_path}: a gap_policy checkpoint, expected a selector "
                              f"(selector_rl or selector_supervised)")
    return Inputs(worlds, gap_net, selector)


def run_trials(cfg: EvalConfig, inputs: Inputs, *, workers: int = 1, backend: Backend | None = None,
               progress=None) -> tuple[list[Trial], list[Trace]]:
    """Every (mode, trial) pair of ``cfg`` with ``inputs`` (:func:`check_inputs`'), one task each on
    ``backend`` (default: ``workers`` local processes); rows in (mode, trial) order, the same on
    any backend. ``progress(n)`` is called as trials finish."""
    pairs = [(mode, k) for mode in cfg.modes for k in range(cfg.trials)]
    done = [None] * len(pairs)
    with run_tasks(_one, pairs, backend or Backend("local", workers), init=_init, init_args=(cfg, inputs)) as results:
        for i, res in results:
            done[i] = res
            if progress is not None:
                progress(1)
    return [r for r, _ in done], [t for _, t in done]


def _rate(rows: list[Trial]) -> dict:
    k, n = sum(r.success for r in rows), len(rows)
    lo, hi = wilson(k, n)
    ok = [r.time_s for r in rows if r.success]
    return {"trials": n, "successes": k, "success_rate": k / n if n else None, "ci95": [lo, hi],
            "mean_time_s": float(np.mean([r.time_s for r in rows])) if rows else None,
            "mean_time_success_s": float(np.mean(ok)) if ok else None}


def _shown(path: str | None) -> str | None:
    """A checkpoint as the outputs name it: a committed one relative to the repository
    (``policies/NAME``), so the same evaluation gives the same bytes in any checkout."""
    if path is None:
        return None
    from gapperc.learn.registry import shipped_dir

    p = Path(path)
    return f"policies/{p.name}" if p.is_absolute() and p.parent == shipped_dir() else path


def summarise(rows: list[Trial], cfg: EvalConfig) -> dict:
    """``summary.json``: per mode the success rate on the passable gaps (Wilson 95 % interval; all
    trials where none is passable), the mean time of those trials (as the paper gives it) and of
    the successes, operator actions, reaching m1, failure causes, time per behaviour; per door type
    and per width; on impassable gaps the refusals."""
    out = {"grid_source": cfg.grid_source, "worlds": cfg.worlds, "trials": cfg.trials, "seed": cfg.seed,
           "gap_policy": _shown(cfg.gap_policy_path) or "scripted", "refuse_after_s": cfg.refuse_after_s,
           "selector": _shown(cfg.selector_path) if "auto" in cfg.modes else None, "time_limit_s": cfg.time_limit_s,
           "stall_s": cfg.stall_s, "condition": cfg.condition.record(),
           "recovery": r.record() if (r := recovery_preset(cfg.recovery)) else None,
           "modes": {}}
    for mode in cfg.modes:
        mine = [r for r in rows if r.mode == mode]
        passable = [r for r in mine if r.passable]
        blocked = [r for r in mine if not r.passable]
        s = _rate(passable) if passable else _rate(mine)
        s.update({
            "operator_actions": float(np.mean([r.operator_actions for r in mine])),
            "reached_m1_rate": float(np.mean([r.reached_m1 for r in mine])),
            "mean_switches": float(np.mean([r.switches for r in mine])),
            "mean_contact_steps": float(np.mean([r.contact_steps for r in mine])),
            "contact": contact_summary(mine),
            "causes": {c: n for c in CAUSES if (n := sum(r.cause == c for r in mine))},
            "behaviour_s": {b: float(np.mean([getattr(r, f"{b}_s") for r in mine])) for b in BEHAVIOURS},
            "door_types": {d: _rate([r for r in passable if r.door_type == d])
                           for d in sorted({r.door_type for r in passable})},
            "widths": {f"{w:.2f}": _rate([r for r in mine if round(r.width, 2) == w])
                       for w in sorted({round(r.width, 2) for r in mine})},
        })
        if blocked:
            s["impassable"] = {"trials": len(blocked), "refusals": sum(not r.wedged for r in blocked),
                               "wedges": sum(r.wedged for r in blocked),
                               "refusal_rate": float(np.mean([not r.wedged for r in blocked]))}
        if passable:
            s["false_refusal_rate"] = float(np.mean([r.cause in ("refused", "no_path") for r in passable]))
        out["modes"][mode] = s
    return out


PAPER = {"stack": (0.0, 50.2, 1), "manual": (93.3, 29.7, 3), "auto": (63.3, 45.3, 1)}
"""Table I of the paper (simulation, 30 trials): success %, time s, operator actions."""
MODE_NAMES = {"stack": "behaviour stack", "manual": "manual gap behaviour selection",
              "auto": "autonomous gap behaviour selection"}


def table_md(summary: dict) -> str:
    """Table I laid out as the paper's, with the paper's figures beside ours."""
    lines = [f"Table I on `{summary['worlds']}` with `{summary['grid_source']}` grids, {summary['trials']} trials "
             f"per mode (seed {summary['seed']}); time is the mean over all trials, as in the paper.", "",
             "| mode | success % | 95 % CI | time (s) | operator actions | paper success % | paper time (s) |",
             "|---|---|---|---|---|---|---|"]
    for mode, s in summary["modes"].items():
        lo, hi = s["ci95"]
        ps, pt, _ = PAPER[mode]
        lines.append(f"| {MODE_NAMES[mode]} | {100 * s['success_rate']:.1f} | {100 * lo:.0f}–{100 * hi:.0f} | "
                     f"{s['mean_time_s']:.1f} | {s['operator_actions']:.0f} | {ps} | {pt} |")
    return "\n".join(lines) + "\n"

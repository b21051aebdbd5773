"""Measuring a trained policy: deterministic roll-outs on a world set, one JSON-ready summary.

An episode is a pure function of (policy, world, grid source, seed): the policy runs one
observation at a time, so the same episode gives the same bytes in any worker and at any worker
count. Success for a gap policy is ``GapBehaviour-v0``'s (world m3 reached with the footprint past
the wall); for a selector, ``BehaviourSelection-v0``'s (world m4 reached with the whole stack).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from gapperc.choices import GRID_SOURCES
from gapperc.errors import ConfigError
from gapperc.seeds import child_seed
from gapperc.learn.policies import gap_behaviour, greedy_action, load_policy, sampled_action
from gapperc.learn.registry import trained_over
from gapperc.parallel import Backend, run_tasks
from gapperc.sim.conditions import Condition
from gapperc.sim.contact_log import ContactLog, contact_summary
from gapperc.sim.physics import CONTROL_DT
from gapperc.sim.recovery import Recovery, RecoveryConfig, WithRecovery

STACKS = ("stack", "go_to_goal")
"""The behaviour stack under a selector: Hybrid A* with decollide and orientation correction, or a
plain go-to-goal controller."""
STUCK_WINDOW = 50
"""Steps (5 s) over which an episode that ends unsuccessfully moved less than ``STUCK_M``: stuck."""
STUCK_M = 0.2


@dataclass(frozen=True)
class EpisodeResult:
    episode: int
    world: str
    door_type: str
    width: float
    seed: int
    success: bool
    steps: int
    time_s: float
    cause: str
    """``success``, ``diverged`` (the physics blew up: ``RobotSim.diverged``), ``tipped`` (roll or
    pitch past the limit), ``stuck`` or ``timeout``."""
    contact_steps: int
    episode_return: float
    gap_behaviour_steps: int
    contact_s: float
    """Time touching walls, jambs, leaves or clutter, s (:class:`~gapperc.sim.contact_log.ContactStats`)."""
    peak_force_n: float
    mean_slip: float
    wedged_s: float
    clean: bool
    """A success with at most 0.5 s of contact; False for a failure."""
    backoffs: int = 0
    """Times the recovery watchdog backed the robot off (0 without one)."""


def derived_seed(seed: int, index: int) -> int:
    """The seed of episode (or training iteration) ``index`` of a run seeded ``seed``, < 2**31."""
    return child_seed(seed, index) % 2**31


def check_env(kind: str, grid_source: str, stack: str | None) -> None:
    """ConfigError for a grid source, or (a selector's) behaviour stack, that :func:`make_env` does not know."""
    if grid_source not in GRID_SOURCES:
        raise ConfigError(f"unknown grid source {grid_source!r}; known: {', '.join(GRID_SOURCES)}")
    if kind != "gap_policy" and stack not in STACKS:
        raise ConfigError(f"unknown behaviour stack {stack!r}; known: {', '.join(STACKS)}")


def make_env(kind: str, worlds, grid_source: str, *, gap_policy=None, stack: str = "stack",
             condition: Condition = Condition(), recovery: RecoveryConfig | None = None):
    """The environment a policy of ``kind`` is measured in, under ``condition`` (its noise and
    odometry shape the lidar grids); a selector's runs over the gap policy ``gap_policy`` (a
    checkpoint or its loaded network; None: the scripted gap behaviour), with the ``recovery``
    watchdog over it when given, and ``stack``."""
    from gapperc.sim.envs import BehaviourSelectionEnv, GapBehaviourEnv

    check_env(kind, grid_source, stack)
    kw = dict(worlds=worlds, **condition.env_kwargs(grid_source))
    if kind == "gap_policy":
        return GapBehaviourEnv(**kw)
    behaviour = gap_behaviour(gap_policy)
    if recovery is not None:
        behaviour = WithRecovery(behaviour, recovery)
    return BehaviourSelectionEnv(**kw, gap_behaviour=behaviour, behaviour_stack=stack)


def run_episode(net, env, episode: int, seed: int, sampled: bool = False,
                recovery: RecoveryConfig | None = None) -> EpisodeResult:
    """One episode of ``net`` in ``env`` (:func:`play_episode`): deterministic actions, or with
    ``sampled`` actions drawn from the policy with a generator seeded by the episode's seed (the same
    seed, the same draws). A gap policy's actions pass through ``recovery``'s watchdog
    (:mod:`gapperc.sim.recovery`) when one is given (a selector's env has its own over its gap
    behaviour: :func:`make_env`)."""
    import torch

    gen = torch.Generator().manual_seed(derived_seed(seed, episode)) if sampled else None
    watchdog = Recovery(recovery) if recovery is not None and net.kind == "gap_policy" else None

    def act(obs):
        a = sampled_action(net, obs, gen) if sampled else greedy_action(net, obs)
        return a if watchdog is None else watchdog.filter(obs, a)

    result = play_episode(act, env, episode, seed, gap_policy=net.kind == "gap_policy")
    return result if watchdog is None else replace(result, backoffs=watchdog.tries)


def play_episode(act, env, episode: int, seed: int, *, gap_policy: bool = True) -> EpisodeResult:
    """One episode in ``env`` on world ``episode % len(env.worlds)``, seeded by ``seed`` and
    ``episode``, each action ``act(obs)`` (a policy's, or a scripted behaviour reading ``env``), with
    its contact log and why it ended. ``gap_policy``: every step is the gap behaviour's (a
    selector's env says in ``info`` which are)."""
    s = derived_seed(seed, episode)
    obs, info = env.reset(seed=s, options={"world_index": episode % len(env.worlds)})
    trail, log, ret, gap_steps = [env.sim.pose2d()[:2]], ContactLog(), 0.0, 0
    term = trunc = False
    while not (term or trunc):
        obs, r, term, trunc, info = env.step(act(obs))
        ret += float(r)
        log.record(env.sim)
        gap_steps += bool(info.get("gap_behaviour", gap_policy))
        trail.append(env.sim.pose2d()[:2])
    success = bool(info["success"])
    moved = float(np.hypot(*(trail[-1] - trail[max(0, len(trail) - 1 - STUCK_WINDOW)])))
    cause = ("success" if success else "diverged" if env.sim.diverged else "tipped" if term
             else "stuck" if moved < STUCK_M else "timeout")
    m, c = env.world.meta, log.stats()
    return EpisodeResult(episode, env.world.name, m.door_type, float(m.width), s, success, env.steps,
                         round(env.steps * CONTROL_DT, 1), cause, log.touching, ret, gap_steps, c.contact_s,
                         c.peak_force_n, c.mean_slip, c.wedged_s, success and c.clean, _backoffs(env))


def _backoffs(env) -> int:
    """The back-offs of a selector env's gap behaviour this episode (0 without a watchdog)."""
    watchdog = getattr(getattr(env, "gap_behaviour", None), "watchdog", None)
    return 0 if watchdog is None else watchdog.tries


def summarise(results: list[EpisodeResult]) -> dict:
    """``success_rate``, ``mean_time_s`` (of the successes; None without any), failure causes
    counted, and :func:`contact_summary`."""
    ok = [r for r in results if r.success]
    causes: dict[str, int] = {}
    for r in results:
        if not r.success:
            causes[r.cause] = causes.get(r.cause, 0) + 1
    return {"n_episodes": len(results), "success_rate": len(ok) / len(results) if results else None,
            "mean_time_s": float(np.mean([r.time_s for r in ok])) if ok else None,
            "mean_contact_steps": float(np.mean([r.contact_steps for r in results])) if results else None,
            "failures": causes, "contact": contact_summary(results)}


_EVAL: dict = {}
"""Per process: the measured network, its env and the run's seed (:func:`_init_eval`)."""


def _init_eval(net, kind: str, worlds, grid_source: str, gap_net, stack, seed: int, sampled: bool,
               condition: Condition, recovery: RecoveryConfig | None = None) -> None:
    import torch

    torch.set_num_threads(1)
    _EVAL.update(net=net, seed=seed, sampled=sampled, recovery=recovery,
                 env=make_env(kind, worlds, grid_source, gap_policy=gap_net, stack=stack, condition=condition,
                              recovery=recovery))


def _episode(e: int) -> EpisodeResult:
    return run_episode(_EVAL["net"], _EVAL["env"], e, _EVAL["seed"], _EVAL["sampled"], _EVAL["recovery"])


def evaluate_policy(path, *, worlds, grid_source: str = "gt", episodes: int = 30, seed: int = 0, workers: int = 1,
                    gap_policy=None, stack: str | None = None, backend: Backend | None = None,
                    progress=None, sampled: bool = False, condition: Condition = Condition(),
                    recovery: RecoveryConfig | None = None) -> dict:
    """Roll the policy in checkpoint ``path`` out for ``episodes`` episodes (episode k on world
    k mod len(worlds), seed from (``seed``, k)), deterministic actions (``sampled``: drawn from the
    policy, reproducibly per seed; a selector's gap policy stays deterministic). A selector runs over the
    gap policy in ``gap_policy`` and the behaviour ``stack`` (default: those its training used; no
    gap policy there: the scripted one). One task an episode, on ``backend`` (default: ``workers``
    local processes); the networks travel with the tasks, so a cluster needs none of the files.
    Every episode runs under ``condition`` (physics, drive, lidar noise, odometry, start), recorded
    in the result. A gap policy's actions pass through the ``recovery`` watchdog when one is given
    (recorded too). Returns the summary with every episode under ``"episodes"``."""
    net, ck = load_policy(path)
    if episodes < 1:
        raise ConfigError(f"need at least one episode, got {episodes}")
    if ck["kind"] != "gap_policy":
        gap_policy = gap_policy or trained_over(ck)
        stack = stack or ck["train"].get("stack", "stack")
    check_env(ck["kind"], grid_source, stack)  # before any worker starts
    gap_net = load_policy(gap_policy, "gap_policy")[0] if ck["kind"] != "gap_policy" and gap_policy else None
    results: list = [None] * episodes
    with run_tasks(_episode, range(episodes), backend or Backend("local", workers), init=_init_eval,
                   init_args=(net, ck["kind"], worlds, grid_source, gap_net, stack, seed, sampled, condition,
                              recovery)) as done:
        for e, r in done:
            results[e] = r
            if progress is not None:
                progress(1)
    out = {"checkpoint": str(path), "kind": ck["kind"], "grid_source": grid_source, "seed": seed,
           "actions": "sampled" if sampled else "deterministic", "condition": condition.record(),
           "recovery": None if recovery is None else recovery.record(),
           **summarise(results), "episodes": [asdict(r) for r in results]}
    return out


def summary_lines(res: dict) -> list[str]:
    """:func:`evaluate_policy`'s result for a person: success with its 95 % interval, the causes of
    the failures, and success per door type."""
    from gapperc.stats import wilson

    eps = res["episodes"]
    k, n = sum(e["success"] for e in eps), len(eps)
    lo, hi = wilson(k, n)
    mean = res["mean_time_s"]
    lines = [f"{res['kind']} {res['checkpoint']} on {res['grid_source']} grids, {res['actions']} actions: "
             f"success {k / n:.1%} ({k} of {n}; 95 % interval {lo:.1%}-{hi:.1%})"
             + (f", mean time {mean:.1f} s" if mean is not None else ""),
             "failures: " + (", ".join(f"{c} {m}" for c, m in sorted(res["failures"].items())) or "none")]
    lines.append("by door type: " + ", ".join(f"{t} {sum(v)}/{len(v)}" for t, v in by_door_type(eps).items()))
    c = res.get("contact") or {}
    if c:
        lines.append(f"contact: clean success {c['clean_success_rate']:.1%} (no more than 0.5 s touching), "
                     f"mean contact {c['mean_contact_s']:.1f} s, wedged {c['mean_wedged_s']:.1f} s, peak force "
                     f"{c['max_peak_force_n']:.0f} N, mean track slip {c['mean_slip']:.3f} m/s")
    return lines


def by_door_type(episodes: list[dict]) -> dict[str, list[bool]]:
    """Each door type (sorted) → the successes of its episodes, in order."""
    out: dict[str, list[bool]] = {}
    for e in episodes:
        out.setdefault(e["door_type"], []).append(bool(e["success"]))
    return dict(sorted(out.items()))


def write_episodes(res: dict, out) -> list:
    """``out/episodes.csv`` (one row an episode) and ``out/summary.json`` (the whole result), written
    as one folder. The caller has claimed ``out``."""
    import csv
    import io

    from gapperc.files import atomic_output, write_json

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=[f.name for f in fields(EpisodeResult)], lineterminator="\n")
    writer.writeheader()
    writer.writerows(res["episodes"])
    with atomic_output(out, folder=True) as tmp:
        (tmp / "episodes.csv").write_text(buf.getvalue())
        write_json(tmp / "summary.json", res)
    return [out / "episodes.csv", out / "summary.json"]

"""Online PPO training of the gap policy (``GapBehaviour-v0``) and the RL selector
(``BehaviourSelection-v0``, τ reward, auxiliary head trained jointly), resumable.

Each iteration resets every member of the vector env from seeds of (``seed``, iteration), rolls
``n_steps`` steps (the gap env's 180-step episode, as the paper updates at the end of each
episode; :mod:`gapperc.learn.rollout`), and runs one PPO update (``ppo.update``). Everything the
next iteration depends on (weights, optimiser, the learner's generator, counters, history) is saved
at iteration boundaries, so a run resumed from its last checkpoint computes what an uninterrupted
one would, to the byte, on the same machine, worker and thread count.

A run with ``--out STEM`` writes ``STEM.run/`` (``state.pt``, the resumable checkpoint, written every
``checkpoint_s`` seconds and at the end; ``tb/``, TensorBoard logs; ``history.jsonl``), and at
the end the policy ``STEM.pt``, ``STEM.metrics.json``, the curve ``STEM.png`` and the card ``STEM.md``.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from gapperc.choices import GRID_SOURCES
from gapperc.config import check_fields
from gapperc.errors import ConfigError
from gapperc.files import atomic_output, write_text
from gapperc.learn import ppo
from gapperc.learn.networks import GapActorCritic, SelectorActorCritic, pooled_grid, with_command_input
from gapperc.learn.checkpoint import load_weights, read_checkpoint
from gapperc.learn.offline import aux_loss
from gapperc.learn.policies import gap_behaviour, load_policy, save_policy
from gapperc.learn.policy_eval import STACKS, derived_seed
from gapperc.parallel import Backend
from gapperc.sim.conditions import randomisation
from gapperc.sim.grid_source import LIDAR_PROFILES
from gapperc.sim.recovery import recovery_preset

TASKS = {"gap": "gap_policy", "selector": "selector_rl"}
TRAIN_SOURCES = (*GRID_SOURCES, "mix")
MIX = ("gt", "gt+noise", "lidar")
"""The members' grid sources under ``mix``, in turn (gt, gt+noise, lidar)."""
INFERENCE = ("workers", "learner")
RESUMABLE = ("steps", "checkpoint_s", "eval_every", "eval_episodes", "eval_sources")
"""Fields a resumed run may change: how long it runs, how often it saves and measures."""

NEW_FIELDS = {"log_std_final": None, "sharpen_from": 0, "command_input": False, "inference": "learner",
              "lidar_profile": "full", "recovery": "none"}
"""Fields added after runs were saved, with the values that reproduce those runs: their checkpoints resume."""


@dataclass(frozen=True)
class OnlineConfig:
    """One online PPO run; every default here."""

    task: str = "gap"
    """``gap`` (the gap behaviour) or ``selector`` (behaviour selection)."""
    worlds: str = "train"
    """World set trained on: a named set or a world-set folder, or several comma-separated."""
    grid_source: str = "gt"
    """Training grids: gt, gt+noise, lidar, or mix (members in turn gt, gt+noise, lidar)."""
    steps: int = 300_000
    """Environment steps to train for (rounded up to whole iterations)."""
    envs: int = 16
    """Members of the vector env (the paper's 16 workers)."""
    workers: int = 2
    """Processes the members are stepped in."""
    n_steps: int = 180
    """Steps per member per iteration."""
    epochs: int = 4
    minibatch: int = 360
    """Samples per gradient step: 32 steps per update of 16 x 180 samples."""
    lr: float = 1e-3
    anneal_steps: int = 0
    """Steps over which the learning rate falls linearly to a tenth of ``lr`` (0: constant)."""
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    max_grad_norm: float = 0.5
    log_std_init: float = -0.5
    """Gap policy: initial log standard deviation of its actions (std 0.61 of the [-1, 1] range)."""
    log_std_final: float | None = None
    """Gap policy: a ceiling on the learned log std that falls linearly from ``log_std_init`` (at
    ``sharpen_from`` steps) to this (at ``anneal_steps``, or ``steps``), so that the mean action alone,
    deterministic, gets through: a memoryless deterministic policy that jams holds its observation
    and so its action (None: no ceiling)."""
    sharpen_from: int = 0
    """Steps before the log std ceiling starts to fall: exploration first, then precision."""
    command_input: bool = False
    """Gap policy: the last command (observation ``command``) joins the robot state. The drive's lag
    and acceleration limits hold state that the stacked rs_t do not show: a robot pressed against a
    jamb looks the same pushing as resting. An ``init`` policy without the input gets it, its
    weights from the command zero (:func:`~gapperc.learn.networks.with_command_input`)."""
    success_bonus: float = 0.0
    """Gap policy: reward added on the step an episode gets through (0: the paper's reward, which
    pays only for progress, so a robot stuck at the frame keeps all that its approach earned)."""
    contact_penalty: float = 0.0
    """Gap policy: reward taken from every step that touches a wall, jamb, leaf or clutter (0: the
    paper's reward, which pays a rub of the frame as well as a clean pass)."""
    recovery: str = "none"
    """Gap policy: a watchdog of :data:`gapperc.sim.recovery.RECOVERIES` as part of the training world
    (``backoff``: when the policy pushes and the robot does not move, the back-off runs inside that
    step, its rewards the policy's; ``none``: the policy alone). Measurements stay without it."""
    inference: str = "workers"
    """Where the policy runs during rollouts: ``workers`` (a copy in each worker process, next to its
    members: no round trip per step, the rollout about 1.5 times as fast on 2 cores) or ``learner`` (in the
    learner process, all members' actions from one generator: how the policies committed before it
    were trained). See :mod:`gapperc.learn.rollout`."""
    aux: bool = True
    """Selector: train the auxiliary head jointly (False: the ablation, no head)."""
    aux_weight: float = 1.0
    init: str = ""
    """A policy checkpoint of the same kind to start from ("" = fresh weights): fine-tuning."""
    gap_policy: str = ""
    """Selector: the gap policy checkpoint underneath ("" = the scripted gap behaviour)."""
    stack: str = "stack"
    """Selector: the behaviour stack underneath, ``stack`` (Hybrid A*) or ``go_to_goal``."""
    seed: int = 0
    """Seed of every random draw: the weights, the episodes, the actions sampled."""
    threads: int = 2
    """Torch threads of the learner."""
    checkpoint_s: float = 120.0
    """Seconds between resumable checkpoints."""
    eval_every: int = 10
    """Iterations between measurements on the validation doorways (0: only at the end)."""
    eval_episodes: int = 30
    """Episodes of each measurement and of the final test, per grid source."""
    eval_worlds: str = "val"
    """World set measured on during training: what a run is chosen by (never the test set)."""
    test_worlds: str = "test"
    """World set of the final test, on every grid source: the figures the card reports."""
    randomise: str = ""
    """Domain randomisation: a name of :data:`gapperc.sim.conditions.RANDOMISATIONS` (``robust``,
    ``suite``) whose ranges each training episode draws its physics, drive, lidar noise, odometry
    and start from ("" = the nominal condition). Measurements stay nominal."""
    eval_sources: tuple[str, ...] = ("gt",)
    """Grid sources measured during training (at the end: :attr:`test_sources`)."""
    lidar_profile: str = "full"
    """How much of the lidar the training episodes' lidar grids simulate: ``full``, or ``train`` (the
    central ray of every 4th firing cycle, no angular jitter: :data:`gapperc.sim.grid_source.LIDAR_PROFILES`).
    Every measurement uses the full lidar."""

    def __post_init__(self):
        check_fields(self)
        if self.task not in TASKS:
            raise ConfigError(f"task must be one of {', '.join(TASKS)}, got {self.task!r}")
        if self.grid_source not in TRAIN_SOURCES:
            raise ConfigError(f"unknown grid source {self.grid_source!r}; known: {', '.join(TRAIN_SOURCES)}")
        bad = [s for s in self.eval_sources if s not in GRID_SOURCES]
        if bad:
            raise ConfigError(f"unknown evaluation grid source {bad[0]!r}; known: {', '.join(GRID_SOURCES)}")
        if self.inference not in INFERENCE:
            raise ConfigError(f"unknown inference {self.inference!r}; known: {', '.join(INFERENCE)}")
        if self.stack not in STACKS:
            raise ConfigError(f"unknown behaviour stack {self.stack!r}; known: {', '.join(STACKS)}")
        randomisation(self.randomise)
        if self.lidar_profile not in LIDAR_PROFILES:
            raise ConfigError(f"unknown lidar profile {self.lidar_profile!r}; known: {', '.join(LIDAR_PROFILES)}")
        if self.log_std_final is not None and self.log_std_final > self.log_std_init:
            raise ConfigError(f"log_std_final ({self.log_std_final}) must be at most log_std_init "
                              f"({self.log_std_init}): it is a falling ceiling")
        if self.command_input and self.task != "gap":
            raise ConfigError("command_input is for the gap policy; the selector's network takes grid, state and goal")
        if recovery_preset(self.recovery) is not None and self.task != "gap":
            raise ConfigError("recovery is for the gap policy; under a selector it wraps the gap behaviour")
        for name in ("success_bonus", "contact_penalty"):
            if getattr(self, name) and self.task != "gap":
                raise ConfigError(f"{name} is for the gap policy; the selector's reward is its τ label")
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.log_std_final is not None and self.task != "gap":
            raise ConfigError("log_std_final is for the gap policy's Gaussian actions; the selector's τ is Bernoulli")
        if min(self.steps, self.envs, self.workers, self.n_steps, self.epochs, self.minibatch, self.threads) < 1:
            raise ConfigError("steps, envs, workers, n_steps, epochs, minibatch and threads must be >= 1")
        if not 0 <= self.sharpen_from < self.ceiling_end:
            raise ConfigError(f"sharpen_from must be >= 0 and before the ceiling's end, got {self.sharpen_from}")
        if self.anneal_steps < 0:
            raise ConfigError(f"anneal_steps must be >= 0, got {self.anneal_steps}")
        if self.workers > self.envs:
            raise ConfigError(f"{self.workers} workers for {self.envs} environments: at most one per environment")
        if not (self.lr > 0 and 0 < self.gamma <= 1 and 0 <= self.gae_lambda <= 1 and self.clip > 0):
            raise ConfigError("need lr > 0, 0 < gamma <= 1, 0 <= gae_lambda <= 1 and clip > 0")

    @property
    def kind(self) -> str:
        return TASKS[self.task]

    @property
    def eval_seed(self) -> int:
        """Seed of the measurement episodes, apart from the training seeds."""
        return 10_000 + self.seed

    @property
    def ceiling_end(self) -> int:
        """Step at which the log std ceiling reaches ``log_std_final``."""
        return self.anneal_steps or self.steps

    @property
    def iterations(self) -> int:
        return -(-self.steps // (self.envs * self.n_steps))

    @property
    def test_sources(self) -> tuple[str, ...]:
        """Grid sources of the final test: gt, gt+noise and lidar, and the one trained on."""
        return MIX if self.grid_source in (*MIX, "mix") else (*MIX, self.grid_source)

    def sources(self) -> list[str]:
        if self.grid_source == "mix":
            return [MIX[i % len(MIX)] for i in range(self.envs)]
        return [self.grid_source] * self.envs


def run_paths(out: str | Path) -> dict[str, Path]:
    """Every file a run with stem ``out`` writes."""
    out = Path(out)
    run = out.with_name(out.name + ".run")
    return {"policy": out.with_suffix(".pt"), "metrics": out.with_suffix(".metrics.json"),
            "card": out.with_suffix(".md"), "curve": out.with_suffix(".png"), "run": run,
            "state": run / "state.pt", "tb": run / "tb", "history": run / "history.jsonl"}


def make_net(cfg: OnlineConfig):
    """Fresh weights from ``cfg.seed``, or those of ``cfg.init``, in the channels-last layout, in which
    oneDNN's convolution backward on this trunk is about a third faster (tools/bench_train.py). A
    policy saved from it loads into the default layout; the two may differ in the last float bits."""
    torch.manual_seed(cfg.seed)
    if cfg.init:
        net = load_policy(cfg.init, cfg.kind)[0]
        if cfg.task == "gap" and net.command and not cfg.command_input:
            raise ConfigError(f"{cfg.init}: a gap policy with the command input, but command_input is false")
        if cfg.task == "gap" and cfg.command_input and not net.command:
            net = with_command_input(net)
        net = net.train()
    elif cfg.task == "gap":
        net = GapActorCritic(log_std_init=cfg.log_std_init, command=cfg.command_input)
    else:
        net = SelectorActorCritic(aux=cfg.aux)
    return net.to(memory_format=torch.channels_last)


def learning_rate(cfg: OnlineConfig, step: int) -> float:
    if not cfg.anneal_steps:
        return cfg.lr
    return cfg.lr * max(0.1, 1.0 - step / cfg.anneal_steps)


def log_std_ceiling(cfg: OnlineConfig, step: int) -> float | None:
    """The gap policy's log std ceiling after ``step`` steps (None: none)."""
    if cfg.log_std_final is None:
        return None
    frac = min(1.0, max(0.0, (step - cfg.sharpen_from) / max(1, cfg.ceiling_end - cfg.sharpen_from)))
    return cfg.log_std_init + frac * (cfg.log_std_final - cfg.log_std_init)


def make_sampler(cfg: OnlineConfig, worlds, backend: Backend | None = None):
    """The rollout sampler of ``cfg.inference`` over ``cfg.envs`` members of the task's env
    (:mod:`gapperc.learn.rollout`), its ``cfg.workers`` rollout workers Ray actors with a Ray
    ``backend``."""
    from gapperc.learn.rollout import LearnerSampler, WorkerSampler
    from gapperc.sim.envs import BehaviourSelectionEnv, GapBehaviourEnv
    from gapperc.sim.vector import make_vector_env

    kw = {}
    if cfg.task == "selector":
        kw = {"gap_behaviour": gap_behaviour(cfg.gap_policy), "behaviour_stack": cfg.stack}
    if cfg.randomise:
        kw["randomise"] = randomisation(cfg.randomise)
    if cfg.lidar_profile != "full":
        kw["lidar_profile"] = cfg.lidar_profile
    for name in ("success_bonus", "contact_penalty"):
        if getattr(cfg, name):
            kw[name] = getattr(cfg, name)
    if (recovery := recovery_preset(cfg.recovery)) is not None:
        kw["recovery"] = recovery
    env_cls = GapBehaviourEnv if cfg.task == "gap" else BehaviourSelectionEnv
    max_steps = cfg.n_steps if cfg.task == "gap" else None
    ray = backend is not None and backend.kind == "ray"
    if ray and cfg.inference != "workers":
        raise ConfigError("--backend ray rolls out in Ray actors, each with its copy of the policy: it needs "
                          'inference = "workers"')
    if cfg.inference == "workers":
        return WorkerSampler(cfg.envs, cfg.workers, cfg.n_steps, cfg.gamma, env_cls, worlds, cfg.sources(),
                             backend=backend, max_steps=max_steps, **kw)
    env = make_vector_env(cfg.envs, workers=cfg.workers, env_cls=env_cls, worlds=worlds, grid_source=cfg.sources(),
                          max_steps=max_steps, **kw)
    return LearnerSampler(env, cfg.n_steps, cfg.gamma)


def flatten(buf, adv: np.ndarray, ret: np.ndarray) -> dict:
    """The rollout as one flat batch for ``ppo.update``, the grids pooled once (``grid_pooled``)."""
    T, N = buf.reward.shape
    out = {k: torch.from_numpy(v.reshape(T * N, *v.shape[2:])) for k, v in buf.obs.items()}
    out["grid_pooled"] = pooled_grid(out.pop("grid"))
    out.update(action=torch.from_numpy(buf.action.reshape(T * N, -1)), logp=torch.from_numpy(buf.logp.reshape(-1)),
               adv=torch.from_numpy(adv.reshape(-1)), ret=torch.from_numpy(ret.reshape(-1)),
               aux=torch.from_numpy(buf.aux.reshape(T * N, 5)))
    return out


def _diff(a: dict, b: dict) -> list[str]:
    return [k for k in a if k not in RESUMABLE and a.get(k) != b.get(k)]


STATE_KEYS = ("config", "iteration", "global_step", "wall_s", "net", "opt", "gen", "history", "evals", "recent")
"""What a run's ``state.pt`` holds."""


def _state(cfg, net, opt, gen, it, step, wall_s, history, evals, recent) -> dict:
    return {"config": asdict(cfg), "iteration": it, "global_step": step, "wall_s": wall_s, "net": net.state_dict(),
            "opt": opt.state_dict(), "gen": gen.get_state(), "history": history, "evals": evals, "recent": recent}


def _save_state(path: Path, state: dict) -> None:
    with atomic_output(path) as tmp:
        torch.save(state, tmp)


def load_state(path: Path, cfg: OnlineConfig) -> dict:
    """The resumable state at ``path``; a run of another config is refused (ConfigError)."""
    if not path.is_file():
        raise ConfigError(f"{path}: nothing to resume (no checkpoint of that run)")
    state = read_checkpoint(path, "training checkpoint")
    missing = sorted(set(STATE_KEYS) - set(state)) if isinstance(state, dict) else ["all"]
    if missing or not isinstance(state["config"], dict):
        raise ConfigError(f"{path}: not a gapperc training checkpoint (missing {', '.join(missing) or 'config'})")
    saved = dict(state["config"])
    saved = {**NEW_FIELDS, **saved}
    saved["eval_sources"] = tuple(saved.get("eval_sources", ()))
    changed = _diff(asdict(cfg), saved)
    if changed:
        k = changed[0]
        raise ConfigError(f"--resume with another config: {k} was {saved.get(k)!r}, now {getattr(cfg, k)!r} "
                          f"({len(changed)} field(s) differ; only {', '.join(RESUMABLE)} may change)")
    return state


def claim_run(out: str | Path, *, resume: bool, overwrite: bool) -> dict[str, Path]:
    """Check, before any work, that a run with stem ``out`` may write its files: a new run refuses an
    existing one (unless ``overwrite``, which replaces only a run folder gapperc wrote); ``resume``
    needs the earlier run's checkpoint and may replace its final files."""
    from gapperc.files import OutputError, claim_output, claim_outputs

    paths = run_paths(out)
    run = paths["run"]
    if resume:
        if not paths["state"].is_file():
            raise ConfigError(f"{run}: nothing to resume (no checkpoint of that run)")
    elif run.exists() and not overwrite:
        raise OutputError(f"run {run} exists (pass --resume to continue it or --overwrite to start again)")
    else:
        claim_output(run, folder=True, overwrite=True, what="run")  # replaced only if gapperc wrote it
    claim_outputs([paths[k] for k in ("policy", "metrics", "card", "curve")], overwrite=overwrite or resume,
                  what="checkpoint")
    return paths


def _open_run(paths: dict, resume: bool, history: list[dict]) -> None:
    """A fresh run folder (marked as gapperc's), or the resumed one with ``history.jsonl`` cut back to
    the checkpoint's iterations (the ones after it are computed again, identically)."""
    import shutil

    from gapperc.files import mark_folder

    run = paths["run"]
    if not resume and run.exists():
        shutil.rmtree(run)
    run.mkdir(parents=True, exist_ok=True)
    mark_folder(run)
    write_text(paths["history"], "".join(json.dumps(h) + "\n" for h in history))


def train_online(cfg: OnlineConfig, out: str | Path, *, resume: bool = False, progress=None, test_progress=None,
                 command: str = "", backend: Backend | None = None) -> dict:
    """Train, checkpointing under ``STEM.run``; returns the final metrics. ``progress(dict)`` is called
    after every iteration with steps, steps/s and success so far, ``test_progress(1)`` after each
    episode of the final test. A Ray ``backend`` rolls out on its cluster's actors (the same bytes
    as local workers for the same member split; ``inference = "workers"`` only). The caller has
    :func:`claim_run`."""
    from torch.utils.tensorboard import SummaryWriter

    from gapperc.world import world_set

    paths = run_paths(out)
    torch.set_num_threads(cfg.threads)
    worlds = world_set(cfg.worlds)
    val_worlds, test_worlds = world_set(cfg.eval_worlds), world_set(cfg.test_worlds)
    net = make_net(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=1e-5)
    gen = torch.Generator().manual_seed(cfg.seed)
    it, step, wall_s, history, evals, recent = 0, 0, 0.0, [], [], []
    if resume:
        st = load_state(paths["state"], cfg)
        load_weights(net, st["net"], paths["state"])
        try:
            opt.load_state_dict(st["opt"])
            gen.set_state(st["gen"])
        except (RuntimeError, KeyError, TypeError, ValueError) as err:
            raise ConfigError(f"{paths['state']}: its optimiser or generator state does not fit the run "
                              f"({type(err).__name__})") from None
        it, step, wall_s, history, evals, recent = (st[k] for k in ("iteration", "global_step", "wall_s", "history",
                                                                    "evals", "recent"))
    sampler = make_sampler(cfg, worlds, backend)  # a bad gap policy or cluster fails here, before the run folder
    try:
        _open_run(paths, resume, history)
        writer = SummaryWriter(str(paths["tb"]), purge_step=step if resume else None)
    except BaseException:
        sampler.close()
        raise
    aux_fn = aux_loss if cfg.task == "selector" and cfg.aux else None
    last_save = time.monotonic()
    try:
        while it < cfg.iterations:
            t0 = time.monotonic()
            seed = derived_seed(cfg.seed, it)
            for group in opt.param_groups:
                group["lr"] = learning_rate(cfg, step)
            buf = sampler.collect(net, seed, gen)
            t1 = time.monotonic()
            adv, ret = ppo.gae(buf.reward, buf.value, buf.done, buf.last_value, gamma=cfg.gamma, lam=cfg.gae_lambda)
            stats = ppo.update(net, opt, flatten(buf, adv, ret), epochs=cfg.epochs, minibatch=cfg.minibatch,
                               clip=cfg.clip, vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef,
                               max_grad_norm=cfg.max_grad_norm, generator=gen, aux_loss=aux_fn,
                               aux_weight=cfg.aux_weight)
            it += 1
            n = cfg.envs * cfg.n_steps
            step += n
            ceiling = log_std_ceiling(cfg, step)
            if ceiling is not None:
                with torch.no_grad():
                    net.log_std.clamp_(max=ceiling)
            t2 = time.monotonic()
            wall_s += t2 - t0
            recent = (recent + [e["success"] for e in buf.episodes])[-200:]
            row = {"iteration": it, "step": step, "wall_s": round(wall_s, 2), "lr": opt.param_groups[0]["lr"],
                   "steps_per_s": n / (t2 - t0),
                   "rollout_steps_per_s": n / (t1 - t0),
                   "success_rate": float(np.mean([e["success"] for e in buf.episodes])) if buf.episodes else None,
                   "success_recent": float(np.mean(recent)) if recent else None,
                   "episode_return": float(np.mean([e["return"] for e in buf.episodes])) if buf.episodes else None,
                   "episodes": len(buf.episodes), **asdict(stats)}
            if cfg.eval_every and it % cfg.eval_every == 0 and it < cfg.iterations:
                evals.append(_measure(net, cfg, val_worlds, it, step, wall_s, cfg.eval_sources))
                row["eval"], row["eval_worlds"] = evals[-1]["eval"], cfg.eval_worlds
            history.append(row)
            _log(writer, row)
            with open(paths["history"], "a") as f:
                f.write(json.dumps(row) + "\n")
            if progress is not None:
                progress(row)
            if time.monotonic() - last_save >= cfg.checkpoint_s or it == cfg.iterations:
                _save_state(paths["state"], _state(cfg, net, opt, gen, it, step, wall_s, history, evals, recent))
                last_save = time.monotonic()
    finally:
        sampler.close()
        writer.close()
    # the final test measures the policy inside the run folder; its card, metrics and curve are written
    # next, and STEM.pt last, so a run killed before the end leaves no STEM.pt without its card (and
    # --resume, whose state is past the last iteration, runs the final test again)
    staged = paths["run"] / "final.pt"
    save_policy(net, staged, train=asdict(cfg), info={"steps": step, "train_wall_s": wall_s})
    final = measure_saved(staged, cfg, test_worlds, it, step, wall_s, cfg.test_sources, progress=test_progress)
    metrics = {"task": cfg.task, "kind": cfg.kind, "steps": step, "iterations": it, "train_wall_s": round(wall_s, 1),
               "train": {"success_rate_last_200": float(np.mean(recent)) if recent else None},
               "test": final["test"], "test_worlds": cfg.test_worlds,
               "curve_worlds": cfg.eval_worlds, "curve": [_curve_point(e) for e in evals],
               "time_to_90": _time_to(evals, 0.9)}
    from gapperc.learn.cards import write_card

    write_card(paths, cfg, metrics, history, command=command)
    os.replace(staged, paths["policy"])
    return metrics


def measure_saved(policy: Path, cfg, worlds, it, step, wall_s, sources=MIX, progress=None) -> dict:
    """The final measurement, of the saved policy, on each grid source, over ``cfg.workers`` processes
    (the same episodes as :func:`_measure`'s: each is a pure function of policy, world and seed)."""
    from gapperc.learn.policy_eval import evaluate_policy

    test = {}
    for src in sources:
        res = evaluate_policy(policy, worlds=worlds, grid_source=src, episodes=cfg.eval_episodes,
                              seed=cfg.eval_seed, workers=cfg.workers, gap_policy=cfg.gap_policy or None,
                              stack=cfg.stack, progress=progress)
        test[src] = {k: res[k] for k in ("n_episodes", "success_rate", "mean_time_s", "mean_contact_steps",
                                         "failures")}
    return {"iteration": it, "step": step, "wall_s": round(wall_s, 2), "test": test}


def _measure(net, cfg, worlds, it, step, wall_s, sources) -> dict:
    """Deterministic success on ``worlds`` (the run's ``eval_worlds``, ``val``: what it is judged by
    while it trains), per grid source (policy_eval's episodes), under the key ``eval``."""
    from gapperc.learn.policy_eval import make_env, run_episode, summarise

    gap = load_policy(cfg.gap_policy, "gap_policy")[0] if cfg.task == "selector" and cfg.gap_policy else None
    net.eval()
    test = {}
    for src in sources:
        env = make_env(cfg.kind, worlds, src, gap_policy=gap, stack=cfg.stack)
        res = [run_episode(net, env, e, cfg.eval_seed) for e in range(cfg.eval_episodes)]
        test[src] = summarise(res)
        env.close()
    net.train()
    return {"iteration": it, "step": step, "wall_s": round(wall_s, 2), "eval": test}


def _during(e: dict) -> dict:
    """A measurement during training, per grid source (a run's state from before 2026-12-21 keeps it
    under ``test``, though it was measured on ``eval_worlds``)."""
    return e["eval"] if "eval" in e else e["test"]


def _curve_point(e: dict) -> dict:
    return {"step": e["step"], "wall_s": e["wall_s"],
            **{f"eval.{s}.success_rate": m["success_rate"] for s, m in _during(e).items()}}


def _time_to(evals: list[dict], rate: float) -> dict:
    """Per grid source, the first (step, training wall s) at which success on ``eval_worlds`` reached ``rate``."""
    out = {}
    for e in evals:
        for src, m in _during(e).items():
            if src not in out and (m["success_rate"] or 0) >= rate:
                out[src] = {"step": e["step"], "wall_s": e["wall_s"]}
    return out


def _log(writer, row: dict) -> None:
    s = row["step"]
    for key, tag in (("episode_return", "rollout/episode_return"), ("success_rate", "rollout/success_rate"),
                     ("policy_loss", "train/policy_loss"), ("value_loss", "train/value_loss"),
                     ("entropy", "train/entropy"), ("approx_kl", "train/approx_kl"),
                     ("clip_fraction", "train/clip_fraction"), ("aux_loss", "train/aux_loss"),
                     ("steps_per_s", "time/steps_per_s"), ("rollout_steps_per_s", "time/rollout_steps_per_s")):
        if row.get(key) is not None:
            writer.add_scalar(tag, row[key], s)
    for src, m in row.get("eval", {}).items():
        writer.add_scalar(f"eval/{row['eval_worlds']}/{src}/success_rate", m["success_rate"], s)
    writer.flush()

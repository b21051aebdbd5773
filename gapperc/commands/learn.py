"""``train``: the regressor and the supervised selector offline, the policies online (PPO)."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Optional

from gapperc.console import bar, command_line, say
from gapperc.learn.offline import TrainConfig
from gapperc.parallel import Backend

if TYPE_CHECKING:
    from gapperc.learn.online import OnlineConfig  # noqa: F401 (the options of a run's overrides)

ONLINE = ("worlds", "grid_source", "steps", "envs", "workers", "seed", "eval_episodes")
"""The OnlineConfig keys every online training command takes on its command line."""


@dataclass(frozen=True, kw_only=True)
class Run:
    """An online run: a checkpoint stem, its config, how an earlier run of it is treated, and where
    its rollout workers run (``--workers`` of them: processes here, or Ray actors)."""

    out: Path
    """Checkpoint stem: STEM.pt, .md (model card), .metrics.json, .png, and the resumable run STEM.run/."""
    resume: bool = False
    """Continue the run of that stem from its last checkpoint."""
    config: Optional[Path] = None
    """TOML of OnlineConfig keys (gapperc/learn/online.py)."""
    overwrite: bool = False
    """Replace an existing checkpoint (and run) of that stem."""
    backend: Backend = field(default_factory=Backend, metadata={"only": ("kind", "address"),
                                                                "flags": {"kind": "--backend"}})


@dataclass(frozen=True, kw_only=True)
class TrainGapPolicy(Run):
    online: dict = field(default_factory=dict, metadata={"overrides": "OnlineConfig", "only": ONLINE,
                                                         "flags": {"eval_episodes": "--test-episodes"}})


def train_gap_policy(a: TrainGapPolicy) -> None:
    """Train the gap behaviour policy with PPO on GapBehaviour-v0 (world m2 to m3, through the gap)."""
    _train_online(a, task="gap")


def _train_online(a: Run, **values) -> None:
    from gapperc.config import build_config
    from gapperc.learn.online import OnlineConfig, claim_run, train_online

    cfg = build_config(OnlineConfig, a.config, **values, **a.online)
    claim_run(a.out, resume=a.resume, overwrite=a.overwrite)
    per_iteration = cfg.envs * cfg.n_steps
    bars, test_bars = [], []  # made at the first iteration and test episode, after every check has passed

    def progress(row):
        if not bars:
            if cfg.iterations * per_iteration != cfg.steps:
                say(f"training {cfg.iterations * per_iteration:,} steps: {cfg.steps:,} rounded up to whole "
                    f"iterations of {per_iteration:,} ({cfg.envs} environments x {cfg.n_steps} steps)", err=True)
            bars.append(bar(total=cfg.iterations * per_iteration, unit="step"))
        rate = row["success_recent"]
        bars[0].set_postfix_str(f"{row['steps_per_s']:.0f} steps/s, training success (sampled) "
                                f"{'-' if rate is None else f'{rate:.0%}'}", refresh=False)
        bars[0].update(row["step"] - bars[0].n)

    def test_progress(n):
        if not test_bars:
            for b in bars:
                b.close()
            test_bars.append(bar(total=len(cfg.test_sources) * cfg.eval_episodes, unit="ep",
                                 desc=f"final test on {cfg.test_worlds}"))
        test_bars[0].update(n)

    try:
        metrics = train_online(cfg, a.out, resume=a.resume, progress=progress, test_progress=test_progress,
                               command=command_line(), backend=dataclasses.replace(a.backend, workers=cfg.workers))
    finally:
        for b in bars + test_bars:
            b.close()
    for src, m in metrics["test"].items():
        say(f"test {src}: success {m['success_rate']:.1%} over {m['n_episodes']} episodes")
    say(f"wrote {Path(a.out).with_suffix('.pt')} (card {Path(a.out).with_suffix('.md')})")


@dataclass(frozen=True, kw_only=True)
class Offline:
    """A supervised run on two datasets."""

    data: Optional[Path] = None
    """Training dataset folder (build-dataset output)."""
    test_data: Optional[Path] = None
    """Test dataset folder, unseen worlds."""


def _train_offline(cfg: TrainConfig, a) -> None:
    from gapperc.errors import ConfigError
    from gapperc.learn.offline import train_supervised

    if a.data is None or a.test_data is None:
        raise ConfigError("supervised training needs --data and --test-data")
    path, test = train_supervised(cfg, a.data, a.test_data, a.out, command=command_line(), overwrite=a.overwrite,
                                  progress=lambda e, loss: say(f"epoch {e + 1}/{cfg.epochs}: loss {loss:.4f}"))
    for src, m in test.items():
        say(f"test {src}: width {m['width_error_cm']:.2f} cm, distance {m['marker_distance_error_m']:.3f} m, "
            f"angle {m['marker_angle_error_deg']:.1f} deg, tau accuracy {m['tau_accuracy']:.3f}")
    say(f"wrote {path}")


@dataclass(frozen=True, kw_only=True)
class TrainAux(Offline):
    out: Path
    """Checkpoint stem: STEM.pt, STEM.md (model card), STEM.metrics.json."""
    train: TrainConfig = field(default_factory=TrainConfig, metadata={"only": ("grid_source", "epochs", "seed")})
    overwrite: bool = False
    """Replace an existing checkpoint of that stem."""


def train_aux(a: TrainAux) -> None:
    """Train the auxiliary regressor alone (w, m2_dist, m2_angle, m3_dist, m3_angle; MSE)."""
    _train_offline(dataclasses.replace(a.train, mode="aux"), a)


@dataclass(frozen=True, kw_only=True)
class TrainSelector(Offline, Run):
    supervised: bool = field(default=True, metadata={"flag": "--supervised/--rl"})
    """The paper's supervised baseline (TrainConfig), or PPO on BehaviourSelection-v0 (OnlineConfig)."""
    epochs: Optional[int] = None
    """--supervised: epochs [default: TrainConfig.epochs]."""
    online: dict = field(default_factory=dict, metadata={
        "overrides": "OnlineConfig", "only": (*ONLINE, "aux", "gap_policy", "stack"),
        "flags": {"eval_episodes": "--test-episodes", "aux": "--aux/--no-aux"}})


def train_selector(a: TrainSelector) -> None:
    """Train the selector: on the τ label (MSE) with the auxiliary loss, or online with PPO (--rl)."""
    from gapperc.config import build_config

    if not a.supervised:
        _train_online(a, task="selector")
        return
    cfg = build_config(TrainConfig, mode="selector", epochs=a.epochs, grid_source=a.online.get("grid_source"),
                       seed=a.online.get("seed"))
    _train_offline(cfg, a)

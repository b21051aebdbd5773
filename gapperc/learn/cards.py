"""Model cards of the online-trained policies: ``STEM.md``, ``STEM.metrics.json`` and the training
curve ``STEM.png`` (success rate against steps), each written whole."""
from __future__ import annotations

import inspect
import json
from dataclasses import asdict

from gapperc.files import write_bytes, write_json, write_text
from gapperc.learn.networks import GapActorCritic, SelectorActorCritic
from gapperc.render import figure_png


def curve_png(history: list[dict], curve: list[dict], worlds: str = "val") -> bytes:
    """Training success (sampled actions, per iteration) and success on the ``worlds`` doorways per
    grid source (deterministic actions) against environment steps, training wall time on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    steps = [h["step"] for h in history if h.get("success_rate") is not None]
    ax.plot(steps, [h["success_rate"] for h in history if h.get("success_rate") is not None], color="0.6", lw=1,
            label="training episodes (sampled actions)")
    # curves written before 2026-12-21 name their eval_worlds points test.*
    sources = sorted({k for c in curve for k in c if k.startswith(("eval.", "test."))})
    for key in sources:
        pts = [(c["step"], c[key]) for c in curve if c.get(key) is not None]
        if pts:
            ax.plot(*zip(*pts), marker="o", label=f"{key.split('.')[1]} grids, {worlds} doorways (deterministic)")
    ax.axhline(0.9, color="k", ls=":", lw=0.8)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("success rate")
    ax.set_ylim(-0.02, 1.02)
    if history and history[-1]["step"]:
        per_step = max(history[-1]["wall_s"], 1e-9) / history[-1]["step"]
        top = ax.secondary_xaxis("top", functions=(lambda s: s * per_step, lambda w: w / per_step))
        top.set_xlabel("training wall time, s")
    ax.legend(loc="lower right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return figure_png(fig)


METRICS_HEADING = "## Metrics (test doorways)"


def metrics_lines(test: dict) -> list[str]:
    """The card's lines of test figures, one per grid source of ``test`` (metrics.json's "test")."""
    def mean_time(t):
        return "– (no success)" if t is None else f"{t:.1f} s"

    return [f"- `{src}` grids: success {m['success_rate']:.1%}, mean time {mean_time(m['mean_time_s'])}, "
            f"failures {m['failures'] or 'none'}" for src, m in test.items()]


def _ceiling_sentence(cfg) -> str:
    if cfg.log_std_final is None:
        return ""
    return (f" Its action log std was held under a ceiling falling from {cfg.log_std_init} to {cfg.log_std_final} "
            f"between steps {cfg.sharpen_from:,} and {cfg.ceiling_end:,} (`log_std_final`), so that the mean action, "
            f"which the deterministic policy runs, gets through alone.")


def write_card(paths: dict, cfg, metrics: dict, history: list[dict], *, command: str) -> None:
    net_doc = inspect.cleandoc((GapActorCritic if cfg.task == "gap" else SelectorActorCritic).__doc__)
    write_json(paths["metrics"], metrics)
    write_bytes(paths["curve"], curve_png(history, metrics["curve"], metrics.get("curve_worlds", "val")))
    name = paths["policy"].stem
    lines = [f"# {name}", "", f"Made by: `{command or 'gapperc.learn.online.train_online'}`", "",
             f"PPO ({'GapBehaviour-v0' if cfg.task == 'gap' else 'BehaviourSelection-v0'}), "
             f"{metrics['steps']:,} environment steps in {metrics['iterations']} iterations, "
             f"{metrics['train_wall_s']:.0f} s of training wall time (measurements excluded) on this machine "
             f"({cfg.workers} worker process(es), {cfg.threads} learner threads)."
             + (f" Fine-tuned from `{cfg.init}` (see its card for how that was trained)." if cfg.init else "")
             + _ceiling_sentence(cfg), "",
             f"![training curve]({paths['curve'].name})", "", "## Data", "",
             f"Trained on the `{cfg.worlds}` world set with `{cfg.grid_source}` grids; the curve measured on "
             f"the `{cfg.eval_worlds}` doorways (what the run is judged by while it trains), the figures below "
             f"on the `{cfg.test_worlds}` doorways, deterministic actions, the episodes of "
             f"`gapperc evaluate-policy {paths['policy'].as_posix()} --worlds {cfg.test_worlds} "
             f"--episodes {cfg.eval_episodes} "
             f"--seed {cfg.eval_seed} --grid-source SOURCE`.", "", "## Network", "", net_doc, "",
             "## Training config", "", "```json", json.dumps(asdict(cfg), indent=1), "```", "",
             METRICS_HEADING, "", *metrics_lines(metrics["test"])]
    if metrics.get("time_to_90"):
        lines += ["", f"Time to 90 % success on `{cfg.eval_worlds}`: " + ", ".join(
            f"`{s}` {v['step']:,} steps / {v['wall_s']:.0f} s" for s, v in metrics["time_to_90"].items())
            + (f" (of this fine-tune, after the training of `{cfg.init}`)" if cfg.init else "")]
    write_text(paths["card"], "\n".join(lines) + "\n")

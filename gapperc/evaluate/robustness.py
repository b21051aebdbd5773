"""``gapperc evaluate-policy P --suite robust``: one policy under a fixed matrix of conditions
(:data:`gapperc.sim.conditions.SUITES`), the same episodes in each, written as ``suite.json`` and a
heat map of condition x door type (``report.html``)."""
from __future__ import annotations

import html
import os
from pathlib import Path

import numpy as np

from gapperc.learn.policy_eval import by_door_type, evaluate_policy
from gapperc.sim.conditions import suite as suite_conditions
from gapperc.stats import wilson


def condition_summary(res: dict) -> dict:
    """Success with its 95 % interval, failure causes, contact steps, success per door type, and
    every episode (``runs``)."""
    eps = res["episodes"]
    k, n = sum(e["success"] for e in eps), len(eps)
    lo, hi = wilson(k, n)
    return {"success_rate": k / n, "successes": k, "episodes": n, "interval_95": [lo, hi],
            "failures": res["failures"], "mean_contact_steps": res["mean_contact_steps"], "contact": res["contact"],
            "mean_time_s": res["mean_time_s"],
            "by_door_type": {t: {"success_rate": sum(v) / len(v), "episodes": len(v)}
                             for t, v in by_door_type(eps).items()},
            "condition": res["condition"], "runs": eps}


def run_suite(path, name: str = "robust", *, progress=None, **kw) -> dict:
    """Every condition of suite ``name`` with :func:`evaluate_policy`'s other arguments ``kw`` (the
    same worlds, episodes and seeds in each). ``progress`` gets one call per episode."""
    conditions = suite_conditions(name)
    out = {"suite": name, "checkpoint": str(path), "conditions": {}}
    for label, cond in conditions.items():
        res = evaluate_policy(path, condition=cond, progress=progress, **kw)
        out.update(kind=res["kind"], grid_source=res["grid_source"], seed=res["seed"], actions=res["actions"],
                   recovery=res["recovery"])
        out["conditions"][label] = {**condition_summary(res), "unreached": cond.unreached(res["grid_source"])}
    return out


def suite_html(res: dict) -> str:
    """The page: the heat map of success per condition and door type, then the table of each
    condition's success, interval, failures and contact steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gapperc.evaluate.page import html_table, png_img

    labels = list(res["conditions"])
    types = sorted({t for c in res["conditions"].values() for t in c["by_door_type"]})
    grid = np.full((len(labels), len(types) + 1), np.nan)
    for i, lab in enumerate(labels):
        c = res["conditions"][lab]
        for j, t in enumerate(types):
            if t in c["by_door_type"]:
                grid[i, j] = c["by_door_type"][t]["success_rate"]
        grid[i, -1] = c["success_rate"]
    fig, ax = plt.subplots(figsize=(1.4 * len(types) + 4, 0.45 * len(labels) + 1.6))
    im = ax.imshow(grid * 100, cmap="RdYlGn", vmin=0, vmax=100, aspect="auto")
    ax.set_xticks(range(len(types) + 1), [*types, "all"])
    ax.set_yticks(range(len(labels)), labels)
    for (i, j), v in np.ndenumerate(grid):
        if np.isfinite(v):
            ax.text(j, i, f"{v:.0%}", ha="center", va="center", fontsize=8)
    watch = "no recovery" if res.get("recovery") is None else "back-off recovery"
    ax.set_title(f"success, % ({res['grid_source']} grids, {res['actions']} actions, {watch})")
    fig.colorbar(im, ax=ax, label="success %")
    fig.tight_layout()
    rows = [[lab, f"{c['success_rate']:.1%}", f"{c['interval_95'][0]:.1%}-{c['interval_95'][1]:.1%}",
             f"{c['successes']}/{c['episodes']}",
             ", ".join(f"{k} {v}" for k, v in sorted(c["failures"].items())) or "none",
             f"{c['contact']['clean_success_rate']:.1%}", f"{c['contact']['mean_contact_s']:.1f}",
             f"{c['contact']['mean_wedged_s']:.1f}", f"{c['contact']['max_peak_force_n']:.0f}",
             ", ".join(c["unreached"]) or "–"]
            for lab, c in res["conditions"].items()]
    table = html_table(["condition", "success", "95 % interval", "episodes", "failures", "clean success",
                        "mean contact (s)", "mean wedged (s)", "peak force (N)",
                        f"not on {res['grid_source']} grids"], rows)
    title = f"Robustness suite '{res['suite']}': {res['checkpoint']}"
    rec = res.get("recovery")
    recovery = "none" if rec is None else html.escape(", ".join(f"{k} {v}" for k, v in rec.items()))
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
            "td,th{border:1px solid #999;padding:3px 8px}</style></head><body>"
            f"<h1>{html.escape(title)}</h1><p>Every condition runs the same episodes (worlds, seeds, start "
            f"draws); its presets and the fields they resolve to are in suite.json. Recovery watchdog: {recovery}.</p>"
            f"{png_img(fig)}{table}</body></html>")


def write_suite(res: dict, out: str | os.PathLike) -> list[Path]:
    """``out/suite.json`` and ``out/report.html``, written as one folder (the caller claimed it)."""
    from gapperc.files import atomic_output, write_json, write_text

    out = Path(out)
    page = suite_html(res)
    with atomic_output(out, folder=True) as tmp:
        write_json(tmp / "suite.json", res)
        write_text(tmp / "report.html", page)
    return [out / "suite.json", out / "report.html"]


def suite_lines(res: dict) -> list[str]:
    """One line a condition, for a person."""
    out = [f"{res['kind']} {res['checkpoint']}, suite {res['suite']}, {res['grid_source']} grids:"]
    for lab, c in res["conditions"].items():
        lo, hi = c["interval_95"]
        fails = ", ".join(f"{k} {v}" for k, v in sorted(c["failures"].items())) or "none"
        moot = f"  ({' and '.join(c['unreached'])}: not on {res['grid_source']} grids)" if c["unreached"] else ""
        out.append(f"  {lab:22s} {c['success_rate']:6.1%} ({lo:.0%}-{hi:.0%})  failures: {fails}{moot}")
    return out

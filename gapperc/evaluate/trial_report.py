"""``report.html`` of an evaluation: one self-contained page (figures as embedded PNGs) that shows
Table I with confidence intervals, the time histograms, why each trial ended, every trial's
trajectory over its world's map coloured by the behaviour that ran, and the door-type, width and
refusal tables."""
from __future__ import annotations

import html

import numpy as np

from gapperc.evaluate.page import html_table as _table
from gapperc.evaluate.page import png_img as _png
from gapperc.evaluate.trials import BEHAVIOURS, CAUSES, MODE_NAMES, PAPER, Trace, Trial

COLOURS = {"path_follow": "#1f77b4", "decollide": "#d62728", "orientation_correction": "#9467bd",
           "gap_behaviour": "#2ca02c"}
CAUSE_COLOURS = {"success": "#2ca02c", "diverged": "#000000", "tipped": "#8c564b", "refused": "#98df8a",
                 "oscillation": "#e377c2",
                 "switched_too_early": "#ff7f0e", "switched_too_late": "#bcbd22", "no_path": "#1f77b4",
                 "collision": "#d62728", "stuck": "#7f7f7f", "timeout": "#17becf"}
"""One colour per cause of :data:`CAUSES`, by name."""


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f}"


def _num(v, fmt=".1f") -> str:
    return "–" if v is None else format(v, fmt)


def _split_table(ms: dict, key: str, label: str) -> str:
    """Success per value of ``summary["modes"][mode][key]`` (door type, width), a column per mode."""
    values = sorted({v for s in ms.values() for v in s[key]})
    return _table([label, *ms], [[v, *(f"{_pct(s[key][v]['success_rate'])} % of {s[key][v]['trials']}"
                                       if v in s[key] else "–" for s in ms.values())] for v in values])


def _success_figure(summary: dict) -> str:
    import matplotlib.pyplot as plt

    modes = list(summary["modes"])
    fig, ax = plt.subplots(figsize=(6, 3.2))
    x = np.arange(len(modes))
    rate = np.array([summary["modes"][m]["success_rate"] or 0.0 for m in modes]) * 100
    lo = np.array([summary["modes"][m]["ci95"][0] or 0.0 for m in modes]) * 100
    hi = np.array([summary["modes"][m]["ci95"][1] or 0.0 for m in modes]) * 100
    ax.bar(x, rate, color="#4c72b0", label="gapperc")
    ax.errorbar(x, rate, yerr=np.clip([rate - lo, hi - rate], 0, None), fmt="none", ecolor="black", capsize=4,
                label="95 % CI")
    ax.scatter(x, [PAPER[m][0] for m in modes], marker="D", color="#dd8452", zorder=3, label="paper")
    ax.set_xticks(x, [MODE_NAMES[m].replace(" gap behaviour", "\n") for m in modes], fontsize=8)
    ax.set_ylabel("success %")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return _png(fig)


def _time_figure(rows: list[Trial], modes: list[str]) -> str:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(modes), figsize=(3.2 * len(modes), 2.6), squeeze=False, sharey=True)
    top = max([r.time_s for r in rows] + [1.0])
    bins = np.linspace(0, top, 16)
    for ax, mode in zip(axes[0], modes):
        mine = [r for r in rows if r.mode == mode]
        ax.hist([[r.time_s for r in mine if r.success], [r.time_s for r in mine if not r.success]], bins=bins,
                stacked=True, color=["#2ca02c", "#d62728"], label=["success", "failure"])
        ax.axvline(PAPER[mode][1], color="#dd8452", ls="--", label="paper mean")
        ax.set_title(mode, fontsize=9)
        ax.set_xlabel("time (s)")
    axes[0][0].set_ylabel("trials")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    return _png(fig)


def _cause_figure(summary: dict) -> str:
    import matplotlib.pyplot as plt

    modes = list(summary["modes"])
    fig, ax = plt.subplots(figsize=(6, 2.6))
    left = np.zeros(len(modes))
    for c in CAUSES:
        n = np.array([summary["modes"][m]["causes"].get(c, 0) for m in modes], float)
        if n.any():
            ax.barh(modes, n, left=left, color=CAUSE_COLOURS[c], label=c)
            left += n
    ax.set_xlabel("trials")
    ax.legend(fontsize=7, ncol=3, loc="lower right")
    fig.tight_layout()
    return _png(fig)


def _trajectory_figure(rows: list[Trial], traces: list[Trace], worlds: dict, mode: str) -> str:
    """One panel per trial: the world's ground-truth map, the markers, and the path coloured by behaviour."""
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from gapperc.perception.ground_truth import world_raster

    idx = [i for i, r in enumerate(rows) if r.mode == mode]
    cols = min(6, len(idx))
    nrows = int(np.ceil(len(idx) / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(2.2 * cols, 2.0 * nrows), squeeze=False)
    for ax in axes.ravel():
        ax.set_axis_off()
    for ax, i in zip(axes.ravel(), idx):
        r, t, w = rows[i], traces[i], worlds[rows[i].world]
        ras = world_raster(w)
        nx, ny = ras.values.shape
        x0, y0 = ras.origin
        ax.imshow(ras.values.T, origin="lower", cmap="Greys", vmin=0, vmax=1.5, interpolation="nearest",
                  extent=(x0, x0 + nx * ras.res, y0, y0 + ny * ras.res))
        mk = np.asarray(w.meta.markers)[:, :2]
        pts = np.vstack([t.poses[:, :2], mk])
        lo, hi = pts.min(0) - 1.0, pts.max(0) + 1.0
        half = max(hi - lo) / 2  # a square view, so that every panel has the same scale and shape
        mid = (lo + hi) / 2
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        seg = np.stack([t.poses[:-1, :2], t.poses[1:, :2]], axis=1)
        ax.add_collection(LineCollection(seg, colors=[COLOURS[BEHAVIOURS[b]] for b in t.behaviours], linewidths=1.5))
        ax.scatter(mk[:, 0], mk[:, 1], s=8, color="#ff7f0e", zorder=3)
        ax.scatter(*t.poses[0, :2], s=12, marker="s", color="black", zorder=3)
        ax.set_title(f"#{r.trial} {r.door_type} {r.width:.2f} m\n{r.cause} {r.time_s:.0f} s", fontsize=6,
                     color="#2ca02c" if r.success else "#d62728")
    handles = [plt.Line2D([], [], color=c, label=b) for b, c in COLOURS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=7)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    return _png(fig)


STYLE = """body{font-family:sans-serif;max-width:1400px;margin:1em auto;color:#222}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #bbb;padding:2px 6px;font-size:13px}
th{background:#eee}img{max-width:100%}h2{border-bottom:1px solid #ccc}"""



def _contact_cells(c: dict) -> list[str]:
    """A mode's clean success, contact and wedged time and peak force (summaries older than the
    contact figures have none: dashes)."""
    if not c:
        return ["–"] * 4
    return [_pct(c["clean_success_rate"]), _num(c["mean_contact_s"]), _num(c["mean_wedged_s"]),
            _num(c["max_peak_force_n"], ".0f")]

def report_html(summary: dict, rows: list[Trial], traces: list[Trace], worlds: list) -> str:
    """The page as a string (see the module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    by_name = {w.name: w for w in worlds}
    modes = list(summary["modes"])
    ms = summary["modes"]
    table1 = _table(["mode", "success %", "95 % CI", "time (s), all trials", "time (s), successes",
                     "operator actions", "reached m1 %", "paper success %", "paper time (s)"],
                    [[MODE_NAMES[m], _pct(s["success_rate"]), f"{_pct(s['ci95'][0])}–{_pct(s['ci95'][1])}",
                      _num(s["mean_time_s"]), _num(s["mean_time_success_s"]), _num(s["operator_actions"], ".0f"),
                      _pct(s["reached_m1_rate"]), PAPER[m][0], PAPER[m][1]] for m, s in ms.items()])
    behaviour = _table(["mode", *BEHAVIOURS, "switches", "contact steps", "clean success %", "contact (s)",
                        "wedged (s)", "peak force (N)"],
                       [[m, *(_num(s["behaviour_s"][b]) for b in BEHAVIOURS), _num(s["mean_switches"]),
                         _num(s["mean_contact_steps"]), *_contact_cells(s.get("contact") or {})]
                        for m, s in ms.items()])
    blocked = {m: s.get("impassable", {}) for m, s in ms.items()}
    refusals = _table(["mode", "impassable trials", "refusals", "wedges", "refusal %", "false refusals on passable %"],
                      [[m, b.get("trials", 0), b.get("refusals", "–"), b.get("wedges", "–"),
                        _pct(b.get("refusal_rate")), _pct(ms[m].get("false_refusal_rate"))]
                       for m, b in blocked.items()])
    trial_rows = _table(["mode", "trial", "world", "door", "width", "success", "time", "cause", "actions", "switches",
                         "gap behaviour s", "decollide s", "contacts", "contact s", "peak force N"],
                        [[r.mode, r.trial, r.world, r.door_type, f"{r.width:.3f}", r.success, r.time_s, r.cause,
                          r.operator_actions, r.switches, r.gap_behaviour_s, r.decollide_s, r.contact_steps,
                          r.contact_s, f"{r.peak_force_n:.0f}"]
                         for r in rows])
    traj = "".join(f"<h3>{html.escape(MODE_NAMES[m])}</h3>{_trajectory_figure(rows, traces, by_name, m)}"
                   for m in modes)
    title = f"gapperc evaluation: {summary['worlds']}, {summary['grid_source']} grids"
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title><style>{STYLE}</style></head>
<body><h1>{html.escape(title)}</h1>
<p>{summary['trials']} paired trials per mode, seed {summary['seed']}; time limit {summary['time_limit_s']} s, the
stack gives up after {summary['stall_s']} s without progress.
Gap policy <code>{html.escape(summary['gap_policy'])}</code>,
selector <code>{html.escape(str(summary['selector']))}</code>.</p>
<h2>Table I</h2>{table1}{_success_figure(summary)}
<h2>Time</h2>{_time_figure(rows, modes)}
<h2>Why trials ended</h2>{_cause_figure(summary)}
{_table(["mode", *CAUSES], [[m, *(s["causes"].get(c, 0) for c in CAUSES)] for m, s in ms.items()])}
<h2>Time in each behaviour (mean s per trial)</h2>{behaviour}
<h2>Door types (passable gaps)</h2>{_split_table(ms, "door_types", "door type")}
<h2>Gap width</h2>{_split_table(ms, "widths", "width (m)")}
<h2>Gaps too narrow to pass</h2>{refusals}
<h2>Trajectories</h2><p>Coloured by the behaviour that ran: """ + ", ".join(
        f'<span style="color:{c}">{b}</span>' for b, c in COLOURS.items()) + f""". Squares: starts; dots: m1..m4.</p>
{traj}
<h2>Every trial</h2><details><summary>{len(rows)} trials</summary>{trial_rows}</details>
</body></html>
"""

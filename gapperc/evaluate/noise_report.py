"""``gapperc noise-report``: the perception gap measured where it arises. The same scripted
episodes (a privileged driver, so every grid source sees the same poses) are rolled out under each
lidar preset, and ground truth along them is corrupted by the calibrated and the hand-set
``gt+noise``. Every source is scored against ground truth at the true pose, pooled over all steps:
by distance band, by region, per cell (heatmaps), against the default lidar itself, and by what
the gap looks like to the policy (``read_gap``).

``OUT/`` holds ``report.html`` (one self-contained page), ``report.json`` and ``episodes.npz``
(every source's three-state grids, ground truth, poses, worlds, steps: the report's numbers
recompute from it).
"""
from __future__ import annotations

import html
import json
import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from gapperc.dataset.episode import episode_seed, rollout_task, set_worlds
from gapperc.dataset.spec import DatasetSpec
from gapperc.errors import ConfigError
from gapperc.grid import CELL_X, CELL_Y, FREE, OCCUPIED, UNKNOWN
from gapperc.parallel import Backend, run_tasks
from gapperc.perception.metrics import BANDS_M, gap_coordinates, read_gap, scores
from gapperc.evaluate.page import html_table, png_img
from gapperc.evaluate.sim_to_real import RANGE_BANDS_M
from gapperc.sensors import NoiseConfig, OdometryNoise, SensorConfig, odometry_preset, preset
from gapperc.sim.conditions import Condition
from gapperc.sim.grid_source import HandSetCorruption
from gapperc.sim.noise_model import default_noise_model

LIDAR_VARIANTS = {"lidar": ("default", "default"), "lidar (no noise)": ("none", "none"),
                  "lidar (harsh)": ("harsh", "harsh"), "lidar (real-vlp16)": ("real-vlp16", "default")}
"""Lidar sources: (noise preset, odometry preset). ``lidar`` is the reference the others are held to."""
REFERENCE = "lidar"
CALIBRATED, HANDSET = "gt+noise (calibrated)", "gt+noise (hand-set)"
GAP_BANDS_M = (0.0, 1.0, 2.0, 3.0, 4.0, math.inf)
"""Bands of distance from the robot's centre to the gap's centre, m."""
_BX, _BY = np.meshgrid(CELL_X, CELL_Y, indexing="ij")
_DIST = np.hypot(_BX, _BY)
REGIONS = {"ahead": (_BX > 0) & (np.abs(_BY) <= 1.0), "sides": np.abs(_BY) > 1.0,
           "behind": (_BX <= 0) & (np.abs(_BY) <= 1.0)}
"""Fixed robot-frame regions (the gap's channel moves with the gap: :func:`channel_mask`)."""

@dataclass(frozen=True)
class LidarSetup:
    """What a lidar source is made of: its noise, its odometry, the sensor, and whether the robot's
    body blocks beams (the blind zone around it)."""

    noise: NoiseConfig
    odometry: OdometryNoise
    sensor: SensorConfig = SensorConfig()
    self_occlusion: bool = True

    @classmethod
    def of_presets(cls, noise: str, odometry: str) -> LidarSetup:
        return cls(preset(noise), odometry_preset(odometry))

    def source_args(self) -> dict:
        """:class:`~gapperc.sim.grid_source.LidarGridSource` arguments."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


NOISE_PARTS = {"range noise": ("range_sigma", "range_bias_sigma", "range_bias"), "angular jitter": ("angle_sigma",),
               "mixed pixels": ("divergence", "subrays"), "dropout": ("drop_rate", "drop_range", "drop_grazing")}
"""The lidar's noise sources, as the :class:`NoiseConfig` fields each one sets."""
FACTORS = (*NOISE_PARTS, "odometry drift", "body blind zone")
"""What the ablation switches off one at a time, and on one at a time."""
SETTINGS = {"gimbal phase +90°": {"gimbal_phase": math.pi / 2}, "gimbal phase +180°": {"gimbal_phase": math.pi},
            "return mode last": {"return_mode": "last"}, "return mode dual": {"return_mode": "dual"}}
"""Sensor settings that have no "off": each is the reference with that one setting changed."""
ABLATION_FIGURES = ("occupied_iou", "free_iou", "unknown_fraction", "disagreement_vs_gt", "gap_open_fraction",
                    "gap_width_error_m")


def ablation_setups(ref: LidarSetup) -> dict[str, LidarSetup]:
    """The ablation's lidar sources: ``all on`` (``ref``), ``all off`` (no noise, no drift, no body),
    each factor of :data:`FACTORS` ``off`` (``ref`` without it) and ``alone`` (``all off`` with
    it), and each setting of :data:`SETTINGS` (``ref`` with it)."""
    clean, still = NoiseConfig(), OdometryNoise()
    none = LidarSetup(clean, still, ref.sensor, self_occlusion=False)
    out = {"all on": ref, "all off": none}
    for name, parts in NOISE_PARTS.items():
        out[f"{name} off"] = replace(ref, noise=replace(ref.noise, **{f: getattr(clean, f) for f in parts}))
        out[f"{name} alone"] = replace(none, noise=replace(clean, **{f: getattr(ref.noise, f) for f in parts}))
    out["odometry drift off"] = replace(ref, odometry=still)
    out["odometry drift alone"] = replace(none, odometry=ref.odometry)
    out["body blind zone off"] = replace(ref, self_occlusion=False)
    out["body blind zone alone"] = replace(none, self_occlusion=True)
    for name, kw in SETTINGS.items():
        out[name] = replace(ref, sensor=replace(ref.sensor, **kw))
    return out


COST_FIGURES = {"occupied_iou": 1, "disagreement_vs_gt": -1, "gap_open_fraction": 1}
"""The figures a cost is given in, with their sign: +1 where higher is better."""


def ablation_costs(figures: dict[str, dict]) -> dict:
    """What each factor costs (positive: it makes the grid worse) in occupied IoU, per-cell
    disagreement with ground truth and gap visibility (open fraction): ``removed``, the gain from
    switching it off in the full lidar (off against all on), and ``alone``, the loss it causes on
    its own (alone against all off); a setting's ``vs_reference`` is the loss it causes against
    the reference."""
    def loss(worse, better):
        return {k: None if figures[worse][k] is None or figures[better][k] is None
                else sign * (figures[better][k] - figures[worse][k]) for k, sign in COST_FIGURES.items()}

    out = {f: {"removed": loss("all on", f"{f} off"), "alone": loss(f"{f} alone", "all off")} for f in FACTORS}
    out.update({n: {"vs_reference": loss(n, "all on")} for n in SETTINGS})
    return out


def _episode_task(job: tuple[dict, int, dict]) -> dict:
    """One lidar source's episode: three states at the true pose, the grid the policy sees (packed),
    ground truth, poses and what the offline models take (state, goal, labels)."""
    ep = rollout_task(job)
    return {"states": ep["states3"], "grid": ep["grid_lidar"], "gt": np.unpackbits(ep["grid_gt"], axis=-1),
            **{k: ep[k] for k in ("pose", "world", "step", "state", "goal", "aux", "tau_label", "episode")}}


def channel_mask(pose: np.ndarray, meta) -> np.ndarray:
    """(80, 80) bool: the cells of the grid at ``pose`` (3,) within 0.5 m of the wall's slab and
    within the gap's width plus 0.5 m of its axis: where a policy reads the gap."""
    u, v = gap_coordinates(pose, meta)
    return (np.abs(u) <= meta.wall_thickness / 2 + 0.5) & (np.abs(v) <= meta.width / 2 + 0.5)


def _div(a, b):
    return float(a / b) if b else None


def fidelity(states: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> dict:
    """Pooled scores of three-state grids ``states`` (N, 80, 80) against ground truth ``gt``
    (N, 80, 80) over the cells of ``mask`` (N, 80, 80) or (80, 80) bool; occupied and free scores
    on observed (not unknown) cells. None where a score is undefined."""
    mask = np.broadcast_to(mask, states.shape)
    known = mask & (states != UNKNOWN)
    out = {}
    for name, pred, truth in (("occupied", states == OCCUPIED, gt == 1), ("free", states == FREE, gt == 0)):
        sc = scores(pred & known, truth & known)
        for k in ("iou", "precision", "recall"):
            v = getattr(sc, k)
            out[f"{name}_{k}"] = None if math.isnan(v) else v
    out["unknown_fraction"] = _div(int((mask & (states == UNKNOWN)).sum()), int(mask.sum()))
    out["disagreement_vs_gt"] = _div(int((mask & ((states != FREE) != (gt == 1))).sum()), int(mask.sum()))
    return out


def gap_visibility(states: np.ndarray, poses: np.ndarray, metas: list) -> dict:
    """By distance to the gap's centre: the fraction of steps on which ``read_gap`` finds the gap
    open in the grid's known-free cells, and its mean absolute width error, m (where it reads a
    finite width)."""
    dist, opened, err = [], [], []
    for s, p, m in zip(states, poses, metas):
        g = read_gap(s == FREE, p, m)
        dist.append(float(np.hypot(p[0] - m.gap_centre[0], p[1] - m.gap_centre[1])))
        opened.append(g.open)
        err.append(abs(g.width_m - m.width) if math.isfinite(g.width_m) else math.nan)
    dist, opened, err = np.array(dist), np.array(opened), np.array(err)
    out = {}
    for lo, hi in zip(GAP_BANDS_M[:-1], GAP_BANDS_M[1:]):
        k = (dist >= lo) & (dist < hi)
        e = err[k & np.isfinite(err)]
        out[f"{lo:g}-{hi:g} m"] = {"steps": int(k.sum()), "open_fraction": _div(int(opened[k].sum()), int(k.sum())),
                                   "width_error_m": float(e.mean()) if len(e) else None}
    finite = err[np.isfinite(err)]
    out["all"] = {"steps": len(dist), "open_fraction": _div(int(opened.sum()), len(dist)),
                  "width_error_m": float(finite.mean()) if len(finite) else None}
    return out


def score_sources(sources: dict[str, np.ndarray], gt: np.ndarray, poses: np.ndarray, metas: list) -> dict:
    """Every source's figures (the ``sources`` section of report.json)."""
    channel = np.stack([channel_mask(p, m) for p, m in zip(poses, metas)])
    ref = sources[REFERENCE] != FREE
    out = {}
    for name, states in sources.items():
        r = fidelity(states, gt, np.ones(states.shape[1:], bool))
        r["disagreement_vs_lidar"] = float(((states != FREE) != ref).mean())
        r["by_band"] = {f"{lo:g}-{hi:g} m": fidelity(states, gt, (_DIST >= lo) & (_DIST < hi))
                        for lo, hi in zip(BANDS_M[:-1], BANDS_M[1:])}
        r["by_region"] = {k: fidelity(states, gt, m) for k, m in REGIONS.items()}
        r["by_region"]["gap channel"] = fidelity(states, gt, channel)
        r["gap"] = gap_visibility(states, poses, metas)
        out[name] = r
    return out


def collect(worlds_name: str, worlds: list, episodes: int, max_steps: int, seed: int, backend: Backend,
            ablation: bool = True, progress=None, physics: str = "nominal", drive: str = "nominal") -> dict:
    """Roll the episodes out under every lidar variant (and, with ``ablation``, every source of
    :func:`ablation_setups`; a setup two names share is rolled out once) and draw the gt+noise
    sources along them: ``{"sources": {name: (N, 80, 80) states}, "ablation": {name: states},
    "seen": {name: (N, 80, 80) uint8 binary grid the policy gets}, "gt", "pose", "world", "step",
    "state", "goal", "aux", "tau_label", "episode"}``. ``progress(1, total)`` after each episode."""
    variants = {name: LidarSetup.of_presets(*v) for name, v in LIDAR_VARIANTS.items()}
    studied = ablation_setups(variants[REFERENCE]) if ablation else {}
    unique: list[LidarSetup] = []
    for setup in (*variants.values(), *studied.values()):
        if setup not in unique:
            unique.append(setup)
    spec = DatasetSpec(world_set=str(worlds_name), episodes=episodes, grid_sources=("gt", "lidar"), three_state=True,
                       max_steps=max_steps, seed=seed, physics=physics, drive=drive)
    rolled = []
    for setup in unique:
        eps: list = [None] * episodes
        with run_tasks(_episode_task, [(spec.to_dict(), i, setup.source_args()) for i in range(episodes)], backend,
                       init=set_worlds, init_args=(worlds,)) as results:
            for i, ep in results:
                eps[i] = ep
                if progress is not None:
                    progress(1, len(unique) * episodes)
        rolled.append(eps)
    ref = rolled[unique.index(variants[REFERENCE])]
    for setup, eps in zip(unique, rolled):  # a privileged driver: the grids never move the robot
        if any(not np.array_equal(a["pose"], b["pose"]) for a, b in zip(eps, ref)):
            raise RuntimeError(f"{setup}: its episodes took other poses than {REFERENCE}'s")

    def of(setup: LidarSetup, key: str) -> np.ndarray:
        return np.concatenate([ep[key] for ep in rolled[unique.index(setup)]])

    model, handset = default_noise_model(), HandSetCorruption()
    calibrated, hand = [], []
    for i, ep in enumerate(ref):
        rng = np.random.default_rng([seed, i, 1])
        draw = model.episode(ep["pose"][0].astype(float))
        calibrated.append(np.stack([draw.draw(g, p.astype(float), int(s), rng)
                                    for g, p, s in zip(ep["gt"], ep["pose"], ep["step"])]))
        hand.append(np.stack([handset.draw(g, p, int(s), rng) for g, p, s in zip(ep["gt"], ep["pose"], ep["step"])]))
    cat = {k: np.concatenate([ep[k] for ep in ref])
           for k in ("gt", "pose", "world", "step", "state", "goal", "aux", "tau_label", "episode")}
    sources = {name: of(setup, "states") for name, setup in variants.items()}
    sources[CALIBRATED] = np.concatenate(calibrated)
    sources[HANDSET] = np.concatenate(hand)
    sources["gt"] = cat["gt"].astype(np.uint8)  # ground truth as a source: the gap a clean-trained policy meets
    seen = {name: np.unpackbits(of(setup, "grid"), axis=-1) for name, setup in variants.items()}
    seen.update({name: (sources[name] != FREE).astype(np.uint8) for name in (CALIBRATED, HANDSET)})
    seen["gt"] = sources["gt"]
    return {"sources": sources, "ablation": {name: of(setup, "states") for name, setup in studied.items()},
            "setups": studied, "seen": seen, **cat}


def score_ablation(states: dict[str, np.ndarray], gt: np.ndarray, poses: np.ndarray, metas: list) -> dict:
    """The ablation's figures per source (:data:`ABLATION_FIGURES`) and :func:`ablation_costs`."""
    figures = {}
    for name, st in states.items():
        f = fidelity(st, gt, np.ones(st.shape[1:], bool))
        g = gap_visibility(st, poses, metas)["all"]
        figures[name] = {**{k: f[k] for k in ABLATION_FIGURES[:4]}, "gap_open_fraction": g["open_fraction"],
                         "gap_width_error_m": g["width_error_m"]}
    return {"figures": figures, "costs": ablation_costs(figures)}


class _Steps:
    """The report's steps as an evaluation set for the offline models (a ``GapDataset``'s ``arrays``)."""

    def __init__(self, grid: np.ndarray, data: dict):
        self.grid, self.data = grid, data

    def arrays(self, grid: bool = True) -> dict[str, np.ndarray]:
        out = {k: self.data[k] for k in ("state", "goal", "aux", "tau_label", "episode")}
        if grid:
            out["grid"] = self.grid[:, None].astype(np.float32)
        return out


POLICY_SOURCES = {"gt": "gt", "gt+noise": CALIBRATED, "lidar": REFERENCE}
"""The environments' grid sources a policy is rolled out on, by the report's name for each."""

POLICY_SEED = 10_000
"""``evaluate-policy --seed`` of the policies' episodes: the one their model cards use (``OnlineConfig.eval_seed``
of a seed-0 run), so a cell reproduces its card."""


def load_models(paths: list) -> list[dict]:
    """``{"path", "kind", "trained_on", "model"}`` of each checkpoint: an offline model (aux
    regressor, supervised selector; ``model`` loaded) or a PPO policy (``model`` None: its
    episodes load it). ConfigError for a file that is neither, before anything is rolled out."""
    from gapperc.learn.networks import ARCH
    from gapperc.learn.checkpoint import read_checkpoint
    from gapperc.learn.offline import selector_from
    from gapperc.learn.policies import policy_from

    out = []
    for path in map(str, paths):
        ck = read_checkpoint(path)
        train = ck.get("train", {}) if isinstance(ck, dict) else {}
        if isinstance(ck, dict) and ck.get("arch") == ARCH:
            kind = "aux_regressor" if train.get("mode") == "aux" else "selector_supervised"
            out.append({"path": path, "kind": kind, "trained_on": train.get("grid_source"),
                        "model": selector_from(ck, path)})
        else:
            kind = policy_from(ck, path)[1]["kind"]
            out.append({"path": path, "kind": kind, "trained_on": train.get("grid_source"), "model": None})
    return out


def model_table(models: list[dict], data: dict, worlds, episodes: int, backend: Backend,
                condition: Condition = Condition()) -> dict:
    """Each model of :func:`load_models` on each test grid source. An offline model is scored on the
    report's own steps, with the grid each source gives the policy (τ accuracy, width error, ...);
    a PPO policy is rolled out ``episodes`` times on each of the environments' grid sources
    (``evaluate-policy --seed`` :data:`POLICY_SEED`) under ``condition``'s physics and drive."""
    from gapperc.learn.offline import evaluate
    from gapperc.learn.policy_eval import evaluate_policy

    out = {}
    for m in models:
        if m["model"] is not None:
            test = {name: evaluate(m["model"], _Steps(g, data)) for name, g in data["seen"].items()}
        else:
            test = {}
            for env_source, name in POLICY_SOURCES.items():
                res = evaluate_policy(m["path"], worlds=worlds, grid_source=env_source, episodes=episodes,
                                      seed=POLICY_SEED, backend=backend, condition=condition)
                test[name] = {k: v for k, v in res.items()
                              if k not in ("episodes", "checkpoint", "grid_source", "kind")}
        out[m["path"]] = {"kind": m["kind"], "trained_on": m["trained_on"], "test": test}
    return out


def _heatmaps(sources: dict, gt: np.ndarray) -> str:
    """Per-cell disagreement (binary grids) with ground truth, and of each gt+noise with the lidar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref = sources[REFERENCE] != FREE
    maps = [(f"{n} vs gt", ((s != FREE) != (gt == 1)).mean(axis=0)) for n, s in sources.items() if n != "gt"]
    maps += [(f"{n} vs lidar", ((s != FREE) != ref).mean(axis=0)) for n, s in sources.items()
             if n.startswith("gt")]
    cols = 4
    rows = math.ceil(len(maps) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.3 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (title, m) in zip(axes.ravel(), maps):
        im = ax.imshow(m, vmin=0, vmax=1, cmap="magma", extent=(4, -4, -4, 4))  # x up, y left: the robot frame
        ax.set_title(title, fontsize=8)
        ax.plot([0], [0], "c+")
    fig.colorbar(im, ax=axes.ravel().tolist(), shrink=0.6, label="fraction of steps the cell disagrees")
    return png_img(fig, dpi=80)


def _fmt(v, pct=False) -> str:
    if v is None:
        return "–"
    text = f"{100 * v:.1f}" if pct else f"{v:.3f}"
    return text[1:] if text.startswith("-") and not text.strip("-0.") else text  # no "-0.000"


def report_html(report: dict, sources: dict, gt: np.ndarray) -> str:
    """The self-contained page."""
    s = report["sources"]
    keys = ("occupied_iou", "occupied_precision", "occupied_recall", "free_iou", "unknown_fraction",
            "disagreement_vs_gt", "disagreement_vs_lidar")
    main = html_table(["source", *keys], [[n, *(_fmt(r[k]) for k in keys)] for n, r in s.items()])
    bands = list(next(iter(s.values()))["by_band"])
    regions = list(next(iter(s.values()))["by_region"])
    band = html_table(["source", *[f"occ IoU {b}" for b in bands]],
                  [[n, *(_fmt(r["by_band"][b]["occupied_iou"]) for b in bands)] for n, r in s.items()])
    unk = html_table(["source", *[f"unknown {b}" for b in bands]],
                 [[n, *(_fmt(r["by_band"][b]["unknown_fraction"]) for b in bands)] for n, r in s.items()])
    region = html_table(["source", *[f"{g}: occ IoU / disagreement" for g in regions]],
                    [[n, *(f"{_fmt(r['by_region'][g]['occupied_iou'])} / "
                           f"{_fmt(r['by_region'][g]['disagreement_vs_gt'])}" for g in regions)] for n, r in s.items()])
    gaps = list(next(iter(s.values()))["gap"])
    gap = html_table(["source", *[f"{g}: open % / width err m" for g in gaps]],
                 [[n, *(f"{_fmt(r['gap'][g]['open_fraction'], True)} / {_fmt(r['gap'][g]['width_error_m'])}"
                        for g in gaps)] for n, r in s.items()])
    m = report["meta"]
    goal = report["goal"]
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>gapperc noise report</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}}table{{border-collapse:collapse;margin:1em 0}}
td,th{{border:1px solid #ccc;padding:3px 7px;font-size:13px}}th{{background:#eee}}</style></head><body>
<h1>The perception gap</h1>
<p>{m['episodes']} scripted episodes ({m['steps']} steps) on the {html.escape(str(m['worlds']))} doorways;
every source scored against ground truth at the true pose, pooled over all steps. Lidar presets: noise and
odometry. Binary grids: unknown counts as not free, as the policies see it.</p>
<p><b>Calibrated gt+noise against the lidar:</b> per-cell disagreement {_fmt(goal['calibrated_vs_lidar'])},
against {_fmt(goal['gt_vs_lidar'])} for plain ground truth (ratio {_fmt(goal['ratio'])}; the goal is at most
0.5).</p>
<h2>Grid fidelity</h2>{main}
<h2>By distance band</h2>{band}{unk}
<h2>By region</h2>{region}
<h2>The gap as the policy sees it</h2><p>read_gap on the known-free cells, by distance to the gap's centre.</p>{gap}
<h2>Per-cell disagreement</h2><p>Robot frame: ahead is up, left is left; the cross is the robot's centre.</p>
{_heatmaps(sources, gt)}
<h2>Ablation by source</h2>{ablation_panel(report["ablation"])}
<h2>What it costs the models</h2>{models_panel(report["models"])}
<h2>Real recording</h2>{real_panel(report["real"])}
</body></html>"""


def ablation_panel(ablation: dict | None) -> str:
    """Each ablation source's figures, and what each factor costs."""
    if ablation is None:
        return "<p>Not run (<code>--no-ablation</code>).</p>"
    fig = ablation["figures"]
    table = html_table(["lidar source", *ABLATION_FIGURES],
                       [[n, *(_fmt(r[k]) for k in ABLATION_FIGURES)] for n, r in fig.items()])
    rows = []
    for name, c in ablation["costs"].items():
        cells = [c.get("removed"), c.get("alone"), c.get("vs_reference")]
        rows.append([name, *(" / ".join(_fmt(x[k], k == "gap_open_fraction") for k in COST_FIGURES) if x else "–"
                             for x in cells)])
    costs = html_table(["factor (occupied IoU / disagreement / gap open, pts)", "removed from the full lidar: gain",
                        "alone on a clean lidar: loss", "setting against the reference: loss"], rows)
    return ("<p>The reference lidar (<code>all on</code>) with each noise source switched off, and a clean "
            "lidar (<code>all off</code>: no range noise, jitter, mixed pixels, dropout or drift, and beams that "
            "pass through the robot's body) with each switched on alone; the gimbal's phase and the return mode "
            "changed one at a time. A positive cost means the factor makes the grid worse: a lower occupied IoU "
            "against ground truth, more cells that disagree with it (unknown counts as not free), or fewer steps on "
            "which the gap reads open.</p>" + costs + table)


def models_panel(models: dict) -> str:
    """One row per checkpoint, one column per test grid source: τ accuracy and width error for the
    supervised selectors, width and marker distance error for the aux regressors (whose τ head is
    not trained), success for the policies."""
    if not models:
        return "<p>No checkpoints given: <code>--models policies/…</code> fills this table.</p>"
    names = list(dict.fromkeys(n for m in models.values() for n in m["test"]))

    def cell(r, kind):
        if r is None:
            return "–"
        if "success_rate" in r:
            return f"success {_fmt(r['success_rate'], True)} %"
        if kind == "aux_regressor":
            return f"w {r['width_error_cm']:.1f} cm, marker {r['marker_distance_error_m']:.2f} m"
        return f"τ {_fmt(r['tau_accuracy'])}, w {r['width_error_cm']:.1f} cm"

    rows = [[Path(p).stem, m["kind"], m["trained_on"] or "–",
             *(cell(m["test"].get(n), m["kind"]) for n in names)]
            for p, m in models.items()]
    return ("<p>A model trained on one grid source (row) and tested on another (column). Offline models are scored "
            "on this report's steps with the grid each source gives the policy; policies are rolled out in the "
            "environments (deterministic actions).</p>" + html_table(["model", "kind", "trained on", *names], rows))


def real_panel(real: dict | None) -> str:
    """The real-recording panel: the twin's simulation against the recording, before and after the fit."""
    if real is None:
        return "<p>No recording given: <code>gapperc noise-report --real BAG</code> fills this panel.</p>"
    import matplotlib.pyplot as plt

    keys = ("return_rate_error_pts", "range_sigma_real_m", "range_sigma_sim_m", "residual_sigma_real_m",
            "residual_sigma_sim_m", "chamfer_real_real_m", "chamfer_sim_real_m", "second_return_fraction_real",
            "second_return_fraction_sim",
            "intensity_quantile_error", "grid_occupied_iou", "grid_free_iou")
    table = html_table(["figure", "before the fit", "after the fit"],
                       [[k, _fmt(real[k]["before"]), _fmt(real[k]["after"])] for k in keys])
    goals = html_table(["goal (after the fit)", "met"], [[k, "yes" if v else "no"] for k, v in real["goals"].items()])
    noise = real["fitted"]["noise"]
    unc = real["fitted"]["uncertainty"]
    fit = html_table(["parameter", "fitted", "standard error"],
                     [[k, json.dumps(v), json.dumps(unc.get(k))] for k, v in sorted(noise.items())])
    fig, ax = plt.subplots(1, 3, figsize=(15, 3.6))
    rings = np.arange(len(real["real"]["return_fraction_by_ring"]))
    ax[0].plot(rings, real["real"]["return_fraction_by_ring"], "k-o", label="real")
    for name, style in (("before", "C0--"), ("after", "C1-")):
        ax[0].plot(rings, real[name]["sim"]["return_fraction_by_ring"], style, label=f"sim {name}")
    ax[0].set(xlabel="ring", ylabel="return fraction", title="returns per ring")
    q = np.arange(1, 100)
    ax[1].plot(q, real["real"]["intensity_percentiles"], "k-", label="real")
    for name, style in (("before", "C0--"), ("after", "C1-")):
        ax[1].plot(q, real[name]["sim"]["intensity_percentiles"], style, label=f"sim {name}")
    ax[1].set(xlabel="percentile", ylabel="intensity", title="intensity distribution")
    bands = [f"{a:g}-{b:g}" for a, b in zip(RANGE_BANDS_M[:-1], RANGE_BANDS_M[1:])]
    x = np.arange(len(bands))
    ax[2].bar(x - 0.27, real["real"]["points_by_range_band"], 0.27, color="k", label="real")
    for i, name in enumerate(("before", "after")):
        ax[2].bar(x + 0.27 * i, real[name]["sim"]["points_by_range_band"], 0.27, label=f"sim {name}")
    ax[2].set_xticks(x, bands)
    ax[2].set(xlabel="range band, m", ylabel="points per revolution", title="point density")
    for a in ax:
        a.legend(fontsize=8)
    fig.tight_layout()
    return (f"<p>{html.escape(real['bag'])}: {real['lidar_model']}, {real['return_mode']} returns, "
            f"{real['rpm']:.0f} RPM, {real['revolutions']} revolutions, {'static' if real['static'] else 'moving'}; "
            f"twin of {real['twin_faces']} faces. The same sensor fired from the same place in the twin, paired "
            "with the real beams by ring and azimuth. Range σ is revolution against revolution (the sensor's own "
            "noise); the residual is to the twin's surface, which was built from the same returns and so "
            "absorbs any per-laser bias.</p>"
            f"{table}{goals}<h3>Fitted preset ({html.escape(real['preset_name'])})</h3>{fit}{png_img(fig)}")


def run_noise_report(worlds_name: str, out: str | Path, *, episodes: int | None = None, max_steps: int = 150,
                     seed: int = 3, backend: Backend | None = None, real=None, models=(), ablation: bool = True,
                     overwrite: bool = False, progress=None, condition: Condition = Condition()) -> Path:
    """Roll out, score and write ``out/`` (report.html, report.json, episodes.npz). With ``real`` (a
    recording's bag paths) the recording's twin and the fitted preset are compared and written too
    (``out/twin/``, ``out/real-MODEL.json``, e.g. ``real-vlp16.json``); ``models`` (checkpoints) fill the model table;
    ``ablation`` rolls out each noise source alone and each one off. ``condition``'s physics and
    drive move the robot in every episode and every model's rollouts (its lidar noise and
    odometry are the report's own variants; its start, the episodes')."""
    from gapperc.files import atomic_output, claim_output, write_json, write_text
    from gapperc.world import world_set

    if condition != Condition(physics=condition.physics, drive=condition.drive):
        raise ConfigError("noise-report rolls out every lidar noise and odometry preset itself and starts where "
                          "its episodes do: give it --physics and --drive only")
    real = [Path(p) for p in real] if real else None
    out = claim_output(out, inputs=[*(real or ()), *models, worlds_name], overwrite=overwrite, folder=True,
                       what="report folder")
    if max_steps < 1 or (episodes is not None and episodes < 1):
        raise ConfigError("episodes and max steps must be >= 1")
    loaded = load_models(list(models))
    real_section = twin = None
    if real:
        from gapperc.evaluate.sim_to_real import real_comparison

        real_section, _, twin = real_comparison(real)
    worlds = world_set(worlds_name)
    episodes = episodes or len(worlds)
    backend = backend or Backend()
    data = collect(worlds_name, worlds, episodes, max_steps, seed, backend, ablation=ablation, progress=progress,
                   physics=condition.physics, drive=condition.drive)
    metas = [worlds[int(w)].meta for w in data["world"]]
    sources, gt, poses = data["sources"], data["gt"], data["pose"].astype(float)
    scored = score_sources(sources, gt, poses, metas)
    plain = scored["gt"]["disagreement_vs_lidar"]
    cal = scored[CALIBRATED]["disagreement_vs_lidar"]
    seeds = [episode_seed(DatasetSpec(seed=seed), i) for i in range(episodes)]
    report = {"meta": {"worlds": worlds_name, "episodes": episodes, "steps": int(len(gt)), "max_steps": max_steps,
                       "seed": seed, "episode_seeds": seeds, "policy_seed": POLICY_SEED,
                       "lidar_variants": {k: {"noise": v[0], "odometry": v[1]} for k, v in LIDAR_VARIANTS.items()},
                       "noise_model": default_noise_model().source, "condition": condition.record()},
              "goal": {"gt_vs_lidar": plain, "calibrated_vs_lidar": cal, "ratio": _div(cal, plain)},
              "sources": scored,
              "ablation": ({**score_ablation(data["ablation"], gt, poses, metas),
                            "setups": {k: asdict(v) for k, v in data["setups"].items()}} if ablation else None),
              "models": model_table(loaded, data, worlds, episodes, backend, condition),
              "real": real_section}
    with atomic_output(out, folder=True) as tmp:
        write_json(tmp / "report.json", report)
        if real_section is not None:
            from gapperc.world.io import save_world

            write_json(tmp / f"{real_section['preset_name']}.json", real_section["fitted"])
            (tmp / "twin").mkdir()
            save_world(twin, tmp / "twin")
        write_text(tmp / "report.html", report_html(report, sources, gt))
        names, studied = list(sources), list(data["ablation"])
        with open(tmp / "episodes.npz", "wb") as f:
            np.savez_compressed(f, names=np.array(names), states=np.stack([sources[n] for n in names]), gt=gt,
                                ablation_names=np.array(studied, dtype=str),
                                ablation_states=np.stack([data["ablation"][n] for n in studied])
                                if studied else np.zeros((0, *gt.shape), np.uint8),
                                pose=data["pose"], world=data["world"], step=data["step"])
    return out

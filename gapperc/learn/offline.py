"""Offline (supervised) training: the auxiliary regressor alone (``aux``) and the paper's
supervised selector baseline (``selector``: τ label with MSE, plus the auxiliary loss).

Angles are learned as wrapped errors: the loss of an angle term is wrap(pred - label)^2, so
-179° against 179° costs 2°, not 358°. Evaluation reports, per grid source, the width error in
cm, the marker distance error in m and the angle error in degrees (mean absolute), the τ accuracy,
and how many steps early (negative) or late the prediction switches to the gap behaviour and back.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from gapperc.config import check_fields
from gapperc.dataset.torch_dataset import GRID_FIELDS
from gapperc.errors import ConfigError
from gapperc.files import atomic_output, write_json, write_text
from gapperc.grid import AUX_ANGLES, AUX_DISTANCES, AUX_WIDTH, wrap_angle
from gapperc.learn.checkpoint import build_net, load_weights, read_checkpoint
from gapperc.learn.networks import ARCH, SelectorNet


MODES = ("aux", "selector")


@dataclass(frozen=True)
class TrainConfig:
    """One offline training run of :class:`SelectorNet`; every default here."""

    mode: str = "aux"
    """``aux`` (the regressor alone) or ``selector`` (τ with MSE plus the auxiliary loss)."""
    grid_source: str = "gt"
    """Training grids: gt, lidar or gt+noise."""
    epochs: int = 8
    """Passes over the training set."""
    batch: int = 128
    """Samples per gradient step."""
    lr: float = 1e-3
    """Adam's learning rate."""
    aux_weight: float = 1.0
    """Weight of the auxiliary MSE next to τ's in ``selector`` mode."""
    seed: int = 0
    """Seed of the weights' initialisation and of the batch order."""

    def __post_init__(self):
        check_fields(self)
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.grid_source not in GRID_FIELDS:
            raise ConfigError(f"grid_source must be one of {', '.join(GRID_FIELDS)}, got {self.grid_source!r}")
        if self.epochs < 1 or self.batch < 1 or not self.lr > 0 or self.aux_weight < 0 or self.seed < 0:
            raise ConfigError("need epochs >= 1, batch >= 1, lr > 0, aux_weight >= 0 and seed >= 0")


def aux_loss(pred: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    err = pred - label
    err[:, AUX_ANGLES] = wrap_angle(err[:, AUX_ANGLES])
    return (err**2).mean()


def _tensors(ds):
    a = ds.arrays()
    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in a.items()}


def train(train_ds, cfg: TrainConfig, *, progress=None):
    """Train a SelectorNet; returns the model and the per-epoch training losses."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    data = _tensors(train_ds)
    model = SelectorNet()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    n = len(data["aux"])
    losses = []
    for epoch in range(cfg.epochs):
        order = torch.from_numpy(rng.permutation(n))
        total = 0.0
        for s in range(0, n, cfg.batch):
            idx = order[s:s + cfg.batch]
            tau, aux = model(data["grid"][idx], data["state"][idx], data["goal"][idx])
            loss = aux_loss(aux, data["aux"][idx])
            if cfg.mode == "selector":
                loss = ((tau - data["tau_label"][idx]) ** 2).mean() + cfg.aux_weight * loss
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        losses.append(total / n)
        if progress is not None:
            progress(epoch, losses[-1])
    return model, losses


@torch.no_grad()
def predict(model, ds, batch: int = 512):
    data = _tensors(ds)
    taus, auxs = [], []
    for s in range(0, len(data["aux"]), batch):
        t, a = model(data["grid"][s:s + batch], data["state"][s:s + batch], data["goal"][s:s + batch])
        taus.append(t)
        auxs.append(a)
    return torch.cat(taus).numpy(), torch.cat(auxs).numpy(), data


def _switch_offsets(pred_on: np.ndarray, label_on: np.ndarray, episode: np.ndarray) -> dict:
    """Per episode, predicted minus labelled step of the switch to the gap behaviour and back."""
    on, off = [], []
    for e in np.unique(episode):
        m = episode == e
        p, lab = pred_on[m], label_on[m]
        if lab.any() and p.any():
            on.append(int(np.argmax(p)) - int(np.argmax(lab)))
            last_p, last_l = len(p) - 1 - int(np.argmax(p[::-1])), len(lab) - 1 - int(np.argmax(lab[::-1]))
            off.append(last_p - last_l)
    return {"switch_on_steps_mean": float(np.mean(on)) if on else None,
            "switch_on_steps_abs_mean": float(np.mean(np.abs(on))) if on else None,
            "switch_off_steps_mean": float(np.mean(off)) if off else None,
            "episodes_with_switch": len(on)}


def evaluate(model, ds) -> dict:
    """Per-term errors and τ metrics of ``model`` on ``ds`` (one grid source)."""
    tau, aux, data = predict(model, ds)
    lab = data["aux"].numpy()
    err = aux - lab
    err[:, AUX_ANGLES] = wrap_angle(err[:, AUX_ANGLES])
    mean_pred = lab.mean(0)
    base = lab - mean_pred
    base[:, AUX_ANGLES] = wrap_angle(base[:, AUX_ANGLES])
    label = data["tau_label"].numpy()
    out = {
        "samples": int(len(lab)),
        "width_error_cm": float(np.abs(err[:, AUX_WIDTH]).mean() * 100),
        "marker_distance_error_m": float(np.abs(err[:, AUX_DISTANCES]).mean()),
        "marker_angle_error_deg": float(np.degrees(np.abs(err[:, AUX_ANGLES])).mean()),
        "aux_mse": float((err**2).mean()),
        "aux_mse_predicting_train_mean": float((base**2).mean()),
        "tau_accuracy": float(((tau > 0.5) == (label > 0.5)).mean()),
        "tau_mse": float(((tau - label) ** 2).mean()),
    }
    out.update(_switch_offsets(tau > 0.5, label > 0.5, ds.arrays(grid=False)["episode"]))
    return out


def checkpoint_paths(out: str | Path) -> tuple[Path, Path, Path]:
    """The three files :func:`save_checkpoint` writes for the stem ``out``: weights, metrics, card."""
    out = Path(out)
    return out.with_suffix(".pt"), out.with_suffix(".metrics.json"), out.with_suffix(".md")


def save_checkpoint(model, out: str | Path, *, cfg: TrainConfig, metrics: dict, data: dict, command: str) -> Path:
    """``OUT.pt`` (architecture tag, config, weights), ``OUT.metrics.json`` and ``OUT.md``, each
    written whole through a temporary name."""
    out = Path(out)
    pt, js, md = checkpoint_paths(out)
    with atomic_output(pt) as tmp:
        torch.save({"arch": ARCH, "net": model.config, "train": asdict(cfg), "state_dict": model.state_dict()}, tmp)
    write_json(js, metrics)
    n_par = sum(p.numel() for p in model.parameters())
    wall = metrics.get("train_wall_s")
    took = [f"Trained in {wall:.0f} s ({cfg.epochs} epochs over {data.get('train_samples', '?')} samples) on "
            f"{torch.get_num_threads()} CPU thread(s). The datasets are `gapperc build-dataset` of the specs below "
            "(`datasets/*.toml`); rerunning the command on them reproduces the figures.", ""] if wall else []
    lines = [f"# {out.name}", "", f"Made by: `{command}`", "", *took, "## Architecture", "",
             SelectorNet.__doc__.strip(), "", f"{n_par:,} parameters.", "", "## Data", "", json.dumps(data, indent=1),
             "", "## Training config", "", json.dumps(asdict(cfg), indent=1), "", "## Metrics (test worlds)", ""]
    for src, m in metrics["test"].items():
        lines.append(f"- {src} grids: width {m['width_error_cm']:.2f} cm, "
                     f"marker distance {m['marker_distance_error_m']:.3f} m, "
                     f"angle {m['marker_angle_error_deg']:.1f}°, τ accuracy {m['tau_accuracy']:.3f}, "
                     f"aux MSE {m['aux_mse']:.4f} (train-mean predictor {m['aux_mse_predicting_train_mean']:.4f})")
    write_text(md, "\n".join(lines) + "\n")
    return pt


def selector_from(ck, path: str | Path) -> SelectorNet:
    """The :class:`SelectorNet` (eval mode) of checkpoint ``ck`` read from ``path``."""
    if not isinstance(ck, dict) or ck.get("arch") != ARCH:
        arch = ck.get("arch") if isinstance(ck, dict) else "?"
        raise ConfigError(f"{path}: a checkpoint of another architecture ({arch}), expected {ARCH}")
    return load_weights(build_net(SelectorNet, ck.get("net"), path), ck.get("state_dict"), path).eval()


def load_checkpoint(path: str | Path) -> SelectorNet:
    return selector_from(read_checkpoint(path), path)


def train_supervised(cfg: TrainConfig, data: str | Path, test_data: str | Path, out: str | Path, *,
                     command: str = "", overwrite: bool = False, progress=None) -> tuple[Path, dict]:
    """``train aux`` and ``train selector --supervised``: claim ``OUT.pt``, ``.md`` and
    ``.metrics.json`` first, train on the dataset ``data`` (``progress(epoch, loss)`` after each
    epoch), measure on ``test_data``'s gt and lidar grids and write the checkpoint with its card.
    Returns the checkpoint and the test metrics per grid source."""
    import time

    from gapperc.dataset.torch_dataset import GapDataset
    from gapperc.files import claim_output

    for path in checkpoint_paths(out):
        claim_output(path, inputs=[data, test_data], overwrite=overwrite, what="checkpoint")
    ds = GapDataset(data, cfg.grid_source)
    test_ds = GapDataset(test_data, "gt")  # a bad test folder is refused before training
    t0 = time.monotonic()
    model, losses = train(ds, cfg, progress=progress)
    wall_s = time.monotonic() - t0
    test = {src: evaluate(model, GapDataset(test_data, src)) for src in ("gt", "lidar")}
    metrics = {"train_losses": losses, "train_wall_s": round(wall_s, 1), "train": evaluate(model, ds), "test": test}
    specs = {"train_spec": ds.manifest["spec"], "test_spec": test_ds.manifest["spec"]}
    path = save_checkpoint(model, out, cfg=cfg, metrics=metrics, command=command,
                           data={"train": str(data), "test": str(test_data), "train_samples": len(ds), **specs})
    return path, test

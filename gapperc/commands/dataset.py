"""``build-dataset`` and ``fit-noise``: datasets of paired grids and labels, and the gt+noise model
fitted from one."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from gapperc.commands.common import Parallel
from gapperc.console import bar, say


@dataclass(frozen=True, kw_only=True)
class BuildDataset(Parallel):
    spec: Path = field(metadata={"argument": True})
    """Dataset spec (TOML, see datasets/)."""
    out: Path
    """Output folder; a killed build resumes when rerun with the same spec."""
    noise_model: Optional[str] = None
    """The gt+noise grids' corruption: default (the fitted model shipped with gapperc), handset, or a `gapperc
    fit-noise` model file [default: the spec's noise_model]."""


def build_dataset(a: BuildDataset) -> None:
    """Roll out a spec's episodes and write the dataset (zarr arrays, manifest)."""
    import dataclasses
    import time

    from gapperc.dataset import build_dataset as run
    from gapperc.dataset import load_spec

    s = load_spec(a.spec)
    if a.noise_model is not None:
        s = dataclasses.replace(s, noise_model=a.noise_model)
    t0, samples = time.perf_counter(), [0]
    with bar(total=s.episodes, desc="episodes", unit="ep") as b:
        def progress(k, n):
            samples[0] += n
            b.update(k)
            b.set_postfix(samples_per_s=f"{samples[0] / max(time.perf_counter() - t0, 1e-9):.0f}")

        m = run(s, a.out, backend=a.backend, progress=progress)
    say(f"{m.episodes} episodes, {m.samples} samples -> {a.out}")


@dataclass(frozen=True, kw_only=True)
class FitNoise:
    dataset: Path = field(metadata={"argument": True})
    """A dataset built with lidar grids (three_state = true also fits which not-free cells are unknown)."""
    out: Path
    """The model, JSON (for --noise-model)."""
    overwrite: bool = False
    """Replace an existing model file."""


def fit_noise(a: FitNoise) -> None:
    """Fit the calibrated gt+noise model from a dataset's paired GT and lidar grids."""
    from gapperc.dataset.noise_fit import fit_dataset_noise
    from gapperc.files import claim_output, write_json

    claim_output(a.out, inputs=[a.dataset], overwrite=a.overwrite)
    model = fit_dataset_noise(a.dataset)
    write_json(a.out, model.to_json(), indent=None)
    src = model.source
    say(f"fitted on {src['samples']} grids of {src['episodes']} episodes: blind radius {model.reach_inner_m:g} m, "
        f"expected per-cell disagreement with the lidar {src['expected_disagreement']:.3f} -> {a.out}")

"""``gapperc fit-noise``: the calibrated ``gt+noise`` model fitted from a dataset's paired GT and
lidar grids (:mod:`gapperc.sim.noise_model` holds the model and the fit)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from gapperc.dataset.torch_dataset import GapDataset
from gapperc.errors import ConfigError
from gapperc.sim.noise_model import NoiseModel, fit_noise_model


def fit_dataset_noise(path: str | Path) -> NoiseModel:
    """Fit the noise model from the dataset at ``path`` (built with lidar grids; with
    ``three_state`` the unknown / occupied split is fitted too, else every not-free draw is
    occupied). Episodes are read one at a time."""
    path = Path(path)
    data = GapDataset(path, "lidar")
    root, spec = data.root, data.manifest["spec"]
    lengths = data.manifest.get("episode_lengths")
    if not isinstance(lengths, list) or sum(lengths) != data.n:
        raise ConfigError(f"{path}/manifest.json: its episode_lengths do not add up to its {data.n} samples")
    starts = np.concatenate([[0], np.cumsum(lengths)]).astype(int)
    three = bool(spec.get("three_state"))
    try:
        steps, poses = np.asarray(root["step"]), np.asarray(root["pose"])
    except Exception as err:  # zarr raises many types for a damaged store
        raise ConfigError(f"{path}/data.zarr: unreadable ({type(err).__name__}: {err})") from err

    def episodes():
        for a, b in zip(starts[:-1], starts[1:]):
            gt = np.unpackbits(np.asarray(root["grid_gt"][a:b]), axis=-1)
            lidar = np.unpackbits(np.asarray(root["grid_lidar"][a:b]), axis=-1)
            yield gt, lidar, steps[a:b], poses[a:b], np.asarray(root["states3"][a:b]) if three else None

    source = {"dataset": path.name, "world_set": spec.get("world_set"), "noise": spec.get("noise"),
              "odometry": spec.get("odometry"), "episodes": len(lengths), "samples": data.n,
              "sha256_grid_lidar": data.manifest.get("sha256", {}).get("grid_lidar")}
    return fit_noise_model(episodes, source)

"""A torch ``Dataset`` over a built dataset, read lazily from its zarr arrays."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from gapperc.errors import ConfigError

GRID_FIELDS = {"gt": "grid_gt", "lidar": "grid_lidar", "gt+noise": "grid_noise"}


class GapDataset(Dataset):
    """Samples ``{"grid": (1, 80, 80) float32, "state": (5, 7), "goal": (2,), "aux": (5,),
    "tau_label": ()}`` with the grid from ``grid_source`` (gt, lidar or gt+noise)."""

    def __init__(self, path: str | Path, grid_source: str = "gt"):
        import zarr

        from gapperc.files import note_input

        path = Path(path)
        note_input(path)
        if not (path / "manifest.json").is_file() or not (path / "data.zarr").is_dir():
            raise ConfigError(f"{path}: not a finished gapperc dataset (no manifest.json and data.zarr)")
        try:
            self.manifest = json.loads((path / "manifest.json").read_text())
            self.manifest["spec"]["grid_sources"]
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as err:
            raise ConfigError(f"{path}/manifest.json: unreadable ({type(err).__name__}: {err})") from err
        if grid_source not in GRID_FIELDS:
            raise ConfigError(f"grid source must be one of {', '.join(GRID_FIELDS)}")
        if grid_source != "gt" and grid_source not in self.manifest["spec"]["grid_sources"]:
            raise ConfigError(f"{path}: built without {grid_source} grids")
        try:
            self.root = zarr.open_group(path / "data.zarr", mode="r")
            self.grid = self.root[GRID_FIELDS[grid_source]]
            self.n = int(self.manifest["samples"])
            self._small = {k: np.asarray(self.root[k])
                           for k in ("state", "goal", "aux", "tau_label", "episode", "world", "step")}
        except Exception as err:  # zarr raises many types for a damaged store
            raise ConfigError(f"{path}/data.zarr: unreadable ({type(err).__name__}: {err})") from err
        if any(len(v) != self.n for v in self._small.values()) or self.grid.shape[0] != self.n:
            raise ConfigError(f"{path}: data.zarr does not hold the {self.n} samples its manifest lists")

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i):
        g = np.unpackbits(np.asarray(self.grid[i]), axis=-1)[None].astype(np.float32)
        return {"grid": torch.from_numpy(g), "state": torch.from_numpy(self._small["state"][i]),
                "goal": torch.from_numpy(self._small["goal"][i]), "aux": torch.from_numpy(self._small["aux"][i]),
                "tau_label": torch.tensor(self._small["tau_label"][i])}

    def arrays(self, grid: bool = True) -> dict[str, np.ndarray]:
        """Everything at once (for small datasets and evaluation): grids unpacked to (N, 1, 80, 80)."""
        out = dict(self._small)
        if grid:
            out["grid"] = np.unpackbits(np.asarray(self.grid[:]), axis=-1)[:, None].astype(np.float32)
        return out

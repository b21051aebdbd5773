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

        path = Path(path)
        if not (path / "manifest.json").is_file():
            raise ConfigError(f"{path}: not a finished gapperc dataset (no manifest.json)")
        self.manifest = json.loads((path / "manifest.json").read_text())
        if grid_source not in GRID_FIELDS:
            raise ConfigError(f"grid source must be one of {', '.join(GRID_FIELDS)}")
        if grid_source != "gt" and grid_source not in self.manifest["spec"]["grid_sources"]:
            raise ConfigError(f"{path}: built without {grid_source} grids")
        self.root = zarr.open_group(path / "data.zarr", mode="r")
        self.grid = self.root[GRID_FIELDS[grid_source]]
        self.n = self.manifest["samples"]
        self._small = {k: np.asarray(self.root[k]) for k in ("state", "goal", "aux", "tau_label", "episode", "world", "step")}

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

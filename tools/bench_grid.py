"""Ground-truth crops per second for a batch of poses, next to a naive per-pose reference.

    .venv/bin/python tools/bench_grid.py [--poses 20000]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from gapperc.perception.crop import cell_centres
from gapperc.perception.ground_truth import ground_truth_grids, world_raster
from gapperc.world import make_world_set


def naive(raster, poses):
    """One pose at a time: every cell centre to world, floor to a raster index, read or fill."""
    out = np.empty((len(poses), 80, 80), np.uint8)
    nx, ny = raster.values.shape
    for k, p in enumerate(poses):
        ij = np.floor((cell_centres(p) - raster.origin) / raster.res).astype(int)
        ok = (ij[..., 0] >= 0) & (ij[..., 0] < nx) & (ij[..., 1] >= 0) & (ij[..., 1] < ny)
        g = np.ones((80, 80), np.uint8)
        g[ok] = raster.values[ij[ok][:, 0], ij[ok][:, 1]]
        out[k] = g
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", type=int, default=20000)
    args = ap.parse_args()
    world = make_world_set("smoke")[1]
    raster = world_raster(world)
    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(-8, 6, args.poses), rng.uniform(-5, 5, args.poses),
                             rng.uniform(-np.pi, np.pi, args.poses)])
    ground_truth_grids(world, poses[:100])
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        fast = ground_truth_grids(world, poses)
        best = min(best, time.perf_counter() - t)
    n_ref = min(2000, args.poses)
    t = time.perf_counter()
    ref = naive(raster, poses[:n_ref])
    t_ref = time.perf_counter() - t
    mismatch = float(np.mean(ref != fast[:n_ref]))
    rate, rate_ref = args.poses / best, n_ref / t_ref
    print(f"batched: {rate:,.0f} crops/s   naive per-pose: {rate_ref:,.0f} crops/s   ratio {rate / rate_ref:.1f}x   "
          f"cells differing {mismatch:.2e}")
    print(json.dumps({"bench": "grid", "crops_per_s": round(rate), "naive_crops_per_s": round(rate_ref),
                      "ratio_vs_naive": round(rate / rate_ref, 2), "poses": args.poses,
                      "cells_differing_float32_vs_float64": mismatch}))


if __name__ == "__main__":
    main()

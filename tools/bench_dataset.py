"""Samples written per second by build-dataset, with GT grids only and with lidar grids, with 1
and 2 workers (the GT-only single-worker build is the baseline of the ratios).

    .venv/bin/python tools/bench_dataset.py [--episodes 4] [--steps 80]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from gapperc.dataset import DatasetSpec, build_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--steps", type=int, default=80)
    args = ap.parse_args()
    out = {"bench": "dataset"}
    for sources in (("gt",), ("gt", "lidar")):
        for workers in (1, 2):
            spec = DatasetSpec(world_set="smoke", episodes=args.episodes, grid_sources=sources, max_steps=args.steps)
            with tempfile.TemporaryDirectory() as d:
                t = time.perf_counter()
                m = build_dataset(spec, Path(d) / "ds", workers=workers)
                dt = time.perf_counter() - t
            key = f"{'lidar' if 'lidar' in sources else 'gt'}_w{workers}_samples_per_s"
            out[key] = round(m.samples / dt, 1)
            print(f"{key:28s} {m.samples / dt:8.1f}  ({m.samples} samples in {dt:.1f} s)")
    out["ratio_lidar_vs_gt_w1"] = round(out["lidar_w1_samples_per_s"] / out["gt_w1_samples_per_s"], 3)
    out["speedup_2_workers_lidar"] = round(out["lidar_w2_samples_per_s"] / out["lidar_w1_samples_per_s"], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()

"""Samples written per second by build-dataset, with GT grids only and with lidar grids, with 1
and 2 workers (the GT-only single-worker build is the baseline of the ratios); then the lidar build
of ``--ray-episodes`` episodes on the local process pool against the same build on a local Ray
cluster of as many CPUs (``--backend ray``; cluster start timed apart, as a user's cluster is up
before a build; ``cold``: the build that starts the Ray workers, ``warm``: the next one).

    .venv/bin/python tools/bench_dataset.py [--episodes 4] [--steps 80] [--ray-episodes 16] [--no-ray]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from gapperc.dataset import DatasetSpec, build_dataset
from gapperc.parallel import Backend


def timed_build(spec: DatasetSpec, backend: Backend) -> float:
    """Samples per second of one build of ``spec`` into a fresh folder."""
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        m = build_dataset(spec, Path(d) / "ds", backend=backend)
        return m.samples / (time.perf_counter() - t)


def bench_ray(episodes: int, steps: int, workers: int = 2) -> dict:
    import ray

    spec = DatasetSpec(world_set="smoke", episodes=episodes, grid_sources=("gt", "lidar"), max_steps=steps, seed=1)
    pool = timed_build(spec, Backend("local", workers))
    out = {"ray_episodes": episodes, "pool_w2_lidar_samples_per_s": round(pool, 1)}
    t = time.perf_counter()
    ray.init(address="local", num_cpus=workers, include_dashboard=False, logging_level="WARNING")
    out["ray_start_s"] = round(time.perf_counter() - t, 2)
    try:
        out["ray_w2_cold_samples_per_s"] = round(timed_build(spec, Backend("ray", workers)), 1)
        out["ray_w2_warm_samples_per_s"] = round(timed_build(spec, Backend("ray", workers)), 1)
    finally:
        ray.shutdown()
    for k in ("cold", "warm"):
        out[f"ratio_ray_{k}_vs_pool"] = round(out[f"ray_w2_{k}_samples_per_s"] / out["pool_w2_lidar_samples_per_s"], 3)
    print(f"lidar, {episodes} episodes: pool {out['pool_w2_lidar_samples_per_s']} samples/s, Ray "
          f"{out['ray_w2_cold_samples_per_s']} (cold) / {out['ray_w2_warm_samples_per_s']} (warm), Ray start "
          f"{out['ray_start_s']} s")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--ray-episodes", type=int, default=16)
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray comparison (Ray not installed)")
    args = ap.parse_args()
    out = {"bench": "dataset"}
    for sources in (("gt",), ("gt", "lidar")):
        for workers in (1, 2):
            spec = DatasetSpec(world_set="smoke", episodes=args.episodes, grid_sources=sources, max_steps=args.steps)
            key = f"{'lidar' if 'lidar' in sources else 'gt'}_w{workers}_samples_per_s"
            out[key] = round(timed_build(spec, Backend("local", workers)), 1)
            print(f"{key:28s} {out[key]:8.1f}  ({spec.episodes} episodes of up to {spec.max_steps} steps)")
    out["ratio_lidar_vs_gt_w1"] = round(out["lidar_w1_samples_per_s"] / out["gt_w1_samples_per_s"], 3)
    out["speedup_2_workers_lidar"] = round(out["lidar_w2_samples_per_s"] / out["lidar_w1_samples_per_s"], 2)
    if not args.no_ray:
        out.update(bench_ray(args.ray_episodes, args.steps))
    print(json.dumps(out))


if __name__ == "__main__":
    main()

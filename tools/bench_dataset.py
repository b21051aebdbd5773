"""Samples written per second by build-dataset, with GT grids only and with lidar grids, with 1
and 2 workers (the GT-only single-worker build is the baseline of the ratios); then the lidar build
of ``--ray-episodes`` episodes on the local process pool against the same build on a local Ray
cluster of as many CPUs (``--backend ray``; cluster start timed apart, as a user's cluster is up
before a build; ``cold``: the build that starts the Ray workers, ``warm``: the later ones).

    .venv/bin/python tools/bench_dataset.py [--episodes 4] [--steps 80] [--ray-episodes 32] [--rounds 3] [--no-ray]
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from gapperc.dataset import DatasetSpec, build_dataset
from gapperc.parallel import Backend


def timed_build(spec: DatasetSpec, backend: Backend) -> tuple[float, float]:
    """Samples per second and seconds of one build of ``spec`` into a fresh folder."""
    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        m = build_dataset(spec, Path(d) / "ds", backend=backend)
        dt = time.perf_counter() - t
        return m.samples / dt, dt


def bench_ray(episodes: int, steps: int, workers: int = 2, rounds: int = 3) -> dict:
    """The pool against Ray, alternating ``rounds`` times on one running Ray cluster (medians: this
    machine's speed drifts by 20 % over a minute); ``cold`` is the first Ray build, which starts
    the Ray workers."""
    import statistics

    import ray

    spec = DatasetSpec(world_set="smoke", episodes=episodes, grid_sources=("gt", "lidar"), max_steps=steps, seed=1)
    t = time.perf_counter()
    ray.init(address="local", num_cpus=workers, include_dashboard=False, logging_level="WARNING")
    out = {"ray_episodes": episodes, "ray_start_s": round(time.perf_counter() - t, 2)}
    try:
        cold, cold_s = timed_build(spec, Backend("ray", workers))
        pool, warm = [], []
        for _ in range(rounds):
            pool.append(timed_build(spec, Backend("local", workers)))
            warm.append(timed_build(spec, Backend("ray", workers)))
    finally:
        ray.shutdown()
    rate = statistics.median(r for r, _ in pool)
    warm_rate, warm_s = statistics.median(r for r, _ in warm), statistics.median(s for _, s in warm)
    out.update(pool_w2_lidar_samples_per_s=round(rate, 1), ray_w2_cold_samples_per_s=round(cold, 1),
               ray_w2_warm_samples_per_s=round(warm_rate, 1), ray_worker_start_s=round(cold_s - warm_s, 2),
               ratio_ray_cold_vs_pool=round(cold / rate, 3), ratio_ray_warm_vs_pool=round(warm_rate / rate, 3))
    print(f"lidar, {episodes} episodes: pool {rate:.1f} samples/s, Ray {cold:.1f} (cold) / {warm_rate:.1f} (warm); "
          f"Ray start {out['ray_start_s']} s, its workers' start {out['ray_worker_start_s']} s")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--ray-episodes", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=3, help="pool / Ray alternations (medians)")
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray comparison (Ray not installed)")
    args = ap.parse_args()
    out = {"bench": "dataset"}
    for sources in (("gt",), ("gt", "lidar")):
        for workers in (1, 2):
            spec = DatasetSpec(world_set="smoke", episodes=args.episodes, grid_sources=sources, max_steps=args.steps)
            key = f"{'lidar' if 'lidar' in sources else 'gt'}_w{workers}_samples_per_s"
            out[key] = round(timed_build(spec, Backend("local", workers))[0], 1)
            print(f"{key:28s} {out[key]:8.1f}  ({spec.episodes} episodes of up to {spec.max_steps} steps)")
    out["ratio_lidar_vs_gt_w1"] = round(out["lidar_w1_samples_per_s"] / out["gt_w1_samples_per_s"], 3)
    out["speedup_2_workers_lidar"] = round(out["lidar_w2_samples_per_s"] / out["lidar_w1_samples_per_s"], 2)
    if not args.no_ray:
        out.update(bench_ray(args.ray_episodes, args.steps, rounds=args.rounds))
    print(json.dumps(out))


if __name__ == "__main__":
    main()

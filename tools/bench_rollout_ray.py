"""PPO rollouts on Ray actors against the same rollouts on local worker processes, in the same run:
``train gap-policy --backend ray`` against the default, with the same members split over the same
number of workers, the same policy and the same seeds (so the same bytes, checked here as well).

    .venv/bin/python tools/bench_rollout_ray.py [--envs 16] [--workers 2] [--rounds 3] [--grid-source gt]

Both samplers live side by side for the whole run, on one local Ray cluster of ``--workers`` CPUs;
their collects alternate, ``--rounds`` times each after one warm-up collect (MuJoCo compiles,
rasters, the actors' first weights), and each side's median is kept. Both samplers' workers stay
alive throughout, the idle side blocked on its requests. Prints env-steps/s of both and one JSON
line.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

import gapperc  # noqa: F401  (before torch: its OpenMP wait policy)
import torch
from bench_train import warm_worlds


def same_bytes(a, b) -> bool:
    """Whether two rollouts hold the same observations, actions, rewards and values."""
    return (all(np.array_equal(a.obs[k], b.obs[k]) for k in a.obs)
            and all(np.array_equal(getattr(a, k), getattr(b, k))
                    for k in ("action", "logp", "value", "reward", "done", "last_value")))


def main() -> None:
    from gapperc.learn.online import OnlineConfig, make_net, make_sampler
    from gapperc.parallel import Backend

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--workers", type=int, default=OnlineConfig.workers)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--grid-source", default="gt")
    args = ap.parse_args()
    cfg = OnlineConfig(envs=args.envs, workers=args.workers, grid_source=args.grid_source)
    torch.set_num_threads(cfg.threads)
    worlds = warm_worlds()
    net = make_net(cfg)
    samplers = {"local": make_sampler(cfg, worlds),
                "ray": make_sampler(cfg, worlds, Backend("ray", workers=cfg.workers))}
    seconds = {k: [] for k in samplers}
    last = {}
    try:
        for it in range(args.rounds + 1):
            for name, sampler in samplers.items():
                t = time.perf_counter()
                last[name] = sampler.collect(net, it)
                if it:
                    seconds[name].append(time.perf_counter() - t)
    finally:
        for sampler in samplers.values():
            sampler.close()
    steps = cfg.envs * cfg.n_steps
    rate = {k: steps / statistics.median(v) for k, v in seconds.items()}
    ratio = rate["ray"] / rate["local"]
    same = same_bytes(last["local"], last["ray"])
    print(f"rollouts, {cfg.envs} envs on {cfg.workers} workers, {args.grid_source} grids: local processes "
          f"{rate['local']:.0f} env-steps/s, Ray actors {rate['ray']:.0f} env-steps/s, ratio {ratio:.3f}; "
          f"same bytes: {same}")
    print(json.dumps({"bench": "rollout_ray", "local_rollout_steps_per_s": round(rate["local"], 1),
                      "ray_rollout_steps_per_s": round(rate["ray"], 1), "ratio_ray_vs_local": round(ratio, 3),
                      "same_bytes": same, "envs": cfg.envs, "workers": cfg.workers, "n_steps": cfg.n_steps,
                      "grid_source": args.grid_source, "rounds": args.rounds}))


if __name__ == "__main__":
    main()

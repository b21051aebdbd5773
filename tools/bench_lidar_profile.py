"""The lidar training profiles against the full lidar, measured in one run: the vector env's steps
per second with each (4 envs, 2 workers, random actions), and the per-cell disagreement of the
grid the policy sees (unknown-or-occupied against free) with the full lidar's on the same poses
(scripted episodes on the val doorways: the privileged driver never looks at the grids, so every
profile sees the robot at the same poses, with the same random streams).

The candidates are each economy alone and together: the central ray only (no divergence
sub-rays), every 2nd firing cycle, and the central ray of every k-th cycle, with and without the
angular jitter. ``train`` in LIDAR_PROFILES is the one chosen.

    .venv/bin/python tools/bench_lidar_profile.py [--episodes 6] [--steps 60]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from gapperc.dataset.episode import rollout
from gapperc.dataset.spec import DatasetSpec
from gapperc.sim.grid_source import LIDAR_PROFILES, LidarProfile
from gapperc.sim.vector import make_vector_env
from gapperc.world import make_world_set

CANDIDATES = {"full": LidarProfile(), "central ray": LidarProfile(subrays=1), "stride 2": LidarProfile(firing_stride=2),
              **{f"central ray, stride {k}": LidarProfile(subrays=1, firing_stride=k) for k in (2, 4, 6)},
              **{f"central ray, no jitter, stride {k}": LidarProfile(subrays=1, angular_jitter=False, firing_stride=k)
                 for k in (1, 3, 4, 5)}}


def vector_rate(worlds, steps: int, envs: int = 4, **env_kwargs) -> float:
    """Steps per second of a vector env of ``envs`` members on 2 workers, random actions."""
    venv = make_vector_env(envs, workers=2, worlds=worlds, **env_kwargs)
    acts = np.random.default_rng(0).uniform(-1, 1, (envs, 2))
    venv.reset(seed=0)
    venv.step(acts)
    t = time.perf_counter()
    for _ in range(steps):
        venv.step(acts)
    rate = steps * envs / (time.perf_counter() - t)
    venv.close()
    return rate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--steps", type=int, default=60, help="steps per episode, and vector env steps timed")
    args = ap.parse_args()
    worlds = make_world_set("val")
    spec = DatasetSpec(world_set="val", episodes=args.episodes, grid_sources=("lidar",), max_steps=args.steps, seed=7)
    grids, poses = {}, {}
    for name, prof in CANDIDATES.items():
        eps = [rollout(spec, i, worlds, {"profile": prof}) for i in range(args.episodes)]
        grids[name] = np.concatenate([np.unpackbits(e["grid_lidar"], axis=-1) for e in eps])
        poses[name] = np.concatenate([e["pose"] for e in eps])
    out = {"bench": "lidar_profile", "episodes": args.episodes, "grids": len(grids["full"])}
    full_rate = vector_rate(worlds, args.steps, grid_source="lidar", lidar_profile=CANDIDATES["full"])
    out["full_vector4_w2_steps_per_s"] = full_rate
    for name in CANDIDATES:
        assert np.array_equal(poses[name], poses["full"]), f"{name}: other poses than the full lidar's"
        key = name.replace(", ", "_").replace(" ", "_")
        if name != "full":
            out[f"{key}_disagreement"] = float((grids[name] != grids["full"]).mean())
            rate = vector_rate(worlds, args.steps, grid_source="lidar", lidar_profile=CANDIDATES[name])
            out[f"{key}_vector4_w2_steps_per_s"] = rate
            out[f"{key}_ratio_vs_full"] = rate / full_rate
    train = next(k for k, v in CANDIDATES.items() if v == LIDAR_PROFILES["train"] and k != "train")
    tk = train.replace(", ", "_").replace(" ", "_")
    out["train_profile"] = train
    out["train_disagreement"], out["train_ratio_vs_full"] = out[f"{tk}_disagreement"], out[f"{tk}_ratio_vs_full"]
    full16 = vector_rate(worlds, args.steps // 2, 16, grid_source="lidar", lidar_profile=CANDIDATES["full"])
    out["full_vector16_w2_steps_per_s"] = full16
    out["train_vector16_w2_steps_per_s"] = vector_rate(worlds, args.steps // 2, 16, grid_source="lidar",
                                                       lidar_profile=LIDAR_PROFILES["train"])  # as training steps them
    out["train_vector16_ratio_vs_full"] = out["train_vector16_w2_steps_per_s"] / full16
    for k, v in out.items():
        print(f"{k:44s} {v:12.4f}" if isinstance(v, float) else f"{k:44s} {v}")
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in out.items()}))


if __name__ == "__main__":
    main()

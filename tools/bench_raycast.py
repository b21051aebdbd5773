"""Rays per second of the full lidar simulation on a doorway world, next to raw open3d
``RaycastingScene.cast_rays`` and trimesh + embreex on the same rays, in the same run; then the
real-time factor of every sensor model (default noise, 1 s simulated), the VLS-128 firing 8 times
the VLP-16's beams.

    .venv/bin/python tools/bench_raycast.py [--seconds 2] [--no-models]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import open3d as o3d
import trimesh

from gapperc.sensors import LidarSimulator, NoiseConfig, SensorConfig, preset
from gapperc.sensors.run import default_trajectory
from gapperc.sensors.vlp16 import CYCLE_S
from gapperc.world import make_world_set

VLP16_FIRINGS_PER_S = 16 / CYCLE_S


def best_of(fn, n=3):
    best = np.inf
    for _ in range(n):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def model_realtime(world, traj, seconds: float = 1.0) -> dict:
    """Simulated seconds per wall second of each model, default noise, one thread per core."""
    from gapperc.sensors.models import MODELS

    out = {}
    for name, m in MODELS.items():
        s = LidarSimulator(world, SensorConfig(model=name), preset("default"), seed=0)
        s.simulate(traj, 0.1)
        dt = best_of(lambda: s.simulate(traj, seconds), 1)
        key = name.lower().replace(" ", "_").replace("-", "")
        out[f"{key}_x_realtime"] = seconds / dt
        print(f"{name:12s} {m.lasers:4d} lasers {m.lasers / m.cycle_s / 1e6:5.2f} M firings/s  "
              f"{seconds / dt:6.1f} x real time")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per measurement")
    ap.add_argument("--no-models", dest="models", action="store_false", help="skip the per-model real-time factors")
    args = ap.parse_args()
    world = make_world_set("smoke")[1]
    traj = default_trajectory(world)
    sensor = SensorConfig()
    n_beams = int(round(args.seconds * VLP16_FIRINGS_PER_S))

    sim = LidarSimulator(world, sensor, NoiseConfig())
    rays = np.concatenate([sim.beams(traj, k * sensor.revolution_s, (k + 1) * sensor.revolution_s).rays
                           for k in range(int(round(args.seconds / sensor.revolution_s)))])
    tensor = o3d.core.Tensor(rays)
    t_raw = best_of(lambda: sim.scene.cast_rays(tensor))
    emb = trimesh.ray.ray_pyembree.RayMeshIntersector(world.mesh)
    sub = rays[: len(rays) // 4].astype(np.float64)
    t_emb = best_of(lambda: emb.intersects_first(sub[:, :3], sub[:, 3:]), 1) * 4
    raw_rate, emb_rate = len(rays) / t_raw, len(rays) / t_emb

    out = {"bench": "raycast", "open3d_raw_rays_per_s": raw_rate, "trimesh_embreex_rays_per_s": emb_rate}
    for name, noise in [("noise_off", NoiseConfig()), ("noise_default_adaptive", preset("default")),
                        ("noise_default_full_3x3", preset("default").replace(divergence_adaptive=False))]:
        s = LidarSimulator(world, sensor, noise, seed=0)
        s.simulate(traj, 0.2)
        dt = best_of(lambda: s.simulate(traj, args.seconds), 2)
        beams = n_beams / dt
        out[f"{name}_beams_per_s"] = beams
        out[f"{name}_x_realtime"] = beams / VLP16_FIRINGS_PER_S
        out[f"{name}_ratio_vs_open3d"] = beams / raw_rate
        print(f"{name:26s} {beams / 1e6:6.2f} M beams/s  {beams / VLP16_FIRINGS_PER_S:6.1f} x real time  "
              f"{beams / raw_rate:5.2f} x raw open3d")
    print(f"raw open3d cast_rays     {raw_rate / 1e6:6.2f} M rays/s   trimesh+embreex {emb_rate / 1e6:6.2f} M rays/s")
    out["rays_per_s"] = out["noise_off_beams_per_s"]
    out["ratio_vs_open3d"] = out["noise_off_ratio_vs_open3d"]
    if args.models:
        out.update(model_realtime(world, traj))
    def rounded(v):
        return (round(v, 3) if v < 1000 else round(v)) if isinstance(v, float) else v

    print(json.dumps({k: rounded(v) for k, v in out.items()}))


if __name__ == "__main__":
    main()

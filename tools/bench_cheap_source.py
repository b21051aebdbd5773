"""Cheap grid sources against the lidar, on the same poses: the calibrated ``gt+noise`` drawn cell
by cell (as it is), and drawn from one world-fixed field of uniforms correlated over a length
(``coherence_m``), for several lengths; ground truth where the fitted model's memory has had it
in view (unknown elsewhere); that with the coherent draw on the cells at walls only; and ``gt+view``,
the 2-D raycast on the ground-truth raster (its default, and with the lidar's 2 cm range noise). For each:
the per-cell disagreement of the policy's grid with the lidar's, the fraction of steps on which
``read_gap`` reads the gap open (the lidar's is the reference), and the vector env's steps per
second (32 members, 2 workers) next to the lidar's.

Scripted episodes on the ``val`` doorways (the privileged driver never looks at the grids, so
every source sees the same poses).

    .venv/bin/python tools/bench_cheap_source.py [--episodes 10] [--steps 120]
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from gapperc.dataset.episode import rollout
from gapperc.dataset.spec import DatasetSpec
from gapperc.evaluate.noise_report import gap_visibility
from gapperc.grid import FREE, OCCUPIED, UNKNOWN
from gapperc.sim.grid_source import NoisyGroundTruthSource
from gapperc.sim.noise_model import default_noise_model, edge_class, shadowed
from gapperc.sim.view_source import ViewConfig, ViewMap
from gapperc.perception.ground_truth import world_raster
from gapperc.world import make_world_set

from bench_lidar_profile import vector_rate  # a sibling script: tools/ is on the path

LENGTHS_M = (0.0, 0.1, 0.2, 0.4, 0.8)
"""Coherence lengths tried (0: the cell-by-cell draw)."""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--steps", type=int, default=120)
    args = ap.parse_args()
    worlds = make_world_set("val")
    spec = DatasetSpec(world_set="val", episodes=args.episodes, grid_sources=("gt", "lidar"), three_state=True,
                       max_steps=args.steps, seed=9)
    eps = [rollout(spec, i, worlds) for i in range(args.episodes)]
    lidar = np.concatenate([e["states3"] for e in eps])
    gt = np.concatenate([np.unpackbits(e["grid_gt"], axis=-1) for e in eps])
    poses = np.concatenate([e["pose"] for e in eps]).astype(float)
    metas = [worlds[int(w)].meta for e in eps for w in e["world"]]
    model = default_noise_model()
    out = {"bench": "cheap_source", "episodes": args.episodes, "grids": len(lidar)}
    seen_lidar = lidar != FREE
    draws = {}
    out["lidar_gap_open"] = gap_visibility(lidar, poses, metas)["all"]["open_fraction"]
    for length in LENGTHS_M:
        drawn = []
        for i, e in enumerate(eps):
            rng = np.random.default_rng([spec.seed, i, 1])
            p = e["pose"].astype(float)
            ep = model.episode(p[0], length, rng)
            g = np.unpackbits(e["grid_gt"], axis=-1)
            drawn.append(np.stack([ep.draw(g[t], p[t], int(e["step"][t]), rng) for t in range(len(g))]))
        states = np.concatenate(drawn)
        draws[length] = states
        key = f"coherence_{length:g}m"
        out[f"{key}_disagreement_vs_lidar"] = float(((states != FREE) != seen_lidar).mean())
        out[f"{key}_gap_open"] = gap_visibility(states, poses, metas)["all"]["open_fraction"]
    viewed = []  # ground truth where the fitted model's memory has had it in view, unknown elsewhere
    for e in eps:
        p, g = e["pose"].astype(float), np.unpackbits(e["grid_gt"], axis=-1)
        mem = model.episode(p[0]).memory
        sh = shadowed(g.astype(bool))
        viewed.append(np.stack([np.where(mem.update(p[t], sh[t]), np.where(g[t] == 1, OCCUPIED, FREE), UNKNOWN)
                                for t in range(len(g))]).astype(np.uint8))
    viewed = np.concatenate(viewed)
    out["gt_in_view_disagreement_vs_lidar"] = float(((viewed != FREE) != seen_lidar).mean())
    out["gt_in_view_gap_open"] = gap_visibility(viewed, poses, metas)["all"]["open_fraction"]
    near = edge_class(gt.astype(bool)) <= 1  # occupied, or free beside an occupied cell
    for length in LENGTHS_M[1:]:
        mixed = np.where(near, draws[length], viewed)
        out[f"in_view_edges_{length:g}m_disagreement_vs_lidar"] = float(((mixed != FREE) != seen_lidar).mean())
        out[f"in_view_edges_{length:g}m_gap_open"] = gap_visibility(mixed, poses, metas)["all"]["open_fraction"]
    for key, cfg in (("gt_view", ViewConfig()), ("gt_view_noisy", ViewConfig(range_sigma_m=0.02))):
        states = np.concatenate([_viewed(e, worlds, cfg, i) for i, e in enumerate(eps)])
        out[f"{key}_disagreement_vs_lidar"] = float(((states != FREE) != seen_lidar).mean())
        out[f"{key}_gap_open"] = gap_visibility(states, poses, metas)["all"]["open_fraction"]
    out["gt_disagreement_vs_lidar"] = float((gt.astype(bool) != seen_lidar).mean())
    out["gt_gap_open"] = gap_visibility(gt, poses, metas)["all"]["open_fraction"]
    lidar_rate = vector_rate(worlds, 10, 4, grid_source="lidar")
    out["lidar_vector4_w2_steps_per_s"] = lidar_rate
    for length in (0.0, 0.2):
        src = [NoisyGroundTruthSource(coherence_m=length) for _ in range(32)]
        rate = vector_rate(worlds, args.steps, 32, grid_source=src)
        out[f"coherence_{length:g}m_vector32_w2_steps_per_s"] = rate
        out[f"coherence_{length:g}m_ratio_vs_lidar"] = rate / lidar_rate
    rate = vector_rate(worlds, args.steps, 32, grid_source="gt+view")
    out["gt_view_vector32_w2_steps_per_s"] = rate
    out["gt_view_ratio_vs_lidar"] = rate / lidar_rate
    for k, v in out.items():
        print(f"{k:44s} {v:12.4f}" if isinstance(v, float) else f"{k:44s} {v}")
    print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in out.items()}))


def _viewed(e: dict, worlds, cfg: ViewConfig, i: int) -> np.ndarray:
    """``gt+view``'s grids (T, 80, 80) along an episode's recorded poses (its warm-up at the first)."""
    world, poses = worlds[int(e["world"][0])], e["pose"].astype(float)
    view, rng = ViewMap(world_raster(world), cfg), np.random.default_rng([9, i])
    for _ in range(cfg.warmup):
        view.scan(world, poses[0], rng)
    out = []
    for t, pose in enumerate(poses):
        if t:
            view.scan(world, pose, rng)
        out.append(view.grid(pose))
    return np.stack(out)


if __name__ == "__main__":
    main()

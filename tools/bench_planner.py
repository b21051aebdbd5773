"""Hybrid A* plans per second on an 8 x 8 m grid at 0.1 m, next to a plain grid A* on the same
maps in the same run. Goal: a replan within 50 ms on one core.

    OMP_NUM_THREADS=1 .venv/bin/python tools/bench_planner.py
"""
from __future__ import annotations

import json
import time

import numpy as np

from gapperc import robot
from gapperc.perception import ground_truth_grids
from gapperc.sim.planner import HybridAStar, PlannerConfig, grid_astar
from gapperc.world import DoorwayConfig, make_doorway, make_world_set


def maps():
    """Grids a path follow meets, goal about 3 m ahead: an open room with a block; the smoke
    doorways (0.80-0.85 m: no path, rejected at once); wide doorways (1.1 m, each door type)
    approached from 0.5 m and 1.8 m before m2, and off the axis."""
    out = []
    block = np.zeros((80, 80), np.uint8)
    block[20:28, 30:50] = 1
    out.append(("block", block, (3.0, 0.0)))
    wide = [make_doorway(DoorwayConfig(width=(1.1, 1.1)), seed=s, door_type=t)
            for s, t in enumerate(("plain", "single", "double", "frame"))]
    for w in make_world_set("smoke") + wide:
        m2 = np.asarray(w.meta.markers[1])
        for back, side in ((0.5, 0.0), (1.8, 0.0), (1.8, 0.6)):
            pose = np.array([m2[0] - back, m2[1] + side, 0.0])
            g = ground_truth_grids(w, pose[None])[0]
            out.append((f"{w.name}-{back}-{side}", g, (2.9, -side)))
    return out


def main() -> None:
    planner = HybridAStar(PlannerConfig())
    rows = []
    for name, occ, goal in maps():
        planner.plan(occ, goal)
        t = time.perf_counter()
        for _ in range(3):
            plan = planner.plan(occ, goal)
        dt = (time.perf_counter() - t) / 3
        t = time.perf_counter()
        for _ in range(3):
            grid_astar(occ, (0.0, 0.0), goal, robot.WIDTH_M / 2)
        dg = (time.perf_counter() - t) / 3
        rows.append((name, dt, dg, plan.found, plan.expansions))
        print(f"{name:24s} hybrid A* {dt * 1e3:7.1f} ms ({plan.expansions:5d} expansions, path {plan.found})   "
              f"grid A* {dg * 1e3:6.1f} ms")
    t_h = np.array([r[1] for r in rows])
    t_g = np.array([r[2] for r in rows])
    print(json.dumps({"bench": "planner", "hybrid_astar_plans_per_s": round(1 / t_h.mean(), 1),
                      "hybrid_astar_median_ms": round(float(np.median(t_h)) * 1e3, 1),
                      "hybrid_astar_max_ms": round(float(t_h.max()) * 1e3, 1),
                      "grid_astar_plans_per_s": round(1 / t_g.mean(), 1),
                      "ratio_vs_grid_astar": round(float(t_g.mean() / t_h.mean()), 3),
                      "within_50ms": int((t_h < 0.05).sum()), "maps": len(rows)}))


if __name__ == "__main__":
    main()

"""Environment steps per second with ground-truth and lidar grids, single and vectorised, next to
the raw ``mujoco.mj_step`` rate of the same model in the same run, and the gt vector env under the
legacy (fixed-traction) physics, which steps MuJoCo ten physics steps a call instead of one, under
the box-hull physics (the smooth box in place of track modules, hubs and belt turns), and under the
belt-limited physics (each track's load from two touch sensors, not a contact sensor per side and
ground part). Each figure is the best of three runs. The raw bound's runs alternate with those of
the 2-worker vector envs (gt, gt+noise, and gt under each older physics, all driven by the same
actions), so that no ratio depends on when the machine was busy.

    .venv/bin/python tools/bench_env.py [--envs 32] [--steps 200]
"""
from __future__ import annotations

import argparse
import json
import time

import mujoco
import numpy as np

from gapperc.sim import GapBehaviourEnv, RobotSim
from gapperc.sim.physics import PHYSICS_PRESETS
from gapperc.sim.vector import make_vector_env
from gapperc.world import make_world_set


REPEATS = 3
"""Each rate is the best of this many timed runs: a busy moment of the machine slows a run, never
speeds one up."""


def rate(step, n, repeats: int = REPEATS):
    """Calls of ``step`` per second, the best of ``repeats`` runs of ``n`` after one warm-up call."""
    return best_rates({"": (step, n)}, repeats)[""]


def best_rates(steps: dict, repeats: int = REPEATS) -> dict:
    """``{name: (step, n)}`` → ``{name: calls per second}``, the runs of the steps alternated so that
    the machine's load falls on each alike, and each step's best run kept."""
    for step, _ in steps.values():
        step()
    best = dict.fromkeys(steps, 0.0)
    for _ in range(repeats):
        for name, (step, n) in steps.items():
            t = time.perf_counter()
            for _ in range(n):
                step()
            best[name] = max(best[name], n / (time.perf_counter() - t))
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", type=int, default=32)
    ap.add_argument("--steps", type=int, default=200)
    args = ap.parse_args()
    worlds = make_world_set("smoke")
    out = {"bench": "env"}

    sim = RobotSim(worlds[0])
    sim.reset((-3.0, 0.0, 0.0))
    sim.data.ctrl[:2] = 0.5
    substeps = int(round(0.1 / sim.model.opt.timestep))

    rng = np.random.default_rng(0)
    for source, n in (("gt", args.steps * 5), ("gt+noise", args.steps * 2), ("lidar", args.steps // 2)):
        env = GapBehaviourEnv(worlds=worlds, grid_source=source)
        env.reset(seed=0)

        def one():
            _, _, te, tr, _ = env.step(rng.uniform(-1, 1, 2))
            if te or tr:
                env.reset()

        out[f"single_{source}_steps_per_s"] = rate(one, n)
    for source, workers, k, steps in (("gt", 1, args.envs, args.steps), ("lidar", 2, 4, 10)):
        venv = make_vector_env(k, workers=workers, worlds=worlds, grid_source=source)
        venv.reset(seed=0)
        acts = np.random.default_rng(0).uniform(-1, 1, (k, 2))
        out[f"vector{k}_w{workers}_{source}_steps_per_s"] = rate(lambda: venv.step(acts), steps) * k
        venv.close()
    # the raw bound, the 2-worker vector envs and the same under older physics, their runs alternated and
    # each driven by the same actions, so that every ratio below compares figures of the same moments
    acts = np.random.default_rng(0).uniform(-1, 1, (args.envs, 2))
    venvs = {}
    for source, preset in (("gt", "nominal"), ("gt+noise", "nominal"), ("gt", "legacy"), ("gt", "box-hull"),
                           ("gt", "belt-limited")):
        physics = "" if preset == "nominal" else f"_{preset.replace('-', '_')}_physics"
        venvs[f"vector{args.envs}_w2_{source}{physics}_steps_per_s"] = venv = make_vector_env(
            args.envs, workers=2, worlds=worlds, grid_source=source, physics=PHYSICS_PRESETS[preset])
        venv.reset(seed=0)
    rates = best_rates({"raw": (lambda: mujoco.mj_step(sim.model, sim.data), 20000),
                        **{key: (lambda v=venv: v.step(acts), args.steps) for key, venv in venvs.items()}})
    for venv in venvs.values():
        venv.close()
    out["mj_step_per_s"], out["raw_env_steps_per_s_bound"] = rates["raw"], rates.pop("raw") / substeps
    out.update({key: r * args.envs for key, r in rates.items()})
    out["ratio_vector_gt_noise_vs_gt"] = out["vector32_w2_gt+noise_steps_per_s"] / out["vector32_w2_gt_steps_per_s"]
    out["ratio_vector_gt_vs_raw_bound"] = out["vector32_w2_gt_steps_per_s"] / out["raw_env_steps_per_s_bound"]
    out["ratio_contact_vs_legacy_physics"] = (out["vector32_w2_gt_steps_per_s"]
                                              / out["vector32_w2_gt_legacy_physics_steps_per_s"])
    out["ratio_tracks_vs_box_hull"] = (out["vector32_w2_gt_steps_per_s"]
                                       / out["vector32_w2_gt_box_hull_physics_steps_per_s"])
    out["ratio_ground_load_vs_touch"] = (out["vector32_w2_gt_steps_per_s"]
                                         / out["vector32_w2_gt_belt_limited_physics_steps_per_s"])
    for k, v in out.items():
        if k != "bench":
            print(f"{k:38s} {v:12.3f}" if k.startswith("ratio") else f"{k:38s} {v:12,.0f}")
    print(json.dumps({k: (round(v, 3) if k.startswith("ratio") else round(v) if isinstance(v, float) else v)
                      for k, v in out.items()}))


if __name__ == "__main__":
    main()

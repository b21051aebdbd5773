"""One dataset episode, a pure function of the spec and its index (so any worker, or a cluster,
can roll out any episode and get the same bytes)."""
from __future__ import annotations

import numpy as np

from gapperc.dataset.spec import DatasetSpec
from gapperc.grid import FREE, GRID_SIZE, tau_label
from gapperc.perception import ground_truth_grids
from gapperc.seeds import child_seed
from gapperc.sim.envs import BehaviourSelectionEnv, GapBehaviourEnv
from gapperc.sim.physics import DRIVE_PRESETS, PHYSICS_PRESETS
from gapperc.sim.grid_source import LidarGridSource, make_noise_model
from gapperc.sim.labels import aux_labels
from gapperc.sim.scripted import Context, scripted_gap

PACKED = (GRID_SIZE, GRID_SIZE // 8)
"""A grid bit-packed along its rows."""
FIELDS = {
    "grid_gt": (PACKED, np.uint8),
    "grid_lidar": (PACKED, np.uint8),
    "grid_noise": (PACKED, np.uint8),
    "states3": ((GRID_SIZE, GRID_SIZE), np.uint8),
    "state": ((5, 7), np.float32),
    "goal": ((2,), np.float32),
    "command": ((2,), np.float32),
    "aux": ((5,), np.float32),
    "tau_label": ((), np.float32),
    "tau": ((), np.float32),
    "target": ((), np.uint8),
    "pose": ((3,), np.float32),
    "episode": ((), np.int32),
    "world": ((), np.int32),
    "step": ((), np.int32),
}
"""Per-step fields: shape and dtype. ``target`` is the marker index (0..3 = m1..m4)."""


def episode_seed(spec: DatasetSpec, index: int) -> int:
    return child_seed(spec.seed, index)


_WORLDS: list = []
"""Per worker process: the worlds :func:`rollout_task` rolls out in, loaded once by the driver and
handed over (:func:`set_worlds`, a ``parallel.run_tasks`` initializer)."""


def set_worlds(worlds: list) -> None:
    _WORLDS[:] = worlds


def rollout_task(job: tuple) -> dict[str, np.ndarray]:
    """:func:`rollout` of ``(spec as a dict, index[, lidar_setup])`` in the worlds :func:`set_worlds`
    handed this process."""
    spec, index, *setup = job
    return rollout(DatasetSpec(**spec), index, _WORLDS, *setup)


def rollout(spec: DatasetSpec, index: int, worlds, lidar_setup: dict | None = None) -> dict[str, np.ndarray]:
    """Roll out episode ``index``: the world is ``index % len(worlds)``; returns per-step arrays.
    ``lidar_setup``: :class:`LidarGridSource` arguments that replace the spec's noise and odometry
    presets (configs, sensor, self-occlusion: ``noise-report``'s ablation)."""
    seed = episode_seed(spec, index)
    rng = np.random.default_rng(seed)
    wi = index % len(worlds)
    lidar = "lidar" in spec.grid_sources or spec.three_state
    setup = {"noise": spec.noise, "odometry": spec.odometry, **(lidar_setup or {})}
    source = LidarGridSource(**setup, seed=seed) if lidar else "gt"
    stack = "stack" if spec.driver == "stack" else "go_to_goal"
    kw = dict(worlds=worlds, grid_source=source, max_steps=spec.max_steps, physics=PHYSICS_PRESETS[spec.physics],
              drive=DRIVE_PRESETS[spec.drive])
    if spec.env == "selection":
        env = BehaviourSelectionEnv(**kw, behaviour_stack=stack)
    else:
        env = GapBehaviourEnv(**kw)
    obs, info = env.reset(seed=seed, options={"world_index": wi})
    noisy = make_noise_model(spec.noise_model).episode(env.sim.pose2d()) if "gt+noise" in spec.grid_sources else None
    rows: dict[str, list] = {k: [] for k in FIELDS}
    for step in range(spec.max_steps):
        pose = env.sim.pose2d()
        gt = ground_truth_grids(env.world, pose[None])[0]
        label = tau_label(env.target)
        if spec.env == "selection":
            tau = float(rng.random()) if spec.driver == "random" else (0.0 if spec.driver == "go_to_goal" else label)
            action = np.array([tau], np.float32)
            goal = obs["goal"]
        else:
            ctx = Context(env.world, pose, np.asarray(env.world.meta.markers[env.target])[:2])
            action = rng.uniform(-1, 1, 2) if spec.driver == "random" else scripted_gap(obs, ctx)
            tau, goal = 1.0, np.zeros(2, np.float32)
        rows["grid_gt"].append(np.packbits(gt, axis=-1))
        rows["grid_lidar"].append(np.packbits(obs["grid"][0], axis=-1) if lidar else np.zeros(PACKED, np.uint8))
        rows["grid_noise"].append(np.packbits(noisy.draw(gt, pose, step, rng) != FREE, axis=-1) if noisy
                                  else np.zeros(PACKED, np.uint8))
        rows["states3"].append(env.source.states_at(pose) if spec.three_state
                               else np.zeros((GRID_SIZE, GRID_SIZE), np.uint8))
        rows["state"].append(obs["state"])
        rows["goal"].append(goal)
        rows["aux"].append(aux_labels(env.world, pose))
        rows["tau_label"].append(label)
        rows["tau"].append(tau)
        rows["target"].append(env.target)
        rows["pose"].append(pose)
        rows["episode"].append(index)
        rows["world"].append(wi)
        rows["step"].append(step)
        obs, r, term, trunc, info = env.step(action)
        rows["command"].append(info["command"] if spec.env == "selection" else np.asarray(action, np.float32))
        if term or trunc:
            break
    return {k: np.asarray(v, FIELDS[k][1]).reshape((-1, *FIELDS[k][0])) for k, v in rows.items()}

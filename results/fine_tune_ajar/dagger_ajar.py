"""The DAgger probe of docs/experiments.md (2026-12-22, doors ajar; exploratory, not a product path):
teach gap_policy_lidar_belt doors ajar from the privileged scripted behaviour, while it keeps its own
actions elsewhere (its own greedy actions as labels on train and train_building). Lidar grids with the
training profile; writes a checkpoint of the same format.

    .venv/bin/python results/fine_tune_ajar/dagger_ajar.py OUT.pt [ROUNDS=3] [EPISODES=40]

Round 0 drives the expert (on train_ajar) and the policy itself (elsewhere); later rounds drive the
student, on train_ajar with the expert's action at half the steps. Every step is labelled (the expert
on train_ajar, the start policy elsewhere), and the student's mean action is fitted to all labels so
far (mean squared error, 4 epochs, Adam 1e-4).
"""
from __future__ import annotations

import copy
import sys
import time

import numpy as np

import gapperc  # noqa: F401  (before torch: its OpenMP wait policy)
import torch
from gapperc.grid import GAP_EXIT
from gapperc.learn.checkpoint import read_checkpoint
from gapperc.learn.policies import greedy_action, load_policy
from gapperc.learn.policy_eval import derived_seed
from gapperc.sim.envs import GapBehaviourEnv
from gapperc.sim.scripted import Context, scripted_gap
from gapperc.world import world_set

START = "policies/gap_policy_lidar_belt.pt"


def collect(env, teacher, student, expert: bool, beta: float, episodes: int, seed: int):
    """Labelled observations of ``episodes`` episodes; each step drives the label with probability
    ``beta``, else the student. Returns (observations, labels, success rate)."""
    xs, ys, ok = [], [], 0
    for e in range(episodes):
        world = int(np.random.default_rng(seed + e).integers(len(env.worlds)))
        obs, _ = env.reset(seed=derived_seed(seed, e), options={"world_index": world})
        rng = np.random.default_rng(seed * 1000 + e)
        done, info = False, {}
        while not done:
            if expert:
                exit_xy = np.asarray(env.world.meta.markers[GAP_EXIT])[:2]
                label = scripted_gap(None, Context(env.world, env.sim.pose2d(), exit_xy)).astype(np.float32)
            else:
                label = greedy_action(teacher, obs)
            xs.append({k: obs[k].copy() for k in ("grid", "state", "command")})
            ys.append(label)
            action = label if rng.random() < beta else greedy_action(student.eval(), obs)
            obs, _, term, trunc, info = env.step(action)
            done = term or trunc
        ok += bool(info.get("success"))
    return xs, ys, ok / episodes


def fit(student, opt, xs, ys, seed: int, epochs: int = 4) -> None:
    grid, state, command = (torch.from_numpy(np.stack([x[k] for x in xs])) for k in ("grid", "state", "command"))
    y = torch.from_numpy(np.stack(ys))
    student.train()
    gen = torch.Generator().manual_seed(seed)
    for epoch in range(epochs):
        total = 0.0
        for b in torch.randperm(len(y), generator=gen).split(256):
            mean = student({"grid": grid[b], "state": state[b], "command": command[b]})[0]
            loss = ((mean - y[b]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(b)
        print(f"  epoch {epoch}: mse {total / len(y):.4f}", flush=True)


def main() -> None:
    out = sys.argv[1]
    rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    episodes = int(sys.argv[3]) if len(sys.argv) > 3 else 40
    torch.set_num_threads(2)
    teacher, _ = load_policy(START)
    student = copy.deepcopy(teacher)
    ajar = GapBehaviourEnv(worlds=world_set("train_ajar"), grid_source="lidar", lidar_profile="train")
    other = GapBehaviourEnv(worlds=world_set("train,train_building"), grid_source="lidar", lidar_profile="train")
    opt = torch.optim.Adam(student.parameters(), lr=1e-4)
    xs, ys = [], []
    for rnd in range(rounds):
        t = time.time()
        xa, ya, sa = collect(ajar, teacher, student, True, 1.0 if rnd == 0 else 0.5, episodes, 100 + rnd)
        xo, yo, so = collect(other, teacher, student, False, 1.0 if rnd == 0 else 0.0, episodes // 2, 200 + rnd)
        xs, ys = xs + xa + xo, ys + ya + yo
        print(f"round {rnd}: {len(xa)} ajar samples (success {sa:.2f}), {len(xo)} others (success {so:.2f}), "
              f"{len(xs)} in all, {time.time() - t:.0f} s", flush=True)
        fit(student, opt, xs, ys, rnd)
    ck = read_checkpoint(START)
    ck["state_dict"] = {k: v.detach().clone() for k, v in student.state_dict().items()}
    torch.save(ck, out)
    print("wrote", out)


if __name__ == "__main__":
    main()

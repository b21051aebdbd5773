"""End-to-end PPO training throughput on GapBehaviour-v0 with gt grids: gapperc's trainer against
stable-baselines3's PPO on its own SubprocVecEnv of single environments, in the same run, with the
same network (gapperc's GapActorCritic layout as an SB3 features extractor and heads), n_steps,
batch size and epochs.

    .venv/bin/python tools/bench_train.py [--envs 16] [--workers 2] [--iterations 6] [--inference workers|learner]

Both measure steady-state training: every world's ground-truth raster is built before either starts
(SB3's forked workers inherit them), and each side's first iteration (MuJoCo compiles) is excluded.
Without that, rasterising the 98 worlds (about 9 s here) lands inside the timed iterations of both.
Prints env-steps/s of both, gapperc's rollout-only figure, both sides' update-only figures (env-steps
per second of PPO update: what end-to-end training would reach with a rollout that cost nothing, so
``ratio_cap_free_rollout`` bounds ``ratio_vs_sb3`` on this machine), and one JSON line.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

import gapperc  # noqa: F401  (before torch: its OpenMP wait policy, for both sides)
import torch
from torch import nn


def bench_gapperc(cfg, worlds, iterations: int) -> dict:
    from gapperc.learn import ppo
    from gapperc.learn.online import flatten, make_net, make_sampler

    torch.set_num_threads(cfg.threads)
    sampler = make_sampler(cfg, worlds)
    net = make_net(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, eps=1e-5)
    gen = torch.Generator().manual_seed(0)
    rollout_s = total_s = 0.0
    for it in range(iterations + 1):
        t0 = time.perf_counter()
        buf = sampler.collect(net, it, gen)
        t1 = time.perf_counter()
        adv, ret = ppo.gae(buf.reward, buf.value, buf.done, buf.last_value, gamma=cfg.gamma, lam=cfg.gae_lambda)
        ppo.update(net, opt, flatten(buf, adv, ret), epochs=cfg.epochs, minibatch=cfg.minibatch, clip=cfg.clip,
                   vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef, max_grad_norm=cfg.max_grad_norm, generator=gen)
        t2 = time.perf_counter()
        if it:
            rollout_s += t1 - t0
            total_s += t2 - t0
    sampler.close()
    n = iterations * cfg.envs * cfg.n_steps
    return {"steps_per_s": n / total_s, "rollout_steps_per_s": n / rollout_s,
            "update_steps_per_s": n / (total_s - rollout_s)}


class _Extractor(nn.Module):
    """GapActorCritic's shared features for SB3: policy_trunk on the grid (SB3 hands it scaled to
    [0, 1]), FC 800→256 ReLU, joined with the flattened state."""

    def __init__(self, observation_space, width: int = 256):
        super().__init__()
        from gapperc.learn.networks import POLICY_FEATURES, policy_trunk

        self.trunk = policy_trunk()
        self.grid_fc = nn.Sequential(nn.Linear(POLICY_FEATURES, width), nn.ReLU())
        self.features_dim = width + 35

    def forward(self, obs):
        return torch.cat([self.grid_fc(self.trunk(obs["grid"])), obs["state"].flatten(1)], dim=1)


def _sb3_extractor_class():
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class Extractor(BaseFeaturesExtractor):
        def __init__(self, observation_space):
            inner = _Extractor(observation_space)
            super().__init__(observation_space, inner.features_dim)
            self.inner = inner

        def forward(self, obs):
            return self.inner(obs)

    return Extractor


def _make_single(worlds):
    def make():
        from gapperc.learn.sb3 import ImageGrid
        from gapperc.sim.envs import GapBehaviourEnv

        return ImageGrid(GapBehaviourEnv(worlds=worlds))

    return make


def bench_sb3(cfg, worlds, iterations: int) -> dict:
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import SubprocVecEnv

    torch.set_num_threads(cfg.threads)
    venv = SubprocVecEnv([_make_single(worlds) for _ in range(cfg.envs)], start_method="fork")
    model = PPO("MultiInputPolicy", venv, n_steps=cfg.n_steps, batch_size=cfg.minibatch, n_epochs=cfg.epochs,
                learning_rate=cfg.lr, gamma=cfg.gamma, gae_lambda=cfg.gae_lambda, clip_range=cfg.clip,
                max_grad_norm=cfg.max_grad_norm, seed=0, device="cpu", verbose=0,
                policy_kwargs={"features_extractor_class": _sb3_extractor_class(), "net_arch": dict(pi=[64, 64],
                               vf=[64, 64]), "activation_fn": nn.Tanh, "share_features_extractor": True})
    per_iter = cfg.envs * cfg.n_steps
    model.learn(per_iter)  # warm-up iteration
    update_s = [0.0]
    train = model.train

    def timed_train():
        t = time.perf_counter()
        train()
        update_s[0] += time.perf_counter() - t

    model.train = timed_train
    t0 = time.perf_counter()
    model.learn(iterations * per_iter, reset_num_timesteps=False)
    total_s = time.perf_counter() - t0
    venv.close()
    n = iterations * per_iter
    return {"steps_per_s": n / total_s, "update_steps_per_s": n / update_s[0]}


def warm_worlds() -> list:
    """The train worlds with their ground-truth rasters built (cached on each World object)."""
    from gapperc.perception.ground_truth import world_raster
    from gapperc.world import make_world_set

    worlds = make_world_set("train")
    for w in worlds:
        world_raster(w)
    return worlds


def main() -> None:
    from gapperc.learn.online import OnlineConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--workers", type=int, default=OnlineConfig.workers)
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--inference", default=OnlineConfig.inference, help="where gapperc's policy runs during rollouts")
    args = ap.parse_args()
    cfg = OnlineConfig(envs=args.envs, workers=args.workers, inference=args.inference)
    worlds = warm_worlds()
    ours = bench_gapperc(cfg, worlds, args.iterations)
    print(f"gapperc PPO: {ours['steps_per_s']:.0f} env-steps/s end to end, rollout alone "
          f"{ours['rollout_steps_per_s']:.0f} steps/s, update (GAE and PPO epochs) alone "
          f"{ours['update_steps_per_s']:.0f} steps/s ({cfg.envs} envs, {cfg.workers} worker process(es), "
          f"inference in the {cfg.inference})")
    sb3 = bench_sb3(cfg, worlds, args.iterations)
    print(f"stable-baselines3 PPO (SubprocVecEnv of {cfg.envs} single envs): {sb3['steps_per_s']:.0f} env-steps/s, "
          f"update alone {sb3['update_steps_per_s']:.0f} steps/s")
    ratio = ours["steps_per_s"] / sb3["steps_per_s"]
    cap = ours["update_steps_per_s"] / sb3["steps_per_s"]
    print(f"ratio vs SB3: {ratio:.2f} (a rollout that cost nothing would leave the update alone: at most {cap:.2f})")
    print(json.dumps({"bench": "train", "steps_per_s": round(ours["steps_per_s"], 1),
                      "rollout_steps_per_s": round(ours["rollout_steps_per_s"], 1),
                      "update_steps_per_s": round(ours["update_steps_per_s"], 1),
                      "sb3_steps_per_s": round(sb3["steps_per_s"], 1),
                      "sb3_update_steps_per_s": round(sb3["update_steps_per_s"], 1), "ratio_vs_sb3": round(ratio, 2),
                      "ratio_cap_free_rollout": round(cap, 2), "inference": cfg.inference,
                      "envs": cfg.envs, "n_steps": cfg.n_steps, "batch": cfg.minibatch, "epochs": cfg.epochs,
                      "threads": cfg.threads, "numpy": np.__version__}))


if __name__ == "__main__":
    main()

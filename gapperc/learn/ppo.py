"""PPO's arithmetic in one read (CleanRL's layout): generalised advantage estimation, the clipped
surrogate, and one update over a rollout. The loop that collects rollouts is in ``online.py``.

Shapes: a rollout holds T steps of N environments; ``rewards``, ``values``, ``dones`` are (T, N).
``dones[t]`` is 1 where the episode ended after action t (terminated, or truncated with its value
already added to ``rewards[t]``: the bootstrap of a time limit, as stable-baselines3 does it).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from gapperc.learn.networks import OBS_KEYS


def gae(rewards: np.ndarray, values: np.ndarray, dones: np.ndarray, last_value: np.ndarray, *, gamma: float,
        lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Advantages and returns (T, N) float32: δ_t = r_t + γ V_{t+1} (1 - d_t) - V_t,
    A_t = δ_t + γ λ (1 - d_t) A_{t+1}; ``last_value`` (N,) is V of the observation after the last step."""
    T = len(rewards)
    adv = np.zeros_like(rewards, dtype=np.float64)
    running = np.zeros(rewards.shape[1])
    for t in reversed(range(T)):
        next_v = last_value if t == T - 1 else values[t + 1]
        live = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_v * live - values[t]
        running = delta + gamma * lam * live * running
        adv[t] = running
    return adv.astype(np.float32), (adv + values).astype(np.float32)


def clipped_surrogate(new_logp: torch.Tensor, old_logp: torch.Tensor, adv: torch.Tensor, clip: float) -> torch.Tensor:
    """PPO's policy loss: -E[min(ρ A, clip(ρ, 1 - ε, 1 + ε) A)], ρ = exp(new - old)."""
    ratio = (new_logp - old_logp).exp()
    return -torch.min(ratio * adv, ratio.clamp(1 - clip, 1 + clip) * adv).mean()


@dataclass(frozen=True)
class UpdateStats:
    """Means over an update's minibatches."""

    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    clip_fraction: float
    aux_loss: float | None


def update(net, opt, batch: dict, *, epochs: int, minibatch: int, clip: float, vf_coef: float, ent_coef: float,
           max_grad_norm: float, generator: torch.Generator, aux_loss=None, aux_weight: float = 0.0) -> UpdateStats:
    """``epochs`` passes of minibatch SGD over ``batch`` (flat tensors: the observation keys
    (``networks.OBS_KEYS`` present), ``action``,
    ``logp``, ``adv``, ``ret``, and ``aux`` for a net with an auxiliary head). Advantages are normalised
    per minibatch. ``aux_loss(pred, label)`` (the selector's auxiliary regression) is added, weighted."""
    n = len(batch["adv"])
    obs_keys = [k for k in OBS_KEYS if k in batch]
    sums = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clip_fraction": 0.0,
            "aux_loss": 0.0}
    count = 0
    for _ in range(epochs):
        order = torch.randperm(n, generator=generator)
        for s in range(0, n, minibatch):
            idx = order[s:s + minibatch]
            obs = {k: batch[k][idx] for k in obs_keys}
            dist, value, aux = net.dist(obs)
            logp = net.log_prob(dist, batch["action"][idx])
            adv = batch["adv"][idx]
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
            pg = clipped_surrogate(logp, batch["logp"][idx], adv, clip)
            vl = 0.5 * ((value - batch["ret"][idx]) ** 2).mean()
            ent = net.entropy(dist).mean()
            loss = pg + vf_coef * vl - ent_coef * ent
            al = aux_loss(aux, batch["aux"][idx]) if aux is not None else None
            if al is not None:
                loss = loss + aux_weight * al
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), max_grad_norm)
            opt.step()
            with torch.no_grad():
                log_ratio = logp - batch["logp"][idx]
                sums["approx_kl"] += float(((log_ratio.exp() - 1) - log_ratio).mean())
                sums["clip_fraction"] += float(((log_ratio.exp() - 1).abs() > clip).float().mean())
            sums["policy_loss"] += pg.item()
            sums["value_loss"] += vl.item()
            sums["entropy"] += ent.item()
            sums["aux_loss"] += al.item() if al is not None else 0.0
            count += 1
    means = {k: v / count for k, v in sums.items()}
    if getattr(net, "aux_head", None) is None:
        means["aux_loss"] = None
    return UpdateStats(**means)

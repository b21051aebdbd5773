"""Trained policies on disk and in the simulator: ``STEM.pt`` files of the PPO policies, loading
them by kind, and the gap policy as the selection env's gap behaviour."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from gapperc.errors import ConfigError
from gapperc.files import atomic_output
from gapperc.learn.networks import ARCH, OBS_KEYS, POLICIES, SupervisedSelector
from gapperc.learn.checkpoint import build_net, load_weights, read_checkpoint
from gapperc.learn.offline import selector_from

FORMAT = "gapperc.policy/1"


def save_policy(net, path: str | Path, *, train: dict, info: dict) -> Path:
    """``path`` (a ``.pt``): format tag, kind, network config, training config, ``info`` (steps, wall
    time) and weights, written whole through a temporary name."""
    with atomic_output(path) as tmp:
        torch.save({"format": FORMAT, "kind": net.kind, "net": net.config, "train": train, "info": info,
                    "state_dict": net.state_dict()}, tmp)
    return Path(path)


def load_policy(path: str | Path, kind: str | None = None):
    """The policy network in ``path`` (eval mode) and its checkpoint dict (less the weights): a PPO
    policy, or the supervised selector (``train selector --supervised``) behind the same interface.
    ``kind`` (``gap_policy``, ``selector_rl``, ``selector_supervised``) refuses a checkpoint of
    another kind with a ConfigError."""
    role = None if kind is None else "gap_policy" if kind == "gap_policy" else "selector"
    return policy_from(read_checkpoint(path, role=role), path, kind)


def policy_from(ck, path: str | Path, kind: str | None = None):
    """:func:`load_policy` of checkpoint ``ck``, already read from ``path`` (its weights taken out)."""
    if isinstance(ck, dict) and ck.get("arch") == ARCH and ck.get("train", {}).get("mode") == "selector":
        if kind not in (None, SupervisedSelector.kind):
            raise ConfigError(f"{path}: a supervised selector checkpoint, expected a {kind}")
        net = SupervisedSelector(selector_from(ck, path)).eval()
        return net, {"kind": SupervisedSelector.kind, "train": ck["train"]}
    if not isinstance(ck, dict) or ck.get("format") != FORMAT or ck.get("kind") not in POLICIES:
        what = ck.get("arch") or ck.get("kind") if isinstance(ck, dict) else None
        raise ConfigError(f"{path}: not a gapperc policy checkpoint ({what or 'unknown content'}); "
                          f"expected one written by `gapperc train gap-policy` or `train selector --rl`")
    if kind is not None and ck["kind"] != kind:
        raise ConfigError(f"{path}: a {ck['kind']} checkpoint, expected a {kind}")
    net = build_net(POLICIES[ck["kind"]], ck.get("net"), path)
    load_weights(net, ck.pop("state_dict", None), path)
    return net.eval(), ck


def as_tensors(obs: dict, batched: bool = True) -> dict:
    """Observation arrays → tensors (a leading batch axis added unless ``batched``)."""
    return {k: torch.from_numpy(np.ascontiguousarray(v if batched else np.asarray(v)[None])) for k, v in obs.items()}


def _action_dist(net, obs: dict):
    """``net``'s action distribution for one observation (batch of one)."""
    return net.dist(as_tensors({k: obs[k] for k in OBS_KEYS if k in obs}, batched=False))[0]


@torch.no_grad()
def greedy_action(net, obs: dict) -> np.ndarray:
    """The deterministic action of ``net`` for one observation: the gap policy's mean [v, w] clipped
    to [-1, 1], or the selector's τ ∈ {0, 1}."""
    return net.greedy(_action_dist(net, obs))[0].numpy().astype(np.float32).reshape(-1)


def draw(dist, gen: torch.Generator) -> torch.Tensor:
    """An action drawn from a policy's Normal or Bernoulli ``dist`` with the torch generator ``gen``
    (torch's own ``sample`` takes no generator), unclipped."""
    if isinstance(dist, torch.distributions.Normal):
        return dist.mean + dist.stddev * torch.randn(dist.mean.shape, generator=gen)
    return (torch.rand(dist.probs.shape, generator=gen) < dist.probs).float()


@torch.no_grad()
def sampled_action(net, obs: dict, gen) -> np.ndarray:
    """An action drawn from ``net``'s distribution with the torch generator ``gen`` (reproducible
    per seed): the gap policy's Gaussian [v, w] clipped to [-1, 1], or the selector's τ ~ Bernoulli."""
    a = draw(_action_dist(net, obs), gen).clamp(-1, 1)
    return a[0].numpy().astype(np.float32).reshape(-1)


class PolicyController:
    """A trained gap policy as the selection env's gap behaviour: ``f(obs, ctx) -> [v, w]``, from the
    grid and state alone (``ctx`` is privileged and ignored). In a worker process of a vector env it
    runs on one thread, leaving the learner's cores to the learner."""

    def __init__(self, net):
        self.net = net
        self._pid = os.getpid()

    def __call__(self, obs, ctx) -> np.ndarray:
        if os.getpid() != self._pid:
            torch.set_num_threads(1)
            self._pid = os.getpid()
        return greedy_action(self.net, obs)


def gap_behaviour(gap_policy):
    """The selection env's gap behaviour: the trained gap policy in checkpoint ``gap_policy`` (a
    path, or the network already loaded), or the scripted one when None."""
    if gap_policy is None or isinstance(gap_policy, str | os.PathLike) and not str(gap_policy):
        from gapperc.sim.scripted import scripted_gap

        return scripted_gap
    if isinstance(gap_policy, str | os.PathLike):
        gap_policy = load_policy(gap_policy, "gap_policy")[0]
    return PolicyController(gap_policy)

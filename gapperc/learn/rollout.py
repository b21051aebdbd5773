"""Rollouts for the online trainer: ``n_steps`` of a policy in a vector env, with sampled actions.

Two samplers, one buffer (:class:`Rollout`):

- :class:`LearnerSampler` (``inference = "learner"``): the policy runs in the learner process and
  the members are stepped in worker processes, one round trip per step. All members' actions are
  drawn from the learner's generator.
- :class:`WorkerSampler` (``inference = "workers"``): each worker process (or, with ``--backend ray``,
  each Ray actor) holds a copy of the policy next to its share of the members and rolls all
  ``n_steps`` without a round trip; the learner sends the weights once per iteration and gathers the
  buffers. Member ``i``'s actions are drawn from its own generator, seeded from (iteration seed,
  ``i``). On 2 cores the rollout is about 1.5 times as fast (tools/bench_train.py): inference and
  stepping no longer wait on each other.

A truncated episode's reward gets γ V(final observation) added (bootstrapping the time limit), and
``last_value`` is V of the observation after the last step.
"""
from __future__ import annotations

import contextlib
from typing import TYPE_CHECKING

import numpy as np
import torch

from gapperc.learn.networks import POLICIES
from gapperc.learn.policies import as_tensors, draw
from gapperc.learn.policy_eval import derived_seed

if TYPE_CHECKING:
    from gapperc.parallel import Backend


class Rollout:
    """One iteration's (T, N, ...) buffers and the episodes that ended in it (in the order of the
    step they ended at, then member)."""

    def __init__(self, T: int, N: int, obs: dict, act_dim: int):
        self.obs = {k: np.zeros((T, N, *v.shape[1:]), v.dtype) for k, v in obs.items()}
        self.action = np.zeros((T, N, act_dim), np.float32)
        self.logp = np.zeros((T, N), np.float32)
        self.value = np.zeros((T, N), np.float32)
        self.reward = np.zeros((T, N), np.float32)
        self.done = np.zeros((T, N), np.float32)
        self.aux = np.zeros((T, N, 5), np.float32)
        self.last_value = np.zeros(N, np.float32)
        self.episodes: list[dict] = []

    @staticmethod
    def join(parts: list[Rollout]) -> Rollout:
        """The rollouts of consecutive member slices as one, members in order."""
        out = Rollout.__new__(Rollout)
        out.obs = {k: np.concatenate([p.obs[k] for p in parts], axis=1) for k in parts[0].obs}
        for name in ("action", "logp", "value", "reward", "done", "aux"):
            setattr(out, name, np.concatenate([getattr(p, name) for p in parts], axis=1))
        out.last_value = np.concatenate([p.last_value for p in parts])
        out.episodes = sorted((e for p in parts for e in p.episodes), key=lambda e: (e["t"], e["member"]))
        return out


def member_draw(gens: list[torch.Generator]):
    """``sample(dist)`` drawing member ``i``'s action from ``gens[i]`` (a Normal's or a Bernoulli's,
    unclipped): the same draws whichever members share a batch."""
    def sample(dist):
        if isinstance(dist, torch.distributions.Normal):
            noise = torch.stack([torch.randn(dist.mean.shape[1:], generator=g) for g in gens])
            return dist.mean + dist.stddev * noise
        u = torch.stack([torch.rand(dist.probs.shape[1:], generator=g) for g in gens])
        return (u < dist.probs).float()
    return sample


def member_generators(seed: int, members: range) -> list[torch.Generator]:
    """One action generator per member of ``members``, seeded from (iteration ``seed``, member index)."""
    return [torch.Generator().manual_seed(derived_seed(seed, i)) for i in members]


@torch.no_grad()
def roll(net, env, obs: dict, info: dict, n_steps: int, gamma: float, sample, first_member: int = 0) -> Rollout:
    """``n_steps`` steps of ``net`` in vector env ``env`` from its observation ``obs`` (and ``info``),
    actions from ``sample(dist)``; ``first_member`` numbers the episodes' members."""
    N = len(next(iter(obs.values())))
    act_dim = 2 if getattr(net, "kind", "") == "gap_policy" else 1
    buf = Rollout(n_steps, N, obs, act_dim)
    ep_ret, ep_len = np.zeros(N), np.zeros(N, int)
    aux = np.asarray(info["aux"], np.float32) if "aux" in info else None
    for t in range(n_steps):
        for k, v in obs.items():
            buf.obs[k][t] = v
        if aux is not None:
            buf.aux[t] = aux
        dist, value, _ = net.dist(as_tensors(obs))
        action = sample(dist)
        buf.logp[t] = net.log_prob(dist, action).numpy()
        buf.value[t] = value.numpy()
        buf.action[t] = action.numpy().reshape(N, act_dim)
        obs, rew, term, trunc, info = env.step(buf.action[t])
        rew = np.asarray(rew, np.float64)
        ep_ret += rew
        ep_len += 1
        if trunc.any():
            final = info["final_obs"]
            idx = np.flatnonzero(trunc)
            fo = {k: np.stack([final[i][k] for i in idx]) for k in obs}
            rew[idx] += gamma * net.dist(as_tensors(fo))[1].numpy()
        buf.reward[t] = rew
        done = term | trunc
        buf.done[t] = done
        for i in np.flatnonzero(done):
            fi = info["final_info"][i]
            buf.episodes.append({"success": bool(fi["success"]), "return": float(ep_ret[i]), "length": int(ep_len[i]),
                                 "t": t, "member": first_member + int(i)})
            ep_ret[i], ep_len[i] = 0.0, 0
        if "aux" in info:
            aux = np.asarray(info["aux"], np.float32)
    buf.last_value = net.dist(as_tensors(obs))[1].numpy()
    return buf


class LearnerSampler:
    """The policy in this process, the members in ``env`` (any vector env of this package)."""

    def __init__(self, env, n_steps: int, gamma: float):
        self.env, self.n_steps, self.gamma = env, n_steps, gamma

    def collect(self, net, seed: int, gen: torch.Generator) -> Rollout:
        """Reset every member from ``seed`` (member ``i`` from ``seed + i``) and roll."""
        obs, info = self.env.reset(seed=seed)
        return roll(net, self.env, obs, info, self.n_steps, self.gamma, lambda d: draw(d, gen))

    def close(self) -> None:
        self.env.close()


class MemberRoller:
    """``members`` of the vector env next to a copy of the policy: what a rollout worker holds, a
    process of this machine or a Ray actor, so that both roll the same bytes."""

    def __init__(self, members: range, env_cls, worlds, env_kwargs: dict, n_steps: int, gamma: float):
        from gapperc.sim.vector import GapVectorEnv

        torch.set_num_threads(1)
        self.members, self.n_steps, self.gamma, self.net = members, n_steps, gamma, None
        self.env = GapVectorEnv(len(members), env_cls, worlds, **env_kwargs)

    def collect(self, kind: str, config: dict, weights: dict, seed: int) -> Rollout:
        """Reset the members from ``seed`` (member ``i`` from ``seed + i``) and roll the policy of
        ``weights``, member ``i``'s actions drawn from its own generator."""
        if self.net is None:
            self.net = POLICIES[kind](**config).to(memory_format=torch.channels_last).eval()
        self.net.load_state_dict(weights)
        obs, info = self.env.reset(seed=[seed + i for i in self.members])
        return roll(self.net, self.env, obs, info, self.n_steps, self.gamma,
                    member_draw(member_generators(seed, self.members)), self.members.start)

    def close(self) -> None:
        self.env.close()


def _worker(conn, *job) -> None:
    """A :class:`MemberRoller` of ``job`` rolling on request (``sim.vector.start_workers``)."""
    from gapperc.workers import requests

    try:
        roller = MemberRoller(*job)
    except Exception as err:  # reported at the first collect
        roller, failed = None, f"{type(err).__name__}: {err}"
    for _, arg in requests(conn):
        try:
            if roller is None:
                raise RuntimeError(failed)
            conn.send(("ok", roller.collect(*arg)))
        except Exception as err:
            conn.send(("error", f"{type(err).__name__}: {err}"))
    if roller is not None:
        roller.close()
    conn.close()


class WorkerSampler:
    """A copy of the policy in each of ``workers`` rollout workers, each rolling its consecutive share
    of the ``num_envs`` members: processes of this machine (``workers == 1``: this process, with the
    learner's network), or, with a Ray ``backend``, actors on its cluster. The member split alone
    decides the bytes."""

    def __init__(self, num_envs: int, workers: int, n_steps: int, gamma: float, env_cls, worlds, sources: list,
                 backend: Backend | None = None, **env_kwargs):
        from gapperc.sim.vector import GapVectorEnv, member_slices
        from gapperc.workers import start_workers

        self.n_steps, self.gamma, self.num_envs = n_steps, gamma, num_envs
        slices = member_slices(num_envs, workers)
        self.conns, self.procs, self.env, self.actors = [], [], None, []
        self._cluster = contextlib.ExitStack()
        jobs = [(s, env_cls, worlds, {**env_kwargs, "grid_source": sources[s.start:s.stop]}, n_steps, gamma)
                for s in slices]
        if backend is not None and backend.kind == "ray":
            from gapperc.parallel import ray_actors

            self.actors = self._cluster.enter_context(ray_actors(MemberRoller, jobs, backend))
        elif len(slices) == 1:
            self.env = GapVectorEnv(num_envs, env_cls, worlds, grid_source=sources, **env_kwargs)
        else:
            self.conns, self.procs = start_workers(_worker, jobs)

    def collect(self, net, seed: int, gen: torch.Generator | None = None) -> Rollout:
        """Reset every member from ``seed`` (member ``i`` from ``seed + i``) and roll; ``gen`` is not
        used (each member has its own generator)."""
        members = range(self.num_envs)
        if self.env is not None:
            obs, info = self.env.reset(seed=[seed + i for i in members])
            return roll(net, self.env, obs, info, self.n_steps, self.gamma,
                        member_draw(member_generators(seed, members)))
        job = (net.kind, net.config, {k: v.detach() for k, v in net.state_dict().items()}, seed)
        if self.actors:
            from gapperc.parallel import ray_results

            return Rollout.join(ray_results([a.collect.remote(*job) for a in self.actors]))
        for c in self.conns:
            c.send(("collect", job))
        parts = []
        for c in self.conns:
            try:
                status, res = c.recv()
            except EOFError:
                raise RuntimeError("a rollout worker died (killed, or out of memory)") from None
            if status != "ok":
                raise RuntimeError(f"a rollout worker failed: {res}")
            parts.append(res)
        return Rollout.join(parts)

    def close(self) -> None:
        from gapperc.workers import stop_workers

        if self.env is not None:
            self.env.close()
        stop_workers(self.conns, self.procs)
        self._cluster.close()

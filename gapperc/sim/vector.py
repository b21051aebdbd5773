"""N environments stepped in one call, with batched observations and explicit autoreset.

Autoreset mode is ``SAME_STEP``: an episode that ends is reset inside the same ``step``; the
returned observation is the new episode's first, and the last one of the ended episode is in
``infos["final_obs"]`` (with ``infos["final_info"]``), so a learner can bootstrap the value at a
180-step truncation instead of treating it as terminal.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from gapperc.sim.envs import GapBehaviourEnv, _worlds
from gapperc.workers import requests, start_workers, stop_workers
BATCHED = ("gt", "gt+noise")
"""Grid sources whose members a vector env observes in one batch."""


def _objarray(values: list) -> np.ndarray:
    """A 1-D object array of ``values`` (numpy would otherwise look inside them)."""
    out = np.empty(len(values), dtype=object)
    out[:] = values
    return out


def _stack(obs_list: list[dict]) -> dict:
    return {k: np.stack([o[k] for o in obs_list]) for k in obs_list[0]}


def member_sources(grid_source, num_envs: int) -> list:
    """One grid source per member: ``grid_source`` for all, or a list of ``num_envs`` (a mix: domain
    randomisation across the members)."""
    if isinstance(grid_source, (list, tuple)):
        if len(grid_source) != num_envs:
            raise ValueError(f"{len(grid_source)} grid sources for {num_envs} environments")
        return list(grid_source)
    return [grid_source] * num_envs


class GapVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies of ``env_cls`` sharing one world list, stepped in this process; see
    :func:`make_vector_env` to spread them over worker processes. ``grid_source`` may be a list, one
    per member."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, env_cls=GapBehaviourEnv, worlds=None, **env_kwargs):
        worlds = _worlds(worlds)
        sources = member_sources(env_kwargs.pop("grid_source", "gt"), num_envs)
        self._batched = [s in BATCHED if isinstance(s, str) else hasattr(type(s), "observe_many")
                         for s in sources]  # cropped (and corrupted) for all at once
        self.envs = [env_cls(worlds=worlds, grid_provided=b, grid_source=s, **env_kwargs)
                     for s, b in zip(sources, self._batched)]
        self.num_envs = num_envs
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.envs[0].action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)

    def reset(self, *, seed=None, options=None):
        seeds = [None] * self.num_envs if seed is None else (
            [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else list(seed))
        out = [e.reset(seed=s, options=options) for e, s in zip(self.envs, seeds)]
        return _stack([o for o, _ in out]), self._infos([i for _, i in out])

    def step(self, actions):
        actions = np.asarray(actions)
        obs, rew = [], np.zeros(self.num_envs)
        term, trunc = np.zeros(self.num_envs, bool), np.zeros(self.num_envs, bool)
        infos, final_obs, final_info = [], [None] * self.num_envs, [None] * self.num_envs
        stepped = [e.step(a) for e, a in zip(self.envs, actions)]
        self._batch_grids(stepped)
        for i, (e, (o, r, te, tr, info)) in enumerate(zip(self.envs, stepped)):
            rew[i], term[i], trunc[i] = r, te, tr
            if te or tr:
                final_obs[i], final_info[i] = o, info
                o, info = e.reset()
            obs.append(o)
            infos.append(info)
        out = self._infos(infos)
        done = term | trunc
        if done.any():
            out["final_obs"] = _objarray(final_obs)
            out["final_info"] = _objarray(final_info)
            out["_final_obs"] = done
        return _stack(obs), rew, term, trunc, out

    def _batch_grids(self, stepped) -> None:
        """Ground-truth grids of the envs whose grids are provided, one crop per world they share."""
        for kind in set(map(type, (e.source for e, b in zip(self.envs, self._batched) if b))):
            idx = [i for i, b in enumerate(self._batched) if b and type(self.envs[i].source) is kind]
            grids = kind.observe_many([self.envs[i].source for i in idx], [self.envs[i].sim for i in idx])
            for i, g in zip(idx, grids):
                stepped[i][0].update(self.envs[i].provide_grid(g))

    @staticmethod
    def _infos(infos: list[dict]) -> dict:
        """Per-env info dicts → dict of (N,) arrays; a dict value (reward terms) becomes a dict of
        arrays, as gymnasium's vector envs give them."""
        out = {}
        keys = dict.fromkeys(k for i in infos for k in i)
        for k in keys:
            vals = [i.get(k) for i in infos]
            first = next(v for v in vals if v is not None)
            if isinstance(first, dict):  # missing after an autoreset: NaN
                out[k] = {kk: np.array([np.nan if v is None else v[kk] for v in vals]) for kk in first}
            elif any(v is None for v in vals) or isinstance(first, str):
                out[k] = _objarray(vals)
            else:
                out[k] = np.array(vals)
        return out

    def close_extras(self, **kwargs):
        for e in self.envs:
            e.close()


def _merge_infos(parts: list[dict], sizes: list[int]) -> dict:
    """Concatenate the info dicts of sub-batches; keys missing from one are filled (NaN, None)."""
    keys = dict.fromkeys(k for p in parts for k in p)
    out = {}
    for k in keys:
        sub = next((p[k] for p in parts if isinstance(p.get(k), dict)), None)
        arrs = []
        for p, n in zip(parts, sizes):
            if k in p:
                arrs.append(p[k])
            elif sub is not None:
                arrs.append({kk: np.full(n, np.nan) for kk in sub})
            elif k == "_final_obs":
                arrs.append(np.zeros(n, bool))
            else:
                arrs.append(_objarray([None] * n))
        if sub is not None:
            out[k] = {kk: np.concatenate([a[kk] for a in arrs]) for kk in sub}
        elif len({a.shape[1:] for a in arrs}) > 1 or any(a.dtype == object for a in arrs):
            # a key some members lack this step (just reset): one object per member
            out[k] = np.concatenate([_objarray(list(a)) if a.ndim > 1 else a for a in arrs])
        else:
            out[k] = np.concatenate(arrs)
    return out


def member_slices(num_envs: int, workers: int) -> list[range]:
    """Consecutive shares of ``num_envs`` members, one per worker (at most ``num_envs`` workers)."""
    return [range(int(a[0]), int(a[-1]) + 1) for a in np.array_split(np.arange(num_envs), workers) if len(a)]


def _worker(conn, n, env_cls, worlds, env_kwargs):
    """Step ``n`` members on request."""
    env = GapVectorEnv(n, env_cls, worlds, **env_kwargs)
    for cmd, arg in requests(conn):
        if cmd == "step":
            conn.send(env.step(arg))
        elif cmd == "reset":
            conn.send(env.reset(seed=arg[0], options=arg[1]))
    env.close()
    conn.close()


class SubprocGapVectorEnv(gym.vector.VectorEnv):
    """The same contract as :class:`GapVectorEnv`, with the environments split over ``workers``
    processes (one per core), each stepping its share in one call."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, workers: int, env_cls=GapBehaviourEnv, worlds=None, **env_kwargs):
        worlds = _worlds(worlds)
        self.num_envs = num_envs
        sources = member_sources(env_kwargs.pop("grid_source", "gt"), num_envs)
        slices = member_slices(num_envs, workers)
        self.sizes = [len(s) for s in slices]
        self.conns, self.procs = start_workers(_worker, [
            (len(s), env_cls, worlds, {**env_kwargs, "grid_source": sources[s.start:s.stop]}) for s in slices])
        probe = env_cls(worlds=worlds[:1], grid_source=sources[0], **env_kwargs)
        self.single_observation_space, self.single_action_space = probe.observation_space, probe.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)

    def _gather(self):
        res = [c.recv() for c in self.conns]
        return res

    def reset(self, *, seed=None, options=None):
        start = 0
        for c, n in zip(self.conns, self.sizes):
            c.send(("reset", (None if seed is None else [seed + start + i for i in range(n)], options)))
            start += n
        res = self._gather()
        return ({k: np.concatenate([o[k] for o, _ in res]) for k in res[0][0]},
                _merge_infos([i for _, i in res], self.sizes))

    def step(self, actions):
        actions = np.asarray(actions)
        start = 0
        for c, n in zip(self.conns, self.sizes):
            c.send(("step", actions[start:start + n]))
            start += n
        res = self._gather()
        obs = {k: np.concatenate([r[0][k] for r in res]) for k in res[0][0]}
        return (obs, np.concatenate([r[1] for r in res]), np.concatenate([r[2] for r in res]),
                np.concatenate([r[3] for r in res]), _merge_infos([r[4] for r in res], self.sizes))

    def close_extras(self, **kwargs):
        stop_workers(self.conns, self.procs)


def make_vector_env(num_envs: int, *, workers: int = 1, env_cls=GapBehaviourEnv, worlds=None, **env_kwargs):
    """``num_envs`` environments in one process (``workers=1``) or spread over ``workers`` processes."""
    if workers <= 1:
        return GapVectorEnv(num_envs, env_cls, worlds, **env_kwargs)
    return SubprocGapVectorEnv(num_envs, workers, env_cls, worlds, **env_kwargs)

"""gapperc's vector environments as a stable-baselines3 ``VecEnv``, so SB3's algorithms run on them
unchanged.

- ``SAME_STEP`` autoreset maps to SB3's convention: on a done step the returned observation is the
  new episode's, ``infos[i]["terminal_observation"]`` the ended one's last, and
  ``infos[i]["TimeLimit.truncated"]`` is True for a time limit (not a termination), so SB3's PPO adds
  γ V(terminal observation) to that reward instead of treating the time limit as terminal.
- The grid goes out as ``uint8`` in {0, 255} under ``Box(0, 255)``: SB3 treats only such boxes as
  images (NatureCNN, scaled back to {0, 1}); a {0, 1} box would be flattened into an MLP silently.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

GRID_SCALE = 255


def image_space(space: spaces.Dict) -> spaces.Dict:
    """The observation space with the grid as an SB3 image: ``Box(0, 255, (1, 80, 80), uint8)``."""
    grid = space["grid"]
    return spaces.Dict({**space.spaces, "grid": spaces.Box(0, GRID_SCALE, grid.shape, np.uint8)})


def image_obs(obs: dict) -> dict:
    """An observation (single or batched) with the grid's {0, 1} scaled to {0, 255}."""
    return {**obs, "grid": (obs["grid"] * GRID_SCALE).astype(np.uint8)}


class ImageGrid(gym.ObservationWrapper):
    """One gapperc env with its grid as an SB3 image, for SB3's own ``DummyVecEnv`` / ``SubprocVecEnv``."""

    def __init__(self, env):
        super().__init__(env)
        self.observation_space = image_space(env.observation_space)

    def observation(self, obs):
        return image_obs(obs)


class SB3VecEnv(VecEnv):
    """Wraps a gapperc vector env (``gapperc.sim.vector.make_vector_env``) for stable-baselines3."""

    def __init__(self, venv):
        self.venv = venv
        super().__init__(venv.num_envs, image_space(venv.single_observation_space), venv.single_action_space)
        self._actions = None

    def reset(self):
        seeds = self._seeds
        seed = None if all(s is None for s in seeds) else [0 if s is None else int(s) for s in seeds]
        obs, info = self.venv.reset(seed=seed)
        self._reset_seeds()
        self.reset_infos = self._split(info, {})
        return image_obs(obs)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        obs, rew, term, trunc, info = self.venv.step(self._actions)
        done = term | trunc
        infos = self._split(info, info.get("final_info"))
        for i in np.flatnonzero(done):
            final = info["final_info"][i]
            infos[i] = {**final, "terminal_observation": {k: v[0] for k, v in image_obs(
                {k: v[None] for k, v in info["final_obs"][i].items()}).items()},
                "TimeLimit.truncated": bool(trunc[i] and not term[i])}
        return image_obs(obs), np.asarray(rew, np.float32), done, infos

    def _split(self, info: dict, final) -> list[dict]:
        """gymnasium's dict of arrays → SB3's list of per-env dicts (scalars only: SB3 reads ``success``
        and the episode keys)."""
        out = [{} for _ in range(self.num_envs)]
        for k, v in info.items():
            if k.startswith("_") or k in ("final_obs", "final_info") or isinstance(v, dict):
                continue
            for i in range(self.num_envs):
                out[i][k] = v[i]
        for i in range(self.num_envs):
            if "success" in out[i]:
                out[i]["is_success"] = bool(out[i]["success"])
        return out

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name, indices=None):
        envs = getattr(self.venv, "envs", None)
        if envs is None:
            raise AttributeError(f"{attr_name}: the members live in worker processes")
        return [getattr(envs[i], attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name, value, indices=None):
        for i in self._get_indices(indices):
            setattr(self.venv.envs[i], attr_name, value)

    def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
        return [getattr(self.venv.envs[i], method_name)(*method_args, **method_kwargs)
                for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False for _ in self._get_indices(indices)]

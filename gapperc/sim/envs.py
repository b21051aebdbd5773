"""The paper's two environments (gymnasium API).

``GapBehaviourEnv`` — observation ``{"grid": (1, 80, 80) uint8, "state": (5, 7) float32, "command": (2,)
float32}`` (robot state rs_t of the last 5 steps, newest first; the last command applied, normalised
[v, w], zeros after a reset: the drive's lag and acceleration limits keep state that rs_t does not
show); action ``[v, w]`` in [-1, 1] scaled by
``DriveParams.v_max`` (1.0 m/s) and ``w_max`` (1.0 rad/s). It works from the gap's entrance to
its exit, world m2 → m3 (the paper's m1 and m2). Start uniform in a 1.5 m disc centred 1.5 m
before m2, heading within ±1.5 rad of the approach (``DoorwayMeta.approach``: the gap's normal, or
a corridor's axis, along which every start backs off from m2). Target m2, then m3 once within 0.5 m of
m2; success (terminated) on reaching m3 with the whole footprint past the wall's exit face; also
terminated if the robot tips over (roll or pitch beyond 1.2 rad) or the physics diverges
(``RobotSim.diverged``, ``info["diverged"]``; that step's reward 0); truncated after 180 steps of
0.1 s. Reward as docs/paper.md, each term in ``info["reward_terms"]``. ``info["target"]`` names the
world marker (``"m2"``, ``"m3"``).

``BehaviourSelectionEnv`` — observation adds ``"goal": (2,)`` [distance, angle] of the current
goal marker (m1, then m4 once m1 is reached) in base_link; action τ in [0, 1]: τ > 0.5 runs the
gap behaviour (a callable ``f(obs, ctx) -> [v, w]``; the scripted one by default), otherwise the
behaviour stack (``gapperc.sim.behaviours.StackController``: Hybrid A* path follow, decollide,
orientation correction, planning on the grid source's three states so that unknown space costs but
does not block; ``"go_to_goal"`` for a plain controller). Targets m1 → m2 → m3 → m4,
each reached within 0.5 m; reward 1 - τ² while the target is m1 or m4, 1 - (τ - 1)² while m2 or m3. Start
uniform in a 1.5 m disc centred 4.5 m before m2, heading uniform. Success (terminated) on
reaching m4; terminated on tipping over or a diverged physics as above; truncated after 300
steps (30 s). ``info`` carries ``aux`` [w, m2_dist, m2_angle,
m3_dist, m3_angle], ``tau_label`` and, after a step, ``behaviour``: the one that ran (``gap_behaviour``
or the stack's ``path_follow``, ``decollide``, ``orientation_correction``).
"""
from __future__ import annotations

from typing import Callable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from gapperc import robot
from gapperc.errors import ConfigError
from gapperc.grid import GAP_ENTRY, GAP_EXIT, GRID_SIZE, tau_label
from gapperc.sim.conditions import Randomisation, StartConfig
from gapperc.sim.grid_source import GridSource, LidarProfile, make_grid_source
from gapperc.sim.labels import aux_labels, passed_gap, polar, reached, sample_start
from gapperc.sim.model import RobotParams
from gapperc.sim.physics import DriveParams, RobotSim
from gapperc.sim.recovery import Recovery, RecoveryConfig
from gapperc.sim.rewards import gap_reward, gap_reward_terms
from gapperc.sim.scripted import Context, go_to_goal, scripted_gap
from gapperc.world.world import World

TIP_OVER_RAD = 1.2


def _worlds(worlds) -> list[World]:
    if worlds is None or isinstance(worlds, str):
        from gapperc.world import world_set

        return world_set(worlds or "train")
    worlds = list(worlds)
    if not worlds:
        raise ConfigError("no worlds given")
    return worlds


class _Base(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    max_steps = 180

    def __init__(self, worlds=None, grid_source: str | GridSource = "gt", drive: DriveParams = DriveParams(),
                 max_steps: int | None = None, render_mode: str | None = None, grid_provided: bool = False,
                 physics: RobotParams = RobotParams(), start: StartConfig = StartConfig(),
                 randomise: Randomisation | None = None, lidar_profile: str | LidarProfile = "full"):
        """``grid_provided``: a step leaves the grid to :meth:`provide_grid` (a vector env that
        crops its members' ground-truth grids in one batch), the reset still observes it.
        ``physics``, ``drive`` and ``start``: the robot's model, its command path and the start
        distribution (:mod:`gapperc.sim.conditions`); with ``randomise`` each episode draws them (and
        the lidar's noise and odometry) anew. ``lidar_profile``: how much of the lidar a ``lidar``
        grid source simulates (:data:`~gapperc.sim.grid_source.LIDAR_PROFILES`; training only)."""
        self.grid_provided = grid_provided
        self.physics, self.start, self.randomise = physics, start, randomise
        self.worlds = _worlds(worlds)
        self.source = (make_grid_source(grid_source, **({"profile": lidar_profile} if grid_source == "lidar" else {}))
                       if isinstance(grid_source, str) else grid_source)
        self._own_lidar = {k: getattr(self.source, k) for k in ("noise", "odometry") if hasattr(self.source, k)}
        self.drive = drive
        self.max_steps = max_steps or self.max_steps
        self.render_mode = render_mode
        self._sims: dict[int, RobotSim] = {}
        self.observation_space = spaces.Dict({
            "grid": spaces.Box(0, 1, (1, GRID_SIZE, GRID_SIZE), np.uint8),
            "state": spaces.Box(-np.inf, np.inf, (5, 7), np.float32),
            "command": spaces.Box(-1.0, 1.0, (2,), np.float32),
        })

    def _sim(self, i: int) -> RobotSim:
        sim = self._sims.get(i)
        if sim is None or sim.params != self.physics:
            sim = self._sims[i] = RobotSim(self.worlds[i], self.physics, drive=self.drive)
        sim.drive = self.drive
        return sim

    def _randomise(self) -> None:
        """This episode's physics, drive, start, noise and odometry, from its own stream."""
        rng = np.random.default_rng(int(self.np_random.integers(2**63)))
        self.physics, self.drive, self.start, noise, odometry = self.randomise.draw(rng)
        for k, drawn in (("noise", noise), ("odometry", odometry)):
            if k in self._own_lidar:
                setattr(self.source, k, self._own_lidar[k] if drawn is None else drawn)

    def _start(self, seed, options):
        super().reset(seed=seed)
        options = options or {}
        self.world_index = int(options.get("world_index", self.np_random.integers(len(self.worlds))))
        self.world = self.worlds[self.world_index]
        if self.randomise is not None:
            self._randomise()
        self.sim = self._sim(self.world_index)
        pose = options.get("pose")
        self.sim.reset(self._start_pose() if pose is None else np.asarray(pose, float),
                       seed=int(self.np_random.integers(2**31)))
        self.source.reset(self.world, self.sim, self.np_random)
        self.states = np.zeros((5, 7), np.float32)
        self.states[0] = self.sim.robot_state()
        self.steps = 0
        self.target = 0
        self.command = np.zeros(2, np.float32)
        self.grid = self.source.observe(self.sim)

    def _drive(self, action):
        a = np.clip(np.asarray(action, np.float64).reshape(2), -1, 1)
        prev_xy = self.sim.pose2d()[:2]
        self.sim.step(a[0] * self.drive.v_max, a[1] * self.drive.w_max)
        self.command = a.astype(np.float32)
        self.steps += 1
        self.states[1:] = self.states[:-1].copy()
        self.states[0] = self.sim.robot_state()
        if not self.grid_provided:
            self.grid = self.source.observe(self.sim)
        return a, prev_xy

    def provide_grid(self, grid: np.ndarray) -> dict:
        """The grid (80, 80) of the step just taken, when ``grid_provided``; the observation with it."""
        self.grid = grid
        return self._obs()

    def _obs(self) -> dict:
        return {"grid": self.grid[None].astype(np.uint8), "state": self.states.copy(), "command": self.command.copy()}

    def _reached(self, marker: int) -> bool:
        return reached(self.world, self.sim.pose2d(), marker)

    def _tipped(self) -> bool:
        p = self.sim.pose6()
        return bool(abs(p[3]) > TIP_OVER_RAD or abs(p[4]) > TIP_OVER_RAD)

    def render(self):
        from gapperc.render import grid_image

        return grid_image(self.grid)[..., ::-1].copy()


class GapBehaviourEnv(_Base):
    """The gap behaviour (see the module docstring)."""

    def __init__(self, worlds=None, grid_source="gt", success_bonus: float = 0.0, contact_penalty: float = 0.0,
                 recovery: RecoveryConfig | None = None, **kw):
        """``success_bonus``: reward added on the step that gets through (the paper's reward has none).
        ``contact_penalty``: reward taken from every step that touched the world (``RobotSim.touched``:
        walls, jambs, leaves, clutter; not the floor), to ask for clean passes (the paper's has none).
        ``recovery``: the back-off watchdog (:mod:`gapperc.sim.recovery`) as part of the world. When it
        fires, the whole back-off runs inside that one step, its rewards summed, so the agent never
        chooses (or is credited for) an action it did not drive; ``info["backoff_steps"]`` counts them."""
        super().__init__(worlds, grid_source, **kw)
        self.success_bonus, self.contact_penalty = success_bonus, contact_penalty
        self.watchdog = None if recovery is None else Recovery(recovery)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def _start_pose(self):
        st = self.start
        centre = robot.start_pose(self.world.meta.markers, self.world.meta.approach, marker=GAP_ENTRY,
                                  back_m=robot.START_BACK_M - st.closer_m)
        return sample_start(self.world, self.np_random, centre=centre[:2], radius=st.radius_m, heading=float(centre[2]),
                            heading_spread=min(1.5 + st.extra_heading_rad, np.pi))

    def reset(self, *, seed=None, options=None):
        self._start(seed, options)
        self.target = GAP_ENTRY
        if self.watchdog is not None:
            self.watchdog.reset()
        return self._obs(), self._info()

    def _info(self, terms=None, success=False):
        info = {"target": f"m{self.target + 1}", "success": success, "world": self.world.name,
                "pose": self.sim.pose2d().astype(np.float32), "diverged": self.sim.diverged}
        if terms is not None:
            info["reward_terms"] = terms
        return info

    def step(self, action):
        if self.watchdog is None:
            return self._step(action)
        tries = self.watchdog.tries
        out = self._watched_step(action)
        if self.watchdog.tries == tries:
            return out
        reward, n = out[1], 1
        while self.watchdog.backing and not (out[2] or out[3]):
            out = self._watched_step(action)
            reward, n = reward + out[1], n + 1
        return out[0], reward, out[2], out[3], {**out[4], "backoff_steps": n}

    def _watched_step(self, action):
        return self._step(self.watchdog.filter({"state": self.states, "command": self.command}, action))

    def _step(self, action):
        prev_command = self.command
        a, prev_xy = self._drive(action)
        p = self.sim.pose6()
        if self.target == GAP_ENTRY and self._reached(GAP_ENTRY):
            self.target = GAP_EXIT
        tgt = np.asarray(self.world.meta.markers[self.target])[:2]
        terms = gap_reward_terms(prev_xy, p[:2], p[5], tgt, self.states[0, 6], p[3], p[4], a, prev_command,
                                 self.states[0, 0])
        success = self.target == GAP_EXIT and passed_gap(self.world, self.sim.pose2d()) and not self.sim.diverged
        terminated = bool(success or self._tipped() or self.sim.diverged)
        truncated = bool(not terminated and self.steps >= self.max_steps)
        reward = 0.0 if self.sim.diverged else (gap_reward(terms) + self.success_bonus * success
                                                 - self.contact_penalty * self.sim.touched)
        return self._obs(), reward, terminated, truncated, self._info(terms, success)


Controller = Callable[[dict, Context], np.ndarray]
"""A policy as the selection env runs it: ``f(obs, ctx) -> [v, w]`` (the gap behaviour, a plain controller)."""


class BehaviourSelectionEnv(_Base):
    """Behaviour selection (see the module docstring)."""

    max_steps = 300

    def __init__(self, worlds=None, grid_source="gt", gap_behaviour: Controller = scripted_gap,
                 behaviour_stack: Controller | str = "stack", **kw):
        super().__init__(worlds, grid_source, **kw)
        if behaviour_stack == "stack":
            from gapperc.sim.behaviours import StackController

            behaviour_stack = StackController()
        elif behaviour_stack == "go_to_goal":
            behaviour_stack = go_to_goal
        self.gap_behaviour, self.behaviour_stack = gap_behaviour, behaviour_stack
        self.observation_space = spaces.Dict({**self.observation_space.spaces,
                                              "goal": spaces.Box(-np.inf, np.inf, (2,), np.float32)})
        self.action_space = spaces.Box(0.0, 1.0, (1,), np.float32)

    def _start_pose(self):
        st = self.start
        centre = robot.start_pose(self.world.meta.markers, self.world.meta.approach, marker=1, back_m=4.5 - st.closer_m)
        return sample_start(self.world, self.np_random, centre=centre[:2], radius=st.radius_m, heading=0.0,
                            heading_spread=min(np.pi + st.extra_heading_rad, np.pi))

    def _goal_xy(self):
        return np.asarray(self.world.meta.markers[0 if self.target == 0 else 3])[:2]

    def _obs(self):
        return {**super()._obs(), "goal": polar(self.sim.pose2d(), self._goal_xy())}

    def _info(self, extra=None):
        pose = self.sim.pose2d()
        info = {"aux": aux_labels(self.world, pose), "tau_label": tau_label(self.target),
                "target": f"m{self.target + 1}", "world": self.world.name, "pose": pose.astype(np.float32),
                "success": False, "diverged": self.sim.diverged}
        info.update(extra or {})
        return info

    def reset(self, *, seed=None, options=None):
        self._start(seed, options)
        getattr(self.gap_behaviour, "reset", lambda: None)()  # a behaviour with memory starts afresh
        return self._obs(), self._info()

    def step(self, action):
        tau = float(np.clip(np.asarray(action, np.float64).reshape(-1)[0], 0, 1))
        label = tau_label(self.target)
        obs = self._obs()
        ctx = Context(self.world, self.sim.pose2d(), self._goal_xy())
        use_gap = tau > 0.5
        if use_gap:
            a, ran = self.gap_behaviour(obs, ctx), "gap_behaviour"
        else:
            a = self.behaviour_stack({**obs, "states": self.source.states()}, ctx)
            last = getattr(self.behaviour_stack, "last", None)
            ran = last.behaviour if last is not None else "stack"
        a = np.clip(np.asarray(a, np.float64), -1, 1)
        self._drive(a)
        while self.target < 3 and self._reached(self.target):
            self.target += 1
        success = self.target == 3 and self._reached(3) and not self.sim.diverged
        reward = 0.0 if self.sim.diverged else 1.0 - (tau - label) ** 2
        terminated = bool(success or self._tipped() or self.sim.diverged)
        truncated = bool(not terminated and self.steps >= self.max_steps)
        return self._obs(), reward, terminated, truncated, self._info(
            {"success": success, "gap_behaviour": use_gap, "behaviour": ran, "command": a.astype(np.float32)})

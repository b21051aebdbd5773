"""The behaviour stack (the paper's baseline): priority-ordered behaviours, each deciding its own
admissibility; an arbiter runs the highest-priority admissible one and logs every decision.

Priority, highest first: teleoperation (an operator command), orientation correction (extreme roll
or pitch), decollide (fatal cost in the footprint), the learned gap behaviour (plug-in slot,
admissible while τ > 0.5), path follow (Hybrid A* to the goal over the current grid).
Behaviours see the robot-centric grid and the goal in base_link, like the policies.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from gapperc.grid import OCCUPIED, UNKNOWN
from gapperc.sim.planner import Footprint, HybridAStar, PlannerConfig


@dataclass(frozen=True)
class Situation:
    """What the behaviours decide on: ``grid`` (80, 80) 0 free / 1 blocked, ``goal`` (x, y) in
    base_link (None without a goal), ``roll``/``pitch`` (rad), ``operator`` a normalised [v, w]
    command or None, ``tau`` the selection output (None without a selector), ``obs`` the policy
    observation handed to the gap behaviour. ``states`` (80, 80) FREE / OCCUPIED / UNKNOWN, when
    the perception stack gives them: the stack then treats only OCCUPIED as an obstacle and plans
    through UNKNOWN at a cost, as a real stack does; without them every blocked cell is an obstacle."""

    grid: np.ndarray
    goal: np.ndarray | None = None
    roll: float = 0.0
    pitch: float = 0.0
    operator: np.ndarray | None = None
    tau: float | None = None
    obs: dict | None = None
    states: np.ndarray | None = None

    @property
    def occupied(self) -> np.ndarray:
        """(80, 80) bool: the cells the stack must not touch."""
        return self.grid > 0 if self.states is None else self.states == OCCUPIED

    @property
    def unknown(self) -> np.ndarray | None:
        return None if self.states is None else self.states == UNKNOWN


@dataclass(frozen=True)
class Decision:
    """What one behaviour decided this step, and why; ``action`` a normalised [v, w]."""

    behaviour: str
    admissible: bool
    reason: str
    action: np.ndarray | None = None


class Behaviour(Protocol):
    name: str

    def decide(self, s: Situation) -> Decision: ...


class Teleoperation:
    """The operator's joystick: overrides everything while it gives a command."""

    name = "teleop"

    def decide(self, s):
        if s.operator is None:
            return Decision(self.name, False, "no operator command")
        return Decision(self.name, True, "operator command", np.clip(np.asarray(s.operator, float), -1, 1))


@dataclass
class OrientationCorrection:
    """Admissible beyond ``limit`` rad of roll or pitch: back down the slope slowly to level out."""

    limit: float = 0.35
    name: str = "orientation_correction"

    def decide(self, s):
        tilt = max(abs(s.roll), abs(s.pitch))
        if tilt <= self.limit:
            return Decision(self.name, False, f"tilt {tilt:.2f} rad within {self.limit}")
        # nose up (negative pitch in REP-103 is nose up): reverse; nose down: drive on slowly
        v = -0.3 if s.pitch < 0 else 0.3
        return Decision(self.name, True, f"tilt {tilt:.2f} rad beyond {self.limit}", np.array([v, 0.0]))


@dataclass
class Decollide:
    """Admissible when the footprint, grown by the planner's margin, holds fatal cost (blocked cells
    under the robot); moves to the nearest free pose among short moves forward and backward with
    small turns. Sharing the planner's margin means every pose it leaves is one path follow plans from."""

    margin: float = PlannerConfig().margin
    name: str = "decollide"

    def __post_init__(self):
        self.footprint = Footprint(self.margin)
        dd, tt = np.meshgrid(np.linspace(-0.6, 0.6, 13), np.radians(np.arange(-30, 31, 10)), indexing="ij")
        self.cand = np.column_stack([dd.ravel(), tt.ravel()])

    def decide(self, s):
        occ = s.occupied
        if not self.footprint.collides(occ, 0.0, 0.0, 0.0)[0]:
            return Decision(self.name, False, "footprint free")
        d, th = self.cand[:, 0], self.cand[:, 1]
        x, y = d * np.cos(th / 2), d * np.sin(th / 2)
        free = ~self.footprint.collides(occ, x, y, th)
        if not free.any():
            return Decision(self.name, True, "fatal cost in footprint, no free pose nearby", np.zeros(2))
        k = int(np.argmin(np.where(free, np.abs(d) + 0.2 * np.abs(th), np.inf)))
        return Decision(self.name, True, f"fatal cost in footprint, to ({x[k]:.2f}, {y[k]:.2f}, {th[k]:.2f})",
                        np.array([np.sign(d[k]) * 0.3, np.clip((np.sign(d[k]) or 1.0) * 2.0 * th[k], -1, 1)]))


@dataclass
class GapBehaviourSlot:
    """The learned (or scripted) gap behaviour ``policy(obs) -> [v, w]``, admissible while τ > 0.5."""

    policy: Callable[[dict], np.ndarray] | None = None
    name: str = "gap_behaviour"

    def decide(self, s):
        if self.policy is None:
            return Decision(self.name, False, "no gap behaviour plugged in")
        if s.tau is None or s.tau <= 0.5:
            return Decision(self.name, False, f"tau {s.tau} not above 0.5")
        return Decision(self.name, True, f"tau {s.tau:.2f} > 0.5", np.asarray(self.policy(s.obs), float))


@dataclass
class PathFollow:
    """Hybrid A* to the goal over the current grid (replanned every step), followed by pure pursuit.
    Plans only contact-free paths: with no path, the robot stands still."""

    config: PlannerConfig = field(default_factory=PlannerConfig)
    lookahead: float = 0.5
    horizon: float = 2.9
    """Goals farther than this are planned to on the way (the grid reaches 4 m; the robot must fit)."""
    name: str = "path_follow"

    def __post_init__(self):
        self.planner = HybridAStar(self.config)
        self.plan = None
        self._spin = 0.0

    def decide(self, s):
        spin, self._spin = self._spin, 0.0
        if s.goal is None:
            return Decision(self.name, False, "no goal")
        if math.hypot(*s.goal) < self.config.goal_tolerance:
            return Decision(self.name, True, "at goal", np.zeros(2))
        goal = np.asarray(s.goal, float)
        dist = math.hypot(*goal)
        if dist > self.horizon:
            goal = goal * (self.horizon / dist)
        self.plan = self.planner.plan(s.occupied, (float(goal[0]), float(goal[1])), unknown=s.unknown)
        if not self.plan.found:
            return Decision(self.name, True, "no contact-free path", np.zeros(2))
        p = self.plan.poses
        action = np.array(pursuit(p, self.lookahead))
        turning = len(p) > 1 and np.hypot(*p[1, :2]) < 1e-6
        if turning and spin and np.sign(action[1]) != spin:
            action[1] = -action[1]  # go on turning the way it began: replans that flip sides would dither
        self._spin = float(np.sign(action[1])) if turning else 0.0
        return Decision(self.name, True, "turn on the spot" if turning else f"following a {len(p)}-pose path",
                        action)


def pursuit(path: np.ndarray, lookahead: float) -> tuple[float, float]:
    """Pure pursuit of ``path`` (n, 3) poses (x, y, yaw) in base_link, starting at the robot: the
    normalised [v, w] towards the pose ``lookahead`` m along it, turning on the spot where the
    path does. The target stays short of the path's first turn on the spot: cutting across one
    would sweep the robot through cells the plan never checked."""
    p = np.asarray(path, float)
    if len(p) < 2:
        return 0.0, 0.0
    step = np.hypot(*np.diff(p[:, :2], axis=0).T)
    if step[0] < 1e-6:  # the path starts with a turn on the spot
        return 0.0, math.copysign(0.8, p[1, 2])
    s_along = np.cumsum(np.r_[0, step])
    spins = np.flatnonzero(step < 1e-6)
    end = spins[0] if len(spins) else len(p) - 1
    tx, ty, _ = p[min(int(np.searchsorted(s_along, lookahead)), end)]
    backward = p[1, 0] < 0
    ang = math.atan2(ty, tx) if not backward else math.atan2(-ty, -tx)
    v = 0.0 if abs(ang) > 0.6 else (0.6 if not backward else -0.4) * math.cos(ang)
    return float(np.clip(v, -1, 1)), float(np.clip(2.0 * ang, -1, 1))


class Arbiter:
    """Runs the highest-priority admissible behaviour; ``log`` keeps every step's decisions (the
    last ``keep`` steps; None keeps all)."""

    def __init__(self, behaviours: list, keep: int | None = None):
        self.behaviours = behaviours
        self.keep = keep
        self.log: list[list[Decision]] = []

    def step(self, s: Situation) -> Decision:
        decisions, chosen = [], None
        for b in self.behaviours:
            d = b.decide(s)
            decisions.append(d)
            if d.admissible:
                chosen = d
                break
        self.log.append(decisions)
        if self.keep is not None and len(self.log) > self.keep:
            del self.log[: len(self.log) - self.keep]
        return chosen or Decision("idle", True, "nothing admissible", np.zeros(2))

    def running(self) -> list[str]:
        """The behaviour that ran at each step so far."""
        return [next((d.behaviour for d in ds if d.admissible), "idle") for ds in self.log]

    def switches(self) -> int:
        """How often the running behaviour changed (the paper's oscillation count)."""
        names = self.running()
        return sum(a != b for a, b in zip(names, names[1:]))


def behaviour_stack(gap_policy=None, planner: PlannerConfig | None = None) -> Arbiter:
    """The paper's stack in priority order, with the gap behaviour's plug-in slot."""
    planner = planner or PlannerConfig()
    return Arbiter([Teleoperation(), OrientationCorrection(), Decollide(planner.margin), GapBehaviourSlot(gap_policy),
                    PathFollow(planner)])


class StackController:
    """The stack as a ``(obs, ctx) -> [v, w]`` behaviour for :class:`BehaviourSelectionEnv` (its τ <= 0.5
    branch): goal from ``obs["goal"]`` (distance, angle), grid from ``obs["grid"]`` and, when the env
    hands them over, the three states from ``obs["states"]``; tilt from the state. ``last`` is the
    decision of the latest step."""

    def __init__(self, planner: PlannerConfig | None = None):
        planner = planner or PlannerConfig()
        self.arbiter = Arbiter([OrientationCorrection(), Decollide(planner.margin), PathFollow(planner)], keep=1)
        self.last: Decision | None = None

    def __call__(self, obs, ctx=None) -> np.ndarray:
        dist, ang = (float(v) for v in obs["goal"])
        goal = np.array([dist * math.cos(ang), dist * math.sin(ang)])
        state = obs["state"][0]
        self.last = self.arbiter.step(Situation(obs["grid"][0], goal, float(state[1]), float(state[2]), obs=obs,
                                                states=obs.get("states")))
        return self.last.action

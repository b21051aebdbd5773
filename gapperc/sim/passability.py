"""Is a gap passable in the physics? The privileged scripted gap behaviour tries it from before m2;
where a corridor comes in at an angle, it first drives up the corridor to a point on the gap's
axis where the robot can turn on the spot, and turns there."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gapperc import robot
from gapperc.grid import GAP_ENTRY, GAP_EXIT, wrap_angle
from gapperc.sim.labels import passed_gap, sample_start
from gapperc.sim.model import RobotParams
from gapperc.sim.physics import RobotSim
from gapperc.sim.scripted import Context, scripted_gap
from gapperc.world.world import World


@dataclass(frozen=True, eq=False)
class GapAttempt:
    """How one attempt went: ``success`` (m3 reached, footprint past the wall), ``steps`` of 0.1 s,
    the final ``pose`` (3,) and ``contact_steps``, the steps with contact between the robot and the world."""

    success: bool
    steps: int
    pose: np.ndarray
    contact_steps: int


PIVOT_CLEARANCE_M = float(np.hypot(robot.LENGTH_M, robot.WIDTH_M) / 2 + 0.05)
"""How far a pivot point keeps from the wall's face: the footprint's half diagonal and 5 cm."""
STRAIGHT_RAD = 0.35
"""A corridor this close to the gap's normal needs no pivot: the scripted behaviour steers in."""


def pivot_waypoints(world: World) -> list[np.ndarray]:
    """Where the privileged manoeuvre drives before the gap's axis, (k, 2) map xy: the point of the
    corridor's centre line nearest the pivot, then the pivot, a point on the gap's axis at least
    :data:`PIVOT_CLEARANCE_M` before the wall's face (where the centre line crosses the axis, if
    that is far enough). Empty for a world without a corridor, or with one nearly along the normal."""
    m = world.meta
    walls = {p.name: np.asarray(p.transform, float)[:2, 3] for p in world.parts if p.name.startswith("corridor_")}
    d, n = m.approach[:2], np.asarray(m.normal, float)[:2]
    if len(walls) != 2 or np.arccos(np.clip(d @ n, -1, 1)) < STRAIGHT_RAD:
        return []
    q = np.array([-d[1], d[0]])
    mid = (walls["corridor_near"] + walls["corridor_far"]) / 2  # on the centre line
    c = np.asarray(m.gap_centre, float)[:2]
    crossing = ((c - mid) @ q) / (n @ q) - m.wall_thickness / 2  # the centre line meets the axis this far out
    pivot = c - n * (m.wall_thickness / 2 + max(crossing, PIVOT_CLEARANCE_M))
    foot = pivot - q * ((pivot - mid) @ q)
    return [foot, pivot] if np.hypot(*(pivot - foot)) > 0.05 else [pivot]


class PrivilegedManoeuvre:
    """The privileged gap behaviour with the world in hand: through :func:`pivot_waypoints` in
    turn (turning on the spot to face each, or to put its back to it when it lies behind, then
    driving at it, slowing within 0.35 m), a turn on the spot at the last to face along the gap's
    normal, then the scripted gap behaviour. Call with the true pose (3,); returns a normalised [v, w]."""

    def __init__(self, world: World):
        self.world, self.waypoints, self.k = world, pivot_waypoints(world), 0
        self.aligned = not self.waypoints
        self.goal = np.asarray(world.meta.markers[GAP_EXIT])[:2]
        n = np.asarray(world.meta.normal, float)
        self.heading = float(np.arctan2(n[1], n[0]))

    def __call__(self, pose: np.ndarray) -> np.ndarray:
        while self.k < len(self.waypoints) and self._reached(pose):
            self.k += 1
        if self.k < len(self.waypoints):
            to = self.waypoints[self.k] - pose[:2]
            err = wrap_angle(np.arctan2(to[1], to[0]) - pose[2])
            back = abs(err) > np.pi / 2  # behind: reverse to it rather than turn round in the corridor
            err = wrap_angle(err + np.pi) if back else err
            if abs(err) > 0.3:
                return _turn(err)
            v = np.clip(np.hypot(*to), 0.05, 0.35) * (-1 if back else 1)
            return np.clip(np.array([v, 2.0 * err]), -1, 1)
        if not self.aligned:
            err = wrap_angle(self.heading - pose[2])
            if abs(err) > 0.03:
                return _turn(err)
            self.aligned = True
        return scripted_gap(None, Context(self.world, pose, self.goal))

    def _reached(self, pose: np.ndarray) -> bool:
        """Within 10 cm of the current waypoint (of the pivot, the last: 3 cm)."""
        to = self.waypoints[self.k] - pose[:2]
        last = self.k == len(self.waypoints) - 1
        return bool(np.hypot(*to) < (0.03 if last else 0.1))


def _turn(err: float) -> np.ndarray:
    """A turn on the spot towards a heading ``err`` rad away, at most 0.6 of full yaw rate."""
    return np.array([0.0, np.clip(2.0 * err, -0.6, 0.6)])


def attempt_gap(world: World, *, seed: int = 0, max_steps: int = 300, start=None,
                physics: RobotParams = RobotParams()) -> GapAttempt:
    """Drive the privileged manoeuvre from a start pose (default: the gap behaviour's start
    distribution, drawn from ``seed``) until the robot reaches m3, the exit marker, with its whole
    footprint past the wall, or ``max_steps`` of 0.1 s pass. Returns success, steps, final pose, contacts."""
    rng = np.random.default_rng(seed)
    if start is None:
        centre = certify_start(world)
        start = sample_start(world, rng, centre=centre[:2], radius=1.5, heading=float(centre[2]), heading_spread=1.5)
    sim = RobotSim(world, physics, seed=seed)
    sim.reset(start)
    drive = PrivilegedManoeuvre(world)
    touched = 0
    for step in range(1, max_steps + 1):
        a = drive(sim.pose2d())
        sim.step(a[0] * sim.drive.v_max, a[1] * sim.drive.w_max)
        touched += sim.touched
        if sim.diverged:
            break
        if passed_gap(world, sim.pose2d()):
            return GapAttempt(True, step, sim.pose2d(), int(touched))
    return GapAttempt(False, max_steps, sim.pose2d(), int(touched))


def success_rate(worlds: list[World], *, seed: int = 0, max_steps: int = 300) -> float:
    """Fraction of ``worlds`` the scripted behaviour passes, one attempt each."""
    return float(np.mean([attempt_gap(w, seed=seed + i, max_steps=max_steps).success for i, w in enumerate(worlds)]))


def certify(world: World, *, max_steps: int = 300, physics: RobotParams = RobotParams()) -> bool:
    """Whether the privileged manoeuvre, started 1.5 m before m2 on the approach (the gap's axis, or
    a corridor's) and facing along it, drives the robot through in the physics (pushing leaves as it
    must). A world it fails is not proven impassable: a cleverer manoeuvre may pass it."""
    return world.meta.passable and attempt_gap(world, start=certify_start(world), max_steps=max_steps,
                                               physics=physics).success


def certify_start(world: World) -> np.ndarray:
    """Where :func:`certify` starts, (3,) x, y, yaw: 1.5 m before m2 on the approach, facing along it."""
    return robot.start_pose(world.meta.markers, world.meta.approach, marker=GAP_ENTRY)

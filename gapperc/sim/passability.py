"""Is a gap passable in the physics? The scripted gap behaviour tries it from before m2."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gapperc import robot
from gapperc.grid import GAP_ENTRY, GAP_EXIT
from gapperc.sim.labels import passed_gap, sample_start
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


def attempt_gap(world: World, *, seed: int = 0, max_steps: int = 300, start=None) -> GapAttempt:
    """Drive the scripted behaviour from a start pose (default: the gap behaviour's start
    distribution, drawn from ``seed``) until the robot reaches m3, the exit marker, with its whole
    footprint past the wall, or ``max_steps`` of 0.1 s pass. Returns success, steps, final pose, contacts."""
    rng = np.random.default_rng(seed)
    if start is None:
        centre = robot.start_pose(world.meta.markers, world.meta.normal, marker=GAP_ENTRY)
        start = sample_start(world, rng, centre=centre[:2], radius=1.5, heading=float(centre[2]), heading_spread=1.5)
    sim = RobotSim(world, seed=seed)
    sim.reset(start)
    m3 = np.asarray(world.meta.markers[GAP_EXIT])[:2]
    touched = 0
    for step in range(1, max_steps + 1):
        a = scripted_gap(None, Context(world, sim.pose2d(), m3))
        sim.step(a[0] * sim.drive.v_max, a[1] * sim.drive.w_max)
        touched += sim.touched
        if passed_gap(world, sim.pose2d()):
            return GapAttempt(True, step, sim.pose2d(), int(touched))
    return GapAttempt(False, max_steps, sim.pose2d(), int(touched))


def success_rate(worlds: list[World], *, seed: int = 0, max_steps: int = 300) -> float:
    """Fraction of ``worlds`` the scripted behaviour passes, one attempt each."""
    return float(np.mean([attempt_gap(w, seed=seed + i, max_steps=max_steps).success for i, w in enumerate(worlds)]))


def certify(world: World, *, max_steps: int = 300) -> bool:
    """Whether the privileged scripted gap behaviour, started on the gap's axis 1.5 m before m2 and
    facing it, drives the robot through in the physics (pushing leaves as it must). A world it
    fails is not proven impassable: a cleverer manoeuvre may pass it."""
    start = robot.start_pose(world.meta.markers, world.meta.normal, marker=GAP_ENTRY)
    return world.meta.passable and attempt_gap(world, start=start, max_steps=max_steps).success

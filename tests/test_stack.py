"""The behaviour stack: Hybrid A* against exact footprint geometry, behaviours in the physics,
the arbiter's priorities."""
from __future__ import annotations

import numpy as np
import pytest
import shapely

from gapperc import robot
from gapperc.grid import CELL_X, CELL_Y
from gapperc.perception import ground_truth_grids
from gapperc.sim.behaviours import (Arbiter, Decision, Decollide, GapBehaviourSlot, OrientationCorrection, PathFollow,
                                    Situation, Teleoperation, behaviour_stack)
from gapperc.sim.physics import RobotSim
from gapperc.sim.planner import HybridAStar, PlannerConfig
from helpers import box_world


def occupied_boxes(occ):
    r, c = np.nonzero(occ)
    x, y = CELL_X[r], CELL_Y[c]
    return shapely.box(x - 0.05, y - 0.05, x + 0.05, y + 0.05)


def footprint_poly(x, y, th, margin=0.0):
    hl, hw = robot.LENGTH_M / 2 + margin, robot.WIDTH_M / 2 + margin
    corners = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
    c, s = np.cos(th), np.sin(th)
    return shapely.Polygon(corners @ np.array([[c, s], [-s, c]]) + [x, y])


def test_path_around_obstacle_respects_footprint():
    occ = np.zeros((80, 80), np.uint8)
    occ[20:28, 30:50] = 1  # a 0.8 x 2 m block 1.2 m ahead
    cfg = PlannerConfig()
    plan = HybridAStar(cfg).plan(occ, (3.5, 0.0))
    assert plan.found and np.hypot(plan.poses[-1, 0] - 3.5, plan.poses[-1, 1]) < cfg.goal_tolerance
    obstacles = shapely.union_all(occupied_boxes(occ))
    for x, y, th in plan.poses:
        assert not footprint_poly(x, y, th, cfg.margin * 0.99).intersects(obstacles)
    assert np.abs(plan.poses[:, 1]).max() > 1.0  # it went round


@pytest.mark.parametrize("margin", [0.001, 0.02, 0.05])
def test_no_path_through_gap_narrower_than_inflated_robot(margin):
    occ = np.zeros((80, 80), np.uint8)
    occ[18:21, :] = 1
    occ[18:21, 36:44] = 0  # an 0.80 m opening 2 m ahead
    assert not HybridAStar(PlannerConfig(margin=margin)).plan(occ, (3.5, 0.0)).found
    occ[18:21, 35:45] = 0  # 1.0 m: the robot fits
    plan = HybridAStar(PlannerConfig(margin=margin)).plan(occ, (3.5, 0.0))
    assert plan.found
    walls = shapely.union_all(occupied_boxes(occ))
    assert all(not footprint_poly(x, y, th, margin * 0.99).intersects(walls) for x, y, th in plan.poses)


def drive(world, start, goal, steps=200, arbiter=None):
    sim = RobotSim(world)
    sim.reset(start)
    arb = arbiter or behaviour_stack()
    for _ in range(steps):
        p = sim.pose2d()
        d = np.asarray(goal) - p[:2]
        c, s = np.cos(p[2]), np.sin(p[2])
        local = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
        if np.hypot(*d) < 0.35:
            return sim, arb, True
        dec = arb.step(Situation(ground_truth_grids(world, p[None])[0], local))
        sim.step(dec.action[0] * sim.drive.v_max, dec.action[1] * sim.drive.w_max)
    return sim, arb, False


def test_stack_drives_to_goal_in_open_world():
    w = box_world([((1.5, -0.6, 0), (2.0, 0.6, 0.5))])
    sim, arb, reached = drive(w, (0.0, 0.0, 0.0), (4.0, 0.0))
    assert reached
    assert "path_follow" in arb.running()


def test_stack_never_tries_a_gap_narrower_than_it_looks():
    from gapperc.world import DoorwayConfig, make_doorway

    w = make_doorway(DoorwayConfig(width=(0.80, 0.80)), seed=0, door_type="plain")
    m2, m4 = np.asarray(w.meta.markers[1]), np.asarray(w.meta.markers[3])
    sim, arb, reached = drive(w, (m2[0] - 0.5, m2[1], 0.0), m4[:2], steps=60)
    assert not reached and sim.pose2d()[0] < 0  # stays before the wall
    assert any(d.reason == "no contact-free path" for ds in arb.log for d in ds)


def test_decollide_fires_in_contact_and_frees_the_footprint():
    wall_x = 0.6  # the wall overlaps the robot's front (it reaches 0.7 m)
    w = box_world([((wall_x, -3, 0), (wall_x + 0.2, 3, 2.5))])
    sim = RobotSim(w)
    sim.reset((0.0, 0.0, 0.0))
    arb = Arbiter([Decollide()])
    fired = False
    for _ in range(30):
        p = sim.pose2d()
        dec = arb.step(Situation(ground_truth_grids(w, p[None])[0]))
        fired |= dec.behaviour == "decollide" and dec.admissible and dec.reason.startswith("fatal")
        if dec.behaviour == "idle":
            break
        sim.step(dec.action[0], dec.action[1])
    assert fired
    assert not Decollide().decide(Situation(ground_truth_grids(w, sim.pose2d()[None])[0])).admissible
    assert sim.pose2d()[0] + robot.LENGTH_M / 2 < wall_x


def test_arbiter_priorities():
    free = np.zeros((80, 80), np.uint8)
    blocked = free.copy()
    blocked[38:42, 38:42] = 1
    arb = behaviour_stack(gap_policy=lambda obs: np.array([0.2, 0.0]))
    cases = [
        (Situation(free, np.array([2.0, 0.0])), "path_follow"),
        (Situation(free, np.array([2.0, 0.0]), tau=0.8), "gap_behaviour"),
        (Situation(free, np.array([2.0, 0.0]), tau=0.3), "path_follow"),
        (Situation(blocked, np.array([2.0, 0.0]), tau=0.8), "decollide"),
        (Situation(blocked, np.array([2.0, 0.0]), pitch=-0.5, tau=0.8), "orientation_correction"),
        (Situation(blocked, np.array([2.0, 0.0]), pitch=-0.5, operator=np.array([0.1, 0.0])), "teleop"),
        (Situation(free), "idle"),
    ]
    for s, expected in cases:
        assert arb.step(s).behaviour == expected
    # every behaviour says what it decided and why
    assert all(isinstance(d, Decision) and d.reason for ds in arb.log for d in ds)
    names = [e for _, e in cases]
    assert arb.switches() == sum(a != b for a, b in zip(names, names[1:]))
    assert OrientationCorrection().decide(Situation(free, pitch=-0.5)).action[0] < 0
    assert Teleoperation().decide(Situation(free)).admissible is False
    assert GapBehaviourSlot().decide(Situation(free, tau=0.9)).admissible is False
    assert PathFollow().decide(Situation(free)).admissible is False


def test_pursuit_drives_the_plan_up_to_its_first_turn_on_the_spot():
    """A plan that arcs 0.2 m, turns on the spot, then arcs on (the kind Hybrid A* gives beside a
    door leaf): pure pursuit drives the first arc instead of spinning towards a target behind the
    turn, which sweeps the robot through cells the plan never checked."""
    from gapperc.sim.behaviours import pursuit

    arc_then_spin = np.array([[0, 0, 0], [0.2, -0.03, -0.3], [0.2, -0.03, -0.56], [0.35, -0.16, -0.86],
                              [0.45, -0.33, -1.16], [0.5, -0.52, -1.46]])
    v, w = pursuit(arc_then_spin, 0.5)
    bearing = np.arctan2(-0.03, 0.2)  # of the last pose before the turn
    assert v > 0.5 and w == pytest.approx(2 * bearing)
    v, w = pursuit(arc_then_spin[1:] - [0.2, -0.03, 0], 0.5)  # at the turn: turn, do not drive
    assert v == 0 and w < 0
    straight = np.column_stack([np.linspace(0, 1, 6), np.zeros(6), np.zeros(6)])
    assert pursuit(straight, 0.5) == (pytest.approx(0.6), 0.0)
    assert pursuit(straight * [-1, 1, 1], 0.5)[0] < 0  # a reversing plan reverses

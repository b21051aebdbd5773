"""Corridors that lead to the door at 0–90°: their walls where their parameters say (rays cast with
open3d), the approach and the start distributions down the corridor, the privileged manoeuvre
that certifies them (and fails where the robot cannot turn), and a physics that blows up ending the
episode instead of going on from wherever MuJoCo put the robot."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from gapperc import robot
from gapperc.grid import GAP_ENTRY
from gapperc.sim import BehaviourSelectionEnv, GapBehaviourEnv, RobotSim
from gapperc.sim.labels import footprint_free
from gapperc.sim.passability import PIVOT_CLEARANCE_M, attempt_gap, certify, certify_start, pivot_waypoints
from gapperc.world import DoorwayConfig, make_doorway, make_world_set
from gapperc.world.sets import CORRIDOR
from test_building import cast

PLAIN = DoorwayConfig(**{**CORRIDOR, "architrave_p": 0.0})


def corridor_world(angle_deg: float, width: float | None = None, seed: int = 3, door_type: str = "plain"):
    kw = {"corridor_angle_deg": (angle_deg, angle_deg)}
    if width is not None:
        kw["corridor_width"] = (width, width)
    return make_doorway(PLAIN.replace(**kw), seed=seed, door_type=door_type)


def axes(w):
    """The corridor's travel direction d and its normal q towards the near wall, (2,) each."""
    c = w.meta.params["corridor"]
    a, s = c["angle"], c["side"]
    return np.array([np.cos(a), s * np.sin(a)]), np.array([np.sin(a), -s * np.cos(a)])


@pytest.mark.parametrize("angle", [0.0, 30.0, 60.0, 85.0])
def test_the_corridor_is_its_width_wide_and_leads_to_the_door_at_its_angle(angle):
    w = corridor_world(angle)
    m, c = w.meta, w.meta.params["corridor"]
    d, q = axes(w)
    assert np.degrees(np.arccos(m.approach[:2] @ np.asarray(m.normal)[:2])) == pytest.approx(angle, abs=1e-6)
    np.testing.assert_allclose(m.approach[:2], d, atol=1e-12)
    # across the corridor 3 m back from m2 along it: from one wall to the other
    p = np.asarray(m.markers[1])[:2] - 3.0 * d
    hits = cast(w, [(*p, 1.0)] * 2, [(*q, 0.0), (*-q, 0.0)])
    assert hits.sum() == pytest.approx(c["width"], abs=2e-3)


def test_the_near_wall_ends_its_gap_beside_the_opening():
    """Just before the entrance face, from the gap's centre along the face towards where the
    corridor comes from: the opening's half, then ``gap`` of bare face, then the near wall."""
    w = corridor_world(45.0)
    m, c = w.meta, w.meta.params["corridor"]
    x, yc = -m.wall_thickness / 2 - 0.002, m.gap_centre[1]
    along = cast(w, [(x, yc, 1.0)], [(0.0, -c["side"], 0.0)])[0]
    assert along == pytest.approx(m.params["hole_width"] / 2 + c["gap"], abs=5e-3)


@pytest.mark.parametrize("angle", [10.0, 50.0, 89.0])
def test_starts_lie_down_the_corridor_and_are_free(angle):
    """Both environments start down the corridor (within its walls, footprint free), facing along it
    at the gap behaviour's start, and m1 lies 1.5 m up the corridor from m2."""
    w = corridor_world(angle, width=2.0)
    d, q = axes(w)
    m2 = np.asarray(w.meta.markers[1])[:2]
    np.testing.assert_allclose(np.asarray(w.meta.markers[0])[:2], m2 - 1.5 * d, atol=1e-9)
    near = next(p for p in w.parts if p.name == "corridor_near")
    far = next(p for p in w.parts if p.name == "corridor_far")
    mid = (np.asarray(near.transform)[:2, 3] + np.asarray(far.transform)[:2, 3]) / 2
    start = robot.start_pose(w.meta.markers, w.meta.approach, marker=GAP_ENTRY)
    assert start[2] == pytest.approx(np.arctan2(d[1], d[0]))
    for env in (GapBehaviourEnv([w]), BehaviourSelectionEnv([w], behaviour_stack="go_to_goal")):
        for seed in range(8):
            env.reset(seed=seed)
            pose = env.sim.pose2d()
            assert footprint_free(w, pose)
            assert abs((pose[:2] - mid) @ q) < 1.0 - robot.WIDTH_M / 2 + 1e-6  # within the 2 m corridor
            assert (pose[:2] - m2) @ d < 0  # before the door, down the corridor


def test_the_pivot_is_on_the_gap_axis_clear_of_the_face():
    for angle in (40.0, 70.0, 89.0):
        w = corridor_world(angle)
        m = w.meta
        pivot = pivot_waypoints(w)[-1]
        rel = pivot - np.asarray(m.gap_centre)[:2]
        n = np.asarray(m.normal)[:2]
        assert abs(rel @ np.array([-n[1], n[0]])) < 1e-9
        assert -rel @ n - m.wall_thickness / 2 >= PIVOT_CLEARANCE_M - 1e-9
    assert pivot_waypoints(corridor_world(5.0)) == [] and pivot_waypoints(make_doorway(seed=1)) == []


def test_the_privileged_manoeuvre_turns_into_a_side_door_and_fails_where_it_cannot_turn():
    """A door in the side wall of a 2 m corridor: turned into and passed. In 1.5 m the robot (1.60 m
    across its diagonal) cannot turn on the spot: not certified."""
    assert certify(corridor_world(89.0, width=2.0))
    r = attempt_gap(corridor_world(89.0, width=1.5), start=None)
    assert not r.success and not certify(corridor_world(89.0, width=1.5))


@pytest.mark.slow
def test_the_corridor_set_spans_0_to_90_degrees_and_is_passable_where_certified():
    """Every world the privileged manoeuvre passes is marked passable, and every other one not."""
    worlds = make_world_set("corridor")
    angles = np.degrees([w.meta.params["corridor"]["angle"] for w in worlds])
    assert len(worlds) == 100 and angles.min() < 5 and angles.max() > 85
    assert {w.meta.door_type for w in worlds} == {"plain", "single", "double", "frame", "threshold"}
    assert not any("side_obstacle" in w.meta.params or "shut_leaf" in w.meta.params for w in worlds)
    assert not any(p.kind == "clutter" and np.asarray(p.transform)[0, 3] < 0 for w in worlds for p in w.parts)
    assert [attempt_gap(w, start=certify_start(w)).success for w in worlds] == [w.meta.passable for w in worlds]
    assert sum(w.meta.passable for w in worlds) >= 95


def test_a_blown_up_physics_is_caught_and_ends_the_episode_unsuccessful(tmp_path, monkeypatch, caplog):
    """MuJoCo resets the state when an acceleration is not finite; a huge velocity throws the robot
    across the room in one step. Either way ``diverged`` holds, and the episode ends there, with no
    success and no reward, even where MuJoCo left the robot. MuJoCo's warning is a log record, not
    a MUJOCO_LOG.TXT in the working directory."""
    monkeypatch.chdir(tmp_path)
    w = corridor_world(30.0)
    for kick in (np.nan, 400.0):
        sim = RobotSim(w)
        sim.reset(robot.start_pose(w.meta.markers, w.meta.approach, marker=GAP_ENTRY))
        sim.step(0.3, 0.0)
        assert not sim.diverged
        sim.data.qvel[0] = kick
        sim.step(0.3, 0.0)
        assert sim.diverged
        warned = sim.data.warning[mujoco.mjtWarning.mjWARN_BADQVEL].number > 0  # MuJoCo reset the state
        assert warned == bool(np.isnan(kick))
        sim.reset(robot.start_pose(w.meta.markers, w.meta.approach))
        assert not sim.diverged
    env = GapBehaviourEnv([w])
    env.reset(seed=0)
    env.sim.data.qvel[0] = np.nan
    _, reward, terminated, truncated, info = env.step(np.array([0.5, 0.0]))
    assert terminated and not truncated and not info["success"] and info["diverged"] and reward == 0.0
    assert any("MuJoCo: Nan, Inf or huge value in QVEL" in r.getMessage() for r in caplog.records)
    assert not list(tmp_path.iterdir())

"""Track physics from the contact, against mechanics worked out by hand: no load no traction, a gap
narrower than the hull holds it, steady contact forces stay bounded, and turning on the spot draws
the traction the skid-steer moment predicts. Each test also runs the legacy model (fixed traction)
where that model fails it, so the test shows it can fail."""
from __future__ import annotations

import numpy as np
import pytest

from gapperc import robot
from gapperc.sim.physics import PHYSICS_PRESETS, RobotSim
from helpers import box_world

WALL_X = 0.0
"""Entry face of the test wall, m (the robot starts 1.5 m before it, facing +x)."""


def gap_world(width: float):
    """A 0.2 m thick wall across x = 0 with one opening ``width`` m wide, centred on y = 0."""
    half = width / 2
    return box_world([((WALL_X, half, 0), (WALL_X + 0.2, 4, 2.5)), ((WALL_X, -4, 0), (WALL_X + 0.2, -half, 2.5))])


def drive(sim: RobotSim, v: float, w: float, seconds: float):
    """Command (v, w) for ``seconds``; each step's x, y and largest single contact force on the hull."""
    out = []
    for _ in range(int(round(seconds / 0.1))):
        sim.step(v, w)
        x, y, _ = sim.pose2d()
        out.append((x, y, sim.contact_report()[2]))
    return np.array(out)


@pytest.mark.parametrize("physics", ["nominal", "legacy"])
def test_a_lifted_robot_cannot_accelerate(physics):
    """Held 0.3 m above the floor (no gravity, so it stays there), a full command for 2 s: nothing
    under the tracks, so no traction. The legacy model pushes it to over 1 m/s."""
    sim = RobotSim(box_world([]), PHYSICS_PRESETS[physics])
    sim.model.opt.gravity[:] = 0
    sim.reset((0.0, 0.0, 0.0))
    sim.data.qpos[sim._qadr + 2] = 0.3
    drive(sim, 1.0, 0.0, 2.0)
    speed = float(np.linalg.norm(sim.data.qvel[sim._dadr:sim._dadr + 2]))
    assert sim.track_loads().sum() < 1e-3
    if physics == "legacy":
        assert speed > 1.0
    else:
        assert speed < 0.01 and np.allclose(sim.limits.traction, 0)


@pytest.mark.parametrize("physics", ["nominal", "legacy"])
def test_a_gap_half_a_centimetre_too_narrow_never_lets_the_robot_through(physics):
    """Full speed for 30 s at an opening 0.5 cm narrower than the hull: the nose squeezes a little
    into the opening and stays there, with a bounded force on it (the legacy model's wedge shows a
    steady 230 kN)."""
    sim = RobotSim(gap_world(robot.WIDTH_M - 0.005), PHYSICS_PRESETS[physics])
    sim.reset((WALL_X - robot.LENGTH_M / 2 - 0.8, 0.0, 0.0))
    track = drive(sim, 1.0, 0.0, 30.0)
    front = track[:, 0] + robot.LENGTH_M / 2
    steady = track[-100:, 2].max()
    if physics == "legacy":
        assert steady > 20e3
        return
    assert front.max() < WALL_X + 0.05 and abs(track[-1, 0] - track[-100, 0]) < 0.001
    assert 100 < steady < 20e3, steady  # pressed against the wall, not at an exploding force


@pytest.mark.parametrize("physics", ["nominal", "legacy"])
def test_a_wedged_robot_creeps_at_most_a_centimetre_a_second(physics):
    """Placed half-way into an opening 0.5 cm narrower than itself (2.5 mm of squeeze a side) and
    driven at full command for 10 s: friction at the wall's μ holds it (at least 2 x 0.6 x the squeeze
    force against 2 x 0.9 x 441 N of traction); the legacy model's pyramidal cone lets it slide."""
    sim = RobotSim(gap_world(robot.WIDTH_M - 0.005), PHYSICS_PRESETS[physics])
    sim.reset((WALL_X + 0.1, 0.0, 0.0))
    track = drive(sim, 1.0, 0.0, 10.0)
    creep = (track[-1, 0] - track[-51, 0]) / 5.0
    steady = track[-50:, 2].max()
    if physics == "legacy":
        assert steady > 20e3
        return
    assert abs(creep) <= 0.01, creep
    assert steady < 20e3, steady


def test_a_robot_pushing_a_wall_slips_its_tracks_at_the_traction_limit():
    """Against a wall at full command: the robot stops, each track spins about 1 m/s faster than the
    ground moves, and its force is the traction μ_long × its load (at least the weight: the wall's
    friction can press it down too)."""
    sim = RobotSim(box_world([((1.0, -4, 0), (1.2, 4, 2.5))]), PHYSICS_PRESETS["nominal"])
    sim.reset((0.0, 0.0, 0.0))
    drive(sim, 1.0, 0.0, 4.0)
    p = PHYSICS_PRESETS["nominal"]
    load = sim.track_loads()
    assert sim.robot_state()[0] == pytest.approx(0.0, abs=0.02)
    assert np.all(sim.track_slip() > 0.9)
    np.testing.assert_allclose(sim.data.actuator_force[:2], p.mu_long * load, rtol=0.05)
    assert load.sum() > 0.95 * 9.81 * float(sim.model.body_subtreemass[sim._base])


@pytest.mark.parametrize("physics", ["nominal", "worn", "slippery", "heavy"])
def test_turning_on_the_spot_draws_the_traction_the_skid_steer_moment_predicts(physics):
    """Steady spin on the spot: the two tracks' forces balance the skid-steer moment
    turn_scale × μ_lat × load × L / 4 and the floor's rolling friction at the four sprocket ends
    (floor_friction × load × their distance from the centre), so each pushes M / W, within 5 %."""
    p = PHYSICS_PRESETS[physics]
    sim = RobotSim(box_world([]), p)
    sim.reset((0.0, 0.0, 0.0))
    drive(sim, 0.0, 1.0, 3.0)
    rates, forces, loads = [], [], []
    for _ in range(10):
        sim.step(0.0, 1.0)
        rates.append(sim.robot_state()[6])
        forces.append(sim.data.actuator_force[:2].copy())
        loads.append(sim.track_loads().sum())
    load = float(np.mean(loads))  # one step's mean still wanders by about 10 %
    ends = np.hypot(robot.LENGTH_M / 2 - 0.1, robot.WIDTH_M / 2 - 0.1)  # the sprockets' floor contacts
    moment = p.turn_scale * p.mu_lat * load * p.track_length / 4 + p.floor_friction * load * ends
    assert load == pytest.approx(9.81 * float(sim.model.body_subtreemass[sim._base]), rel=0.05)
    assert np.std(rates) < 0.02 and np.mean(rates) > 0.5  # a steady spin
    np.testing.assert_allclose(np.abs(np.mean(forces, axis=0)), moment / robot.WIDTH_M, rtol=0.05)


def test_the_contact_log_counts_what_a_drive_into_a_wall_did():
    """2 s of open floor, then 3 s pushing a wall at full command: 3 s of contact, nearly all of it
    wedged, the peak force on the hull about the tracks' traction, and the tracks slipping; the same drive
    without the wall is clean."""
    from gapperc.sim.contact_log import ContactLog

    p = PHYSICS_PRESETS["nominal"]
    logs = {}
    for name, boxes in (("wall", [((1.6, -4, 0), (1.8, 4, 2.5))]), ("open", [])):
        sim = RobotSim(box_world(boxes), p)
        sim.reset((0.0, 0.0, 0.0))
        log = logs[name] = ContactLog()
        for _ in range(50):
            sim.step(0.5, 0.0)
            log.record(sim)
    wall, free = logs["wall"].stats(), logs["open"].stats()
    traction = 2 * p.mu_long * 9.81 * float(sim.model.body_subtreemass[sim._base]) / 2
    assert 2.5 <= wall.contact_s <= 3.5 and wall.wedged_s >= wall.contact_s - 0.5 and not wall.clean
    assert 0.7 * traction < wall.peak_force_n < 2 * traction and wall.mean_slip > 0.1
    assert free.contact_s == 0 and free.wedged_s == 0 and free.peak_force_n == 0 and free.clean
    assert free.mean_slip < 0.05

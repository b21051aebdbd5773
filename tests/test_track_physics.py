"""Track physics from the contact, against mechanics worked out by hand: no load no traction, a gap
narrower than the hull holds it, steady contact forces stay bounded, and turning on the spot draws
the traction the skid-steer moment predicts. Each test also runs the legacy model (fixed traction)
where that model fails it, so the test shows it can fail."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gapperc import robot
from gapperc.sim.model import BELTS, CAPSULE_X_M, RobotParams
from gapperc.sim.physics import PHYSICS_PRESETS, RobotSim
from gapperc.world import world_set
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
    under the tracks, so no traction: its centre of mass stays put (the belts spinning up turn the body
    the other way, about its centre). The legacy model pushes it to over 1 m/s."""
    import mujoco

    sim = RobotSim(box_world([]), PHYSICS_PRESETS[physics])
    sim.model.opt.gravity[:] = 0
    sim.reset((0.0, 0.0, 0.0))
    sim.data.qpos[sim._qadr + 2] = 0.3
    drive(sim, 1.0, 0.0, 2.0)
    mujoco.mj_subtreeVel(sim.model, sim.data)
    speed = float(np.linalg.norm(sim.data.subtree_linvel[sim._base][:2]))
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
    hubs = track[:, 0] + robot.SPROCKET_X_M + robot.HUB_SIZE_M / 2  # the front hubs: the widest points
    steady = track[-100:, 2].max()
    if physics == "legacy":
        assert steady > 20e3
        return
    assert hubs.max() < WALL_X + 0.05 and abs(track[-1, 0] - track[-100, 0]) < 0.001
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


def wall_force(sim: RobotSim) -> np.ndarray:
    """(3,) the world's total force on the robot through every contact but the floor's, in map, N."""
    import mujoco

    total, f = np.zeros(3), np.zeros(6)
    ours = sim._robot_geom
    for i, c in enumerate(sim.data.contact[: sim.data.ncon]):
        g1, g2 = c.geom1, c.geom2
        if ours[g1] == ours[g2] or sim.model.geom_type[g1 if ours[g2] else g2] == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        mujoco.mj_contactForce(sim.model, sim.data, i, f)
        world = c.frame.reshape(3, 3).T @ f[:3]  # force on geom2 (the contact frame's rows are its axes)
        total += world if ours[g2] else -world
    return total


@pytest.mark.parametrize("physics", ["nominal", "legacy"])
def test_a_robot_pushing_a_wall_climbs_it_and_slips_its_tracks_at_the_traction_limit(physics, monkeypatch):
    """Against a wall at full command. The belt's front turn runs down the wall, and the wall's
    friction on it lifts the nose: the robot climbs the wall until it leans on it, nose up, and stays,
    hopping on it (it touches the wall at about one physics step in nine). Each track spins about 1 m/s
    faster than the ground moves and pushes with its traction, min(μ_long × its load, motor_force),
    its load the floor's alone; over the physics steps the wall holds that push, tilted with the hull.
    The legacy box only slides on the wall: it stays level and the floor carries it all."""
    import mujoco

    p = PHYSICS_PRESETS[physics]
    sim = RobotSim(box_world([((1.0, -4, 0), (1.2, 4, 2.5))]), p)
    sim.reset((0.0, 0.0, 0.0))
    drive(sim, 1.0, 0.0, 3.0)
    walls, step = [], mujoco.mj_step

    def step_noting_the_wall(m, d, nstep=1):  # MuJoCo's own step, then a note of the wall's force
        for _ in range(nstep):
            step(m, d)
            walls.append(wall_force(sim))

    monkeypatch.setattr(mujoco, "mj_step", step_noting_the_wall)
    loads, forces, pitches, speeds = [], [], [], []
    for _ in range(20):  # one step's load chatters, and each step's traction is the last step's load's: means over 2 s
        sim.step(1.0, 0.0)
        loads.append(sim.track_loads())
        forces.append(sim.data.actuator_force[:2].copy())
        pitches.append(sim.pose6()[4])
        speeds.append(sim.robot_state()[0])
    load, wall, force, pitch, speed = (np.mean(a, axis=0) for a in (loads, walls, forces, pitches, speeds))
    weight = 9.81 * float(sim.model.body_subtreemass[sim._base])
    assert len(walls) == 20 * sim._nsub and speed == pytest.approx(0.0, abs=0.02)
    if physics == "legacy":
        assert abs(wall[2]) < 0.05 * weight and load.sum() > 0.95 * weight and abs(pitch) < 0.01
        return
    assert np.all(sim.track_slip() > 0.9)
    assert pitch < -0.1 and np.std(pitches) < 0.03  # nose up on the wall, rocking on it a little
    np.testing.assert_allclose(force, np.minimum(p.mu_long * load, p.motor_force), rtol=0.03)
    assert -wall[0] == pytest.approx(force.sum() * np.cos(pitch), rel=0.03)


def ground_loads(sim: RobotSim) -> np.ndarray:
    """(2,) the normal force of every contact between the robot and the floor, summed over the left
    (y > 0 in base_link) and the right half of the robot, N: from MuJoCo's contact list."""
    import mujoco

    out, f = np.zeros(2), np.zeros(6)
    ours, floor = sim._robot_geom, sim.model.geom("floor").id
    rot, origin = sim.data.xmat[sim._base].reshape(3, 3), sim.data.xpos[sim._base]
    for i, c in enumerate(sim.data.contact[: sim.data.ncon]):
        if floor in (c.geom1, c.geom2) and (ours[c.geom1] or ours[c.geom2]):
            mujoco.mj_contactForce(sim.model, sim.data, i, f)
            out[0 if (rot.T @ (c.pos - origin))[1] > 0 else 1] += abs(f[0])
    return out


@pytest.mark.parametrize("physics", ["nominal", "belt-limited"])
def test_a_wall_pushing_the_nose_up_is_no_load_on_the_tracks(physics):
    """Nose up on a wall (as in the test above), at every step of 3 s: the load sensors read what the
    floor's contacts press on each half of the robot, within 1 N, so the traction is μ_long × that.
    The touch sensors of the ``belt-limited`` model (nominal until 2026-12-22) also count the wall's
    push on the front capsule, which lies in their volume once the nose is up: they read over twice
    the floor's load, and the tracks drove with up to the motor's 600 N."""
    sim = RobotSim(box_world([((1.0, -4, 0), (1.2, 4, 2.5))]), PHYSICS_PRESETS[physics])
    sim.reset((0.0, 0.0, 0.0))
    drive(sim, 1.0, 0.0, 3.0)
    read, true = [], []
    for _ in range(30):
        sim.step(1.0, 0.0)
        read.append(sim._slice.loads(sim._sens))
        true.append(ground_loads(sim))
    read, true = np.array(read), np.array(true)
    assert sim.pose6()[4] < -0.1 and true.sum(axis=1).min() > 100
    if physics == "belt-limited":
        assert np.all(read.sum(axis=1) > 2 * true.sum(axis=1))
        return
    np.testing.assert_allclose(read, true, atol=1.0)


@pytest.mark.parametrize("offset", [0.035, 0.005])
def test_a_jamb_struck_off_centre_catches_a_hub(offset):
    """Driven straight at a 0.80 m opening ``offset`` m off its centre. 3.5 cm off, the belt's corner
    and the front hub strike the jamb's face (1 and 2.5 cm of them): the robot swings on them and stays
    caught, its front hubs no further than the face. 0.5 cm off, the hubs clear the jambs by 0.5 cm
    and it drives through. (Between, 1.5-2.5 cm off, the hub alone strikes, and whether the robot
    swings free depends on how it yaws.)"""
    sim = RobotSim(gap_world(0.80), PHYSICS_PRESETS["nominal"])
    sim.reset((WALL_X - 1.5, offset, 0.0))
    track = drive(sim, 0.5, 0.0, 8.0)
    if offset < 0.01:
        assert track[-1, 0] > WALL_X + 1.0
        return
    hub = robot.SPROCKET_X_M + robot.HUB_SIZE_M / 2
    assert track[:, 0].max() < WALL_X - hub + 0.05


@pytest.mark.parametrize("physics", ["nominal", "worn", "slippery", "heavy"])
def test_turning_on_the_spot_draws_the_traction_the_skid_steer_moment_predicts(physics):
    """Steady spin on the spot: the two tracks' forces balance the skid-steer moment
    turn_scale × μ_lat × load × L / 4 and the floor's rolling friction at the four capsule ends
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
    ends = np.hypot(CAPSULE_X_M, robot.WIDTH_M / 2 - robot.HUB_PROTRUSION_M - 0.1)  # the capsules' floor contacts
    moment = p.turn_scale * p.mu_lat * load * p.track_length / 4 + p.floor_friction * load * ends
    assert load == pytest.approx(9.81 * float(sim.model.body_subtreemass[sim._base]), rel=0.05)
    assert np.std(rates) < 0.02 and np.mean(rates) > 0.5  # a steady spin
    np.testing.assert_allclose(np.abs(np.mean(forces, axis=0)), moment / robot.WIDTH_M, rtol=0.05)


def test_the_contact_log_counts_what_a_drive_into_a_wall_did():
    """2 s of open floor, then 3 s pushing a wall at half command: 3 s of contact, part of it wedged
    (the belts lift the nose up the wall and it drops back, so the hull rocks on the wall), a peak
    force on the hull of at least the tracks' traction and under 20 kN, and the tracks slipping; the
    same drive without the wall is clean."""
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
    assert 2.5 <= wall.contact_s <= 3.5 and wall.wedged_s >= 0.5 and not wall.clean
    assert 0.7 * traction < wall.peak_force_n < 20e3 and wall.mean_slip > 0.1
    assert free.contact_s == 0 and free.wedged_s == 0 and free.peak_force_n == 0 and free.clean
    assert free.mean_slip < 0.05


def test_a_belt_limited_to_its_motor_cannot_power_a_rolled_jam():
    """The state of a `val` episode in which a policy's approach jams the hull across the jambs of a
    threshold door (tests/data/rolled_jam.json; tools/record_sim_state.py made it), then 4 s at full
    forward command. With unlimited belt servos (the ``unlimited-belts`` physics, the default until
    2026-12-21) a belt turn jammed on the jamb drives the world's force on the hull past 20 kN and
    holds it there; with each servo limited to its track's motor (motor_force × sprocket radius:
    nominal) it never gives more than that torque, and the force the world holds the hull with stays
    under 20 kN."""
    state = json.loads((Path(__file__).parent / "data" / "rolled_jam.json").read_text())
    world = world_set(state["worlds"])[state["world_index"]]
    cap = RobotParams().motor_force * robot.SPROCKET_RADIUS_M
    assert RobotParams().belt_torque_limit == pytest.approx(cap)
    for limit, physics in ((None, "unlimited-belts"), (cap, "nominal")):
        sim = RobotSim(world, PHYSICS_PRESETS[physics])
        sim.reset((0.0, 0.0, 0.0))
        sim.restore(state)
        totals, belts = [], []
        for _ in range(40):
            sim.step(1.0, 0.0)
            totals.append(sim.contact_report()[1])
            belts.append(np.abs(sim.data.actuator_force[3:7]).max())
        steady = float(np.median(totals[-20:]))
        if limit is None:
            assert steady > 20_000 and max(belts) > 10 * cap
        else:
            assert steady < 20_000 and max(belts) <= cap * (1 + 1e-9)


@pytest.mark.parametrize("limit", [0.0, -5.0, float("nan"), float("inf")])
def test_a_belt_torque_limit_is_a_finite_positive_torque(limit):
    from gapperc.errors import ConfigError

    with pytest.raises(ConfigError, match="belt_torque_limit must be a finite torque > 0 or None"):
        RobotParams(belt_torque_limit=limit)
    if limit != 0:
        with pytest.raises(ConfigError, match="belt_armature must be a finite inertia >= 0"):
            RobotParams(belt_armature=limit)


@pytest.mark.parametrize("armature", [5.0, 0.0])
def test_a_torque_limited_belt_turns_at_its_track_speed_without_chatter(armature):
    """Driving at 0.5 m/s on open floor, nothing touching the belts: at every physics step each belt
    turn runs at the track's speed / sprocket radius, within 1 %. Without the drive train's inertia
    (armature 0) the limited servo leaves MuJoCo's implicit damping whenever it saturates and swings
    the bare roller by 120 N m × 0.01 s / 0.036 kg m² = 33 rad/s a step."""
    import mujoco

    sim = RobotSim(box_world([]), replace(PHYSICS_PRESETS["nominal"], belt_armature=armature))
    sim.reset((0.0, 0.0, 0.0))
    drive(sim, 0.5, 0.0, 2.0)
    belts = [sim.model.jnt_dofadr[sim.model.joint(b).id] for b in BELTS]
    speeds = []
    for _ in range(20):
        mujoco.mj_step(sim.model, sim.data)
        speeds.append(sim.data.qvel[belts].copy())
    target = sim.data.ctrl[3:7]
    assert target == pytest.approx(0.5 / robot.SPROCKET_RADIUS_M, rel=0.01)
    err = np.abs(np.array(speeds) - target).max()
    if armature == 0:
        assert err > 10
    else:
        assert err < 0.01 * target.max()

"""One robot in one world in MuJoCo: commands in, poses and robot state out, 0.1 s per step."""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from gapperc import robot
from gapperc.choices import Drive, Physics
from gapperc.grid import wrap_scalar
from gapperc.sensors.trajectory import quat_to_rpy
from gapperc.sim.model import GROUND, LEGACY, RobotParams, build_mjcf, track_limits
from gapperc.world.world import PART_KINDS, World

CONTROL_DT = 0.1
"""Seconds per control step (docs/paper.md: 180 steps of 0.1 s)."""


@dataclass(frozen=True)
class DriveParams:
    """How the commands reach the tracks: limits, lag and noise (imperfect velocity tracking)."""

    v_max: float = 1.0
    """Forward speed at action 1, m/s."""
    w_max: float = 1.0
    """Yaw rate at action 1, rad/s."""
    lag_s: float = 0.2
    """First-order lag of the track speed references, s (applied at the control rate)."""
    accel_max: float = 1.5
    """Forward acceleration limit of the reference, m/s^2."""
    yaw_accel_max: float = 3.0
    """Yaw acceleration limit of the reference, rad/s^2."""
    noise: float = 0.0
    """Relative Gaussian noise on the track references per control step."""


DRIVE_PRESETS = {
    Drive.nominal.value: DriveParams(),
    Drive.laggy.value: DriveParams(lag_s=0.5, accel_max=0.75, yaw_accel_max=1.5),
    Drive.noisy.value: DriveParams(noise=0.1),
}
"""How commands reach the tracks: as modelled, with 0.5 s of lag and half the acceleration, or with
10 % noise on every track reference."""

_NOMINAL = RobotParams()
PHYSICS_PRESETS = {
    Physics.nominal.value: _NOMINAL,
    Physics.worn.value: replace(_NOMINAL, mu_long=0.6 * _NOMINAL.mu_long, mu_lat=0.5 * _NOMINAL.mu_lat,
                                turn_scale=1.5),
    Physics.slippery.value: replace(_NOMINAL, mu_long=0.4 * _NOMINAL.mu_long, mu_lat=0.4 * _NOMINAL.mu_lat),
    Physics.heavy.value: replace(_NOMINAL, payload_mass=30.0, payload_z=robot.HEIGHT_M + 0.35),
    Physics.box_hull.value: replace(_NOMINAL, hull="box", ground_load=False),
    Physics.legacy.value: LEGACY,
    Physics.belt_limited.value: replace(_NOMINAL, ground_load=False),
    Physics.unlimited_belts.value: replace(_NOMINAL, belt_torque_limit=None, belt_armature=0.0, ground_load=False),
}
"""The robot's physics: as modelled; worn tracks (60 % of the longitudinal friction, half the
lateral, a skid-steer moment 1.5 times what that grip gives: 75 % of nominal's, against 60 % of the
traction); a slippery floor (40 % of both frictions); a heavy payload (30 kg, its centre 0.35 m
above the hull); box-hull, the contact physics with the smooth box for a hull that the figures of
2026-12-20 and 21 were measured under; legacy, the fixed-traction model the figures before
2026-12-20 were measured under; unlimited-belts, the belt servos without a torque limit (and without
the drive train's inertia), the model every figure until the belt fix of 2026-12-21 was measured under;
belt-limited, the belt fix as its figures were measured on 2026-12-21 (nominal until 2026-12-22: each
track's load read by touch sensors that also counted a wall's push on the underside,
``RobotParams.ground_load``). Each preset of an old model builds that model's MJCF byte for byte."""

STATE_CLIP = np.array([2.0, np.pi, np.pi, np.pi, 3.0, 3.0, 3.0], np.float32)
"""Clip of the robot state rs_t: [v_x, roll, pitch, yaw, v_roll, v_pitch, v_yaw]."""


def _mujoco_warning(message: str) -> None:
    """MuJoCo's warnings (a state not finite, a contact buffer full) as log records, which reach
    stderr, in place of its default: stdout and a MUJOCO_LOG.TXT written into the working directory."""
    logging.getLogger("gapperc.sim.physics").warning("MuJoCo: %s", message)


mujoco.set_mju_user_warning(_mujoco_warning)

MAX_STEP_M = 0.5
"""A control step that moves the robot further than this (five times its top speed) has left
physics behind: MuJoCo's solver diverged."""


_BAD_STATE = [int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQVEL),
              int(mujoco.mjtWarning.mjWARN_BADQACC)]
"""MuJoCo's warnings that it found the state not finite (or huge) and reset it."""


class _SensorSlice:
    """Where RobotSim's sensors lie in its slice of sensordata (the load sensors, ``robot_contacts``,
    ``ground_*``; :func:`gapperc.sim.model.build_mjcf`), and what a reading of it (one physics step's
    or a sum over several) says."""

    def __init__(self, model: mujoco.MjModel):
        names = [model.sensor(i).name for i in range(model.nsensor)]
        adr, dim = model.sensor_adr, model.sensor_dim
        self.start = min(int(adr[i]) for i, n in enumerate(names) if n.startswith("load_"))
        self.size = model.nsensordata - self.start

        def at(i: int) -> list[int]:  # a touch sensor's one value, or each contact's normal force (3 per slot)
            a = int(adr[i]) - self.start
            return [a] if dim[i] == 1 else list(range(a, a + int(dim[i]), 3))

        self.left, self.right = (np.array([k for i, n in enumerate(names)
                                           if n == f"load_{side}" or n.startswith(f"load_{side}_") for k in at(i)])
                                 for side in ("left", "right"))
        self.contacts = int(adr[names.index("robot_contacts")]) - self.start
        self.ground = np.array([int(adr[i]) - self.start for i, n in enumerate(names) if n.startswith("ground_")])

    def loads(self, reading: np.ndarray) -> np.ndarray:
        """(2,) the normal force under the left and right track, N (summed as ``reading`` is)."""
        return np.array([np.abs(reading[self.left]).sum(), np.abs(reading[self.right]).sum()])

    def touches(self, reading: np.ndarray) -> bool:
        """Whether the robot touched anything but the floor and thresholds: its contacts less those
        with the ground (summed over steps, positive exactly when one step had any)."""
        return bool(reading[self.contacts] > reading[self.ground].sum())


class RobotSim:
    """The Titan in ``world``. ``reset(pose)`` places it at (x, y, yaw); ``step(v, w)`` commands a
    forward speed (m/s) and yaw rate (rad/s) for one control step. ``touched``: whether the robot
    touched anything but the floor and thresholds during the last step (at any physics step: a belt
    chattering on a wall leaves it by tenths of a millimetre between them; the legacy model looks at
    the step's end). ``diverged``: whether MuJoCo's solver has blown up since the reset (it warned of
    a state not finite and reset it, or a step threw the robot further than
    :data:`MAX_STEP_M`); what follows is not physics, and an episode must end there, unsuccessful."""

    def __init__(self, world: World, params: RobotParams = RobotParams(), drive: DriveParams = DriveParams(),
                 *, seed: int = 0):
        self.world, self.params, self.drive = world, params, drive
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(world, params))
        self.data = mujoco.MjData(self.model)
        jid = self.model.joint("root").id
        self._qadr, self._dadr = self.model.jnt_qposadr[jid], self.model.jnt_dofadr[jid]
        self._base = self.model.body("base_link").id
        self._belts = params.hull == "tracks"
        # the robot's geoms: those of base_link and of its belt turns (bodies rooted at base_link)
        self._robot_geom = self.model.body_rootid[self.model.geom_bodyid] == self._base
        self._geoms_of: dict[tuple[str, ...], frozenset[int]] = {}
        self._slice = _SensorSlice(self.model)
        # views into MjModel and MjData, made once: each attribute access of the bindings builds a new array
        self._sens = self.data.sensordata[self._slice.start:self._slice.start + self._slice.size]
        self._qpos = self.data.qpos[self._qadr:self._qadr + 7]
        self._warnings = self.data.warning.number
        self._forcerange = self.model.actuator_forcerange[:3]
        self._gainprm, self._biasprm = self.model.actuator_gainprm[:3, 0], self.model.actuator_biasprm[:3, 2]
        self._frictionloss = self.model.dof_frictionloss[self._dadr + 5:self._dadr + 6]
        self.touched = self.diverged = False
        self._static_load = np.full(2, float(self.model.body_subtreemass[self._base]) * 9.81 / 2)
        self._load_mean = self._static_load
        if params.contact_traction:
            self._apply_limits(self._static_load)
        else:  # the legacy model's limits are the MJCF's own
            self.model.dof_frictionloss[self._dadr + 5] = params.turn_friction
            self.limits = track_limits(params, (0.0, 0.0))
        self._nsub = int(round(CONTROL_DT / self.model.opt.timestep))
        self.leaf_joints = [self.model.joint(f"{p.name}_hinge").id for p in world.parts if p.kind == "leaf"]
        self.rng = np.random.default_rng(seed)
        self.ref = np.zeros(2)
        self.time = 0.0
        self._pose = None

    def reset(self, pose, *, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        x, y, yaw = pose
        q = self.data.qpos
        q[self._qadr:self._qadr + 7] = [x, y, 0.0, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        self._settle(np.zeros(2), None)  # no load until a step has measured it: see _resting_load
        self.time = 0.0

    def snapshot(self) -> dict:
        """The state a later :meth:`restore` starts from (JSON-ready lists): MuJoCo's positions and
        velocities, the drive's filtered command and the tracks' measured load."""
        return {"qpos": self.data.qpos.tolist(), "qvel": self.data.qvel.tolist(), "ref": self.ref.tolist(),
                "track_load": self.track_loads().tolist()}

    def restore(self, state: dict) -> None:
        """Continue from a :meth:`snapshot` (of a sim of the same world and hull)."""
        if len(state["qpos"]) != self.model.nq or len(state["qvel"]) != self.model.nv:
            raise ValueError(f"a snapshot of {len(state['qpos'])} positions and {len(state['qvel'])} velocities "
                             f"does not fit this model's {self.model.nq} and {self.model.nv}")
        self.data.qpos[:], self.data.qvel[:] = state["qpos"], state["qvel"]
        self._settle(np.asarray(state["ref"], float), np.asarray(state["track_load"], float))

    def _settle(self, ref: np.ndarray, load_mean: np.ndarray | None) -> None:
        """After MuJoCo's state was set: recompute what follows from it, start the drive's filter at
        ``ref`` and the tracks' measured load at ``load_mean``."""
        mujoco.mj_forward(self.model, self.data)
        self.ref, self._load_mean = ref, load_mean
        self.touched = self.diverged = False
        self._pose = None
        self._prev = self.pose6()

    def step(self, v: float, w: float) -> None:
        """Advance 0.1 s with the commands filtered (lag, acceleration and speed limits, noise)."""
        d = self.drive
        cmd = (min(max(float(v), -d.v_max), d.v_max), min(max(float(w), -d.w_max), d.w_max))
        a = CONTROL_DT / (d.lag_s + CONTROL_DT)
        lim = (d.accel_max * CONTROL_DT, d.yaw_accel_max * CONTROL_DT)
        self.ref = np.array([r + min(max(a * (c - r), -m), m) for c, r, m in zip(cmd, self.ref.tolist(), lim)])
        ref = self.ref * (1 + d.noise * self.rng.standard_normal(2)) if d.noise > 0 else self.ref
        half = robot.WIDTH_M / 2
        left, right = ref[0] - ref[1] * half, ref[0] + ref[1] * half
        ctrl = self.data.ctrl
        ctrl[:3] = left, right, 0.0
        if self._belts:  # each belt turns at its track's commanded speed
            ctrl[3:7] = np.array([left, left, right, right]) / robot.SPROCKET_RADIUS_M
        self._prev = self.pose6()
        if self.params.contact_traction:
            self._apply_limits(self.track_loads())
            self._load_mean = self._step_measuring_load()
        else:
            mujoco.mj_step(self.model, self.data, nstep=self._nsub)
            self.touched = self._slice.touches(self._sens)
        self.time += CONTROL_DT
        self._pose = None
        if not self.diverged:
            p = self.pose6()
            self.diverged = bool(self._warnings[_BAD_STATE].any() or not np.isfinite(p).all()
                                 or np.linalg.norm(p[:3] - self._prev[:3]) > MAX_STEP_M)

    def track_loads(self) -> np.ndarray:
        """(2,) the ground's normal force on the left and right track, N, averaged over the last control
        step (MuJoCo's load sensors under each half of the robot, :class:`RobotParams`'s ``ground_load``:
        a sliding contact's force chatters from one physics step to the next, its mean does not). The
        legacy model, which does not use it, reads the sensors at the last physics step."""
        if not self.params.contact_traction:
            return self._slice.loads(self._sens)
        if self._load_mean is None:
            return self._resting_load()
        return self._load_mean.copy()

    def _resting_load(self) -> np.ndarray:
        """Before the first step: the weight, shared, if anything is under the tracks now, else
        nothing (a first solve from rest reports only part of the weight)."""
        mujoco.mj_forward(self.model, self.data)
        touching = self._slice.loads(self._sens).sum() > 0
        return self._static_load.copy() if touching else np.zeros(2)

    def _step_measuring_load(self) -> np.ndarray:
        """One control step of physics steps; the mean load under each track over them, N. Notes in
        :attr:`touched` whether the robot touched the world at any of them."""
        m, d, sens = self.model, self.data, self._sens
        total = np.zeros(len(sens))
        for _ in range(self._nsub):
            mujoco.mj_step(m, d)
            total += sens
        self.touched = self._slice.touches(total)
        return self._slice.loads(total) / self._nsub

    def _apply_limits(self, load) -> None:
        """The tracks' force ranges, servo gains and the yaw friction for ``load`` (2,), N."""
        lim = self.limits = track_limits(self.params, load)
        force = np.array((*lim.traction, lim.lateral))
        gain = np.array((*lim.gain, lim.lateral_gain))
        self._forcerange[:, 0], self._forcerange[:, 1] = -force, force
        self._gainprm[:], self._biasprm[:] = gain, -gain
        self._frictionloss[0] = lim.turn

    def pose6(self) -> np.ndarray:
        """(6,) x, y, z, roll, pitch, yaw of base_link in map (cached until the next step)."""
        if self._pose is None:
            q = self._qpos
            self._pose = np.concatenate([q[:3], quat_to_rpy(*q[3:])])
            self._pose2d = self._pose[[0, 1, 5]]
        return self._pose.copy()

    def pose2d(self) -> np.ndarray:
        """(3,) x, y, yaw (cached with :meth:`pose6`)."""
        if self._pose is None:
            self.pose6()
        return self._pose2d.copy()

    def robot_state(self) -> np.ndarray:
        """rs_t (7,) float32 by clipped finite differences over the last control step."""
        now, prev = self.pose6(), self._prev

        def dwrap(a, b):
            return wrap_scalar(float(a) - float(b)) / CONTROL_DT

        fwd = (math.cos(prev[5]) * (now[0] - prev[0]) + math.sin(prev[5]) * (now[1] - prev[1])) / CONTROL_DT
        s = np.array([fwd, now[3], now[4], now[5], dwrap(now[3], prev[3]), dwrap(now[4], prev[4]),
                      dwrap(now[5], prev[5])], np.float32)
        return np.minimum(np.maximum(s, -STATE_CLIP), STATE_CLIP)

    def leaf_angles(self) -> np.ndarray:
        """(n_leaves,) how far each leaf has swung from its initial angle, rad."""
        return np.array([self.data.qpos[self.model.jnt_qposadr[j]] for j in self.leaf_joints])

    OBSTACLES = tuple(k for k in PART_KINDS if k not in GROUND)
    """The world part kinds a contact with counts as touching: all but the ground's."""

    def contacts_with(self, kinds: tuple[str, ...] = OBSTACLES) -> int:
        """Number of contacts between the robot and world parts of the given kinds."""
        return self.contact_report(kinds)[0]

    def contact_report(self, kinds: tuple[str, ...] = OBSTACLES) -> tuple[int, float, float]:
        """The robot's contacts with world parts of the given kinds now: their number, the sum of
        their normal forces and the largest of them, N."""
        ids = self._geoms_of.get(kinds)
        if ids is None:
            names = {p.name for p in self.world.parts if p.kind in kinds}
            ids = self._geoms_of[kinds] = frozenset(  # a free-form part's convex pieces are PART#k
                i for i in range(self.model.ngeom)
                if (mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, i) or "").split("#")[0] in names)
        n, total, peak, out = 0, 0.0, 0.0, np.zeros(6)
        ours = self._robot_geom
        for i, c in enumerate(self.data.contact[: self.data.ncon]):
            g1, g2 = c.geom1, c.geom2
            if (ours[g1] or ours[g2]) and (g2 if ours[g1] else g1) in ids:
                n += 1
                mujoco.mj_contactForce(self.model, self.data, i, out)
                total += abs(float(out[0]))
                peak = max(peak, abs(float(out[0])))
        return n, total, peak

    def track_slip(self) -> np.ndarray:
        """(2,) each track's commanded speed minus its speed over the ground, m/s (left, right): how
        much the tracks slip (positive: spinning faster than the robot moves)."""
        rot = self.data.xmat[self._base].reshape(3, 3)
        lin = rot.T @ self.data.qvel[self._dadr:self._dadr + 3]  # the free joint's linear velocity is in map
        yaw_rate = float(self.data.qvel[self._dadr + 5])  # its angular velocity is in the body frame
        half = robot.WIDTH_M / 2
        ground = np.array([lin[0] - yaw_rate * half, lin[0] + yaw_rate * half])
        return np.asarray(self.data.ctrl[:2], float) - ground

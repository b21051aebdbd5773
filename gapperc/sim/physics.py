"""One robot in one world in MuJoCo: commands in, poses and robot state out, 0.1 s per step."""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from gapperc import robot
from gapperc.choices import Drive, Physics
from gapperc.grid import wrap_scalar
from gapperc.sensors.trajectory import quat_to_rpy
from gapperc.sim.model import RobotParams, build_mjcf
from gapperc.world.world import World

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
    Physics.worn.value: replace(_NOMINAL, track_force=0.6 * _NOMINAL.track_force,
                                turn_friction=3 * _NOMINAL.turn_friction, lateral_force=0.5 * _NOMINAL.lateral_force),
    Physics.slippery.value: replace(_NOMINAL, track_force=0.4 * _NOMINAL.track_force,
                                    lateral_force=0.4 * _NOMINAL.lateral_force,
                                    turn_friction=0.5 * _NOMINAL.turn_friction),
    Physics.heavy.value: replace(_NOMINAL, payload_mass=30.0, payload_z=robot.HEIGHT_M + 0.35),
}
"""The robot's physics: as modelled; worn tracks (60 % traction, 3x turning resistance, half the
lateral grip); a slippery floor (40 % traction and grip, half the turning resistance); a heavy
payload (30 kg, its centre 0.35 m above the hull)."""

STATE_CLIP = np.array([2.0, np.pi, np.pi, np.pi, 3.0, 3.0, 3.0], np.float32)
"""Clip of the robot state rs_t: [v_x, roll, pitch, yaw, v_roll, v_pitch, v_yaw]."""


class RobotSim:
    """The Titan in ``world``. ``reset(pose)`` places it at (x, y, yaw); ``step(v, w)`` commands a
    forward speed (m/s) and yaw rate (rad/s) for one control step."""

    def __init__(self, world: World, params: RobotParams = RobotParams(), drive: DriveParams = DriveParams(),
                 *, seed: int = 0):
        self.world, self.params, self.drive = world, params, drive
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(world, params))
        self.data = mujoco.MjData(self.model)
        jid = self.model.joint("root").id
        self._qadr, self._dadr = self.model.jnt_qposadr[jid], self.model.jnt_dofadr[jid]
        self.model.dof_frictionloss[self._dadr + 5] = params.turn_friction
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
        mujoco.mj_forward(self.model, self.data)
        self._pose = None
        self.ref[:] = 0.0
        self.time = 0.0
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
        self.data.ctrl[:3] = [ref[0] - ref[1] * half, ref[0] + ref[1] * half, 0.0]
        self._prev = self.pose6()
        mujoco.mj_step(self.model, self.data, nstep=self._nsub)
        self.time += CONTROL_DT
        self._pose = None

    def pose6(self) -> np.ndarray:
        """(6,) x, y, z, roll, pitch, yaw of base_link in map (cached until the next step)."""
        if self._pose is None:
            q = self.data.qpos[self._qadr:self._qadr + 7]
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

    def contacts_with(self, kinds: tuple[str, ...] = ("wall", "jamb", "leaf", "clutter", "lintel")) -> int:
        """Number of contacts between the robot and world parts of the given kinds."""
        names = {p.name for p in self.world.parts if p.kind in kinds}
        body = self.model.body("base_link").id
        n = 0
        for c in self.data.contact[: self.data.ncon]:
            g1, g2 = c.geom1, c.geom2
            b1, b2 = self.model.geom_bodyid[g1], self.model.geom_bodyid[g2]
            if body in (b1, b2):
                other = g2 if b1 == body else g1
                if mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, other) in names:
                    n += 1
        return n

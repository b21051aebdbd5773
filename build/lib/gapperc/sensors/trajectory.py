"""Robot trajectories: timed 6-DoF poses of ``base_link`` in ``map``, interpolated linearly."""
from __future__ import annotations

import math
import os
import zipfile
from dataclasses import dataclass

import numpy as np

from gapperc.errors import SensorError
from gapperc.limits import MAX_COORD_M, MAX_TIME_S
from gapperc.sensors.kernels import Knots


def quat_to_rpy(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Unit quaternion → roll, pitch, yaw (3,), rad, in the ZYX convention of REP-103."""
    w, x, y, z = float(w), float(x), float(y), float(z)
    return np.array([math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
                     math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
                     math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))])


def rpy_to_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """Roll, pitch, yaw (rad) → unit quaternion (w, x, y, z), the inverse of :func:`quat_to_rpy`."""
    cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw → (N, 3, 3) R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = np.moveaxis(np.asarray(rpy, np.float64), -1, 0)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack([
        np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        np.stack([-sp, cp * sr, cp * cr], -1),
    ], -2)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """``times`` (M,) s, increasing; ``poses`` (M, 6) of x, y, z, roll, pitch, yaw (m, rad); ``lean``
    the most the base leans from vertical, rad."""

    times: np.ndarray
    poses: np.ndarray

    def __post_init__(self):
        t, p = np.asarray(self.times, float), np.asarray(self.poses, float)
        if t.ndim != 1 or p.shape != (len(t), 6) or len(t) < 1:
            raise SensorError(f"trajectory needs times (M,) and poses (M, 6), got {t.shape} and {p.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise SensorError("trajectory contains non-finite times or poses")
        if np.abs(p[:, :3]).max() > MAX_COORD_M or np.abs(t).max() > MAX_TIME_S or np.abs(p[:, 3:]).max() > 1e6:
            raise SensorError(f"trajectory leaves the bounds gapperc handles (|x|, |y|, |z| <= {MAX_COORD_M:.0e} m, "
                              f"|t| <= {MAX_TIME_S:.0e} s)")
        if np.any(np.diff(t) <= 0):
            raise SensorError("trajectory times must increase strictly")
        p = p.copy()
        p[:, 3:] = np.unwrap(p[:, 3:], axis=0)
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "poses", p)
        # the most the base's z axis leans from vertical, rad: hypot(roll, pitch) at the knots bounds it
        # (cos r cos p >= cos hypot(r, p), and hypot is convex between knots)
        object.__setattr__(self, "lean", float(np.hypot(p[:, 3], p[:, 4]).max()))

    @property
    def knots(self) -> Knots:
        """The trajectory as the compiled kernels take it."""
        return Knots(self.times, self.poses)

    def at(self, t: np.ndarray) -> np.ndarray:
        """Poses at times ``t`` (K,) → (K, 6), clamped to the ends."""
        t = np.asarray(t, float)
        return np.stack([np.interp(t, self.times, self.poses[:, i]) for i in range(6)], -1)

    def pose2d(self, t: np.ndarray) -> np.ndarray:
        """(K, 3) x, y, yaw at times ``t``."""
        p = self.at(t)
        return p[:, [0, 1, 5]]

    @classmethod
    def straight(cls, start_xy, yaw: float, speed: float, duration: float) -> "Trajectory":
        """Constant-speed straight drive from ``start_xy`` heading ``yaw``."""
        t = np.array([0.0, max(duration, 1e-6)])
        d = np.array([np.cos(yaw), np.sin(yaw)]) * speed * t[:, None]
        xy = np.asarray(start_xy, float)[:2] + d
        return cls(t, np.column_stack([xy, np.zeros(2), np.zeros(2), np.zeros(2), np.full(2, yaw)]))

    @classmethod
    def static(cls, pose2d) -> "Trajectory":
        x, y, yaw = pose2d
        return cls(np.array([0.0]), np.array([[x, y, 0, 0, 0, yaw]], float))

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Trajectory":
        """A CSV (``t,x,y,yaw`` or ``t,x,y,z,roll,pitch,yaw`` per line, '#' comments, optionally a
        header line naming those columns) or an ``.npz`` with ``times`` and ``poses``."""
        try:
            if str(path).endswith(".npz"):
                with np.load(path) as f:
                    return cls(f["times"], f["poses"])
            lines = open(path, encoding="utf-8").read().splitlines()
        except (OSError, ValueError, KeyError, EOFError, UnicodeDecodeError, zipfile.BadZipFile) as err:
            raise SensorError(f"{path}: not a readable trajectory ({err})") from err
        rows = [(i, ln.split("#")[0].strip()) for i, ln in enumerate(lines)]
        rows = [(i, ln) for i, ln in rows if ln]
        skip = 0
        if rows and any(ch.isalpha() for ch in rows[0][1]):
            names = tuple(c.strip() for c in rows[0][1].split(","))
            if names not in (("t", "x", "y", "yaw"), ("t", "x", "y", "z", "roll", "pitch", "yaw")):
                raise SensorError(f"{path}: header {rows[0][1]!r} names neither t,x,y,yaw nor t,x,y,z,roll,pitch,yaw")
            skip = rows[0][0] + 1
        try:
            a = np.loadtxt(lines[skip:], delimiter=",", ndmin=2, comments="#")
        except ValueError as err:
            raise SensorError(f"{path}: not a readable trajectory ({err})") from err
        if a.size == 0:
            raise SensorError(f"{path}: trajectory has no poses")
        if a.shape[1] == 4:
            z = np.zeros(len(a))
            return cls(a[:, 0], np.column_stack([a[:, 1], a[:, 2], z, z, z, a[:, 3]]))
        if a.shape[1] == 7:
            return cls(a[:, 0], a[:, 1:])
        raise SensorError(f"{path}: trajectory rows need 4 (t,x,y,yaw) or 7 columns, got {a.shape[1]}")

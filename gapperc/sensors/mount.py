"""The tilted spinning mount: ``base_link`` → ``lidar_mount`` (gimbal, spins about z) → ``velodyne``."""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from gapperc.config import check_fields
from gapperc.errors import ConfigError
from gapperc.sensors.kernels import Mount
from gapperc.sensors.models import LidarModel, lidar_model
from gapperc.sensors.vlp16 import RETURN_MODES, RPM_RANGE


@dataclass(frozen=True)
class SensorConfig:
    """A Velodyne (the VLP-16 unless ``model`` says otherwise) on its gimbal. Every default in one place."""

    model: str = "VLP-16"
    """The Velodyne simulated, its laser table and firing timing: VLP-16, Puck Hi-Res, VLP-32A, VLP-32B, VLP-32C,
    HDL-32E, HDL-64E S1/S2/S3, VLS-128 (:data:`gapperc.sensors.models.MODELS`)."""
    rpm: float = 600.0
    """Puck spin, 300-1200 RPM; sets the azimuth step (0.2° at 600)."""
    return_mode: str = "strongest"
    """``strongest`` (``single`` is an alias), ``last`` or ``dual``."""
    range_min: float = 0.3
    """Minimum range, m: nearer returns are dropped."""
    range_max: float = 100.0
    """Maximum range, m."""
    tilt_deg: float = 45.0
    """Tilt of the puck's spin axis from vertical, about the mount's y axis."""
    gimbal_rev_s: float = 0.5
    """Gimbal spin about base_link z, revolutions per second (0 for a fixed puck)."""
    gimbal_phase: float = 0.0
    """Gimbal angle at t = 0, rad."""
    mount_xyz: tuple[float, float, float] = (0.0, 0.0, 0.85)
    """Gimbal origin in base_link, m (above the payload)."""
    puck_azimuth0: float = 0.0
    """Puck azimuth at t = 0, rad."""
    firing_stride: int = 1
    """Simulate every k-th firing cycle only (all lasers of each): a simulation economy, the lidar
    training profile's (:data:`gapperc.sim.grid_source.LIDAR_PROFILES`); a real sensor fires every one."""

    def __post_init__(self):
        check_fields(self)
        object.__setattr__(self, "model", lidar_model(self.model).name)
        if self.return_mode == "single":
            object.__setattr__(self, "return_mode", "strongest")
        if self.return_mode not in RETURN_MODES:
            raise ConfigError(f"return_mode must be one of {', '.join(RETURN_MODES)} or single, "
                              f"got {self.return_mode!r}")
        if not RPM_RANGE[0] <= self.rpm <= RPM_RANGE[1]:
            raise ConfigError(f"rpm must be in {RPM_RANGE[0]:.0f}-{RPM_RANGE[1]:.0f}, got {self.rpm}")
        if not 0 <= self.range_min < self.range_max:
            raise ConfigError(f"need 0 <= range_min < range_max, got {self.range_min}, {self.range_max}")
        if not -90 <= self.tilt_deg <= 90:
            raise ConfigError(f"tilt_deg must be in [-90, 90], got {self.tilt_deg}")
        if not abs(self.gimbal_rev_s) <= 20:
            raise ConfigError(f"gimbal_rev_s must be within ±20 rev/s, got {self.gimbal_rev_s}")
        if not max(map(abs, self.mount_xyz)) <= 10:
            raise ConfigError(f"mount_xyz must lie within 10 m of base_link, got {self.mount_xyz}")
        if not 1 <= self.firing_stride <= 64:
            raise ConfigError(f"firing_stride must be in 1-64, got {self.firing_stride}")
        if self.range_max > 1000:
            raise ConfigError(f"range_max must be <= 1000 m, got {self.range_max}")

    @property
    def lidar(self) -> LidarModel:
        return lidar_model(self.model)

    @property
    def revolution_s(self) -> float:
        return 60.0 / self.rpm

    def gimbal_angle(self, t: np.ndarray) -> np.ndarray:
        """Gimbal angle about base_link z at times ``t``, rad."""
        return self.gimbal_phase + 2 * np.pi * self.gimbal_rev_s * np.asarray(t)

    def puck_azimuth(self, t: np.ndarray) -> np.ndarray:
        """Azimuth of the firing lasers in the velodyne frame, rad; the puck turns clockwise."""
        return self.puck_azimuth0 - 2 * np.pi * self.rpm / 60.0 * np.asarray(t)

    def tilt_matrix(self) -> np.ndarray:
        """``lidar_mount`` ← ``velodyne`` rotation, (3, 3): a rotation by the tilt about y."""
        a = np.deg2rad(self.tilt_deg)
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    @cached_property
    def kernel_params(self) -> Mount:
        """The mount as the compiled kernels (:mod:`gapperc.sensors.kernels`) take it."""
        return Mount(self.tilt_matrix(), float(self.gimbal_phase), 2 * np.pi * float(self.gimbal_rev_s),
                     np.asarray(self.mount_xyz, np.float64))

    def base_from_velodyne(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rotations (K, 3, 3) and origins (K, 3) of the velodyne frame in base_link at times ``t``."""
        phi = self.gimbal_angle(t)
        c, s = np.cos(phi), np.sin(phi)
        rz = np.zeros((len(phi), 3, 3))
        rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = c, -s, s, c, 1
        return rz @ self.tilt_matrix(), np.broadcast_to(np.asarray(self.mount_xyz, float), (len(phi), 3))

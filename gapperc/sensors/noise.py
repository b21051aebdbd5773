"""Lidar noise and artefacts (each switchable, all seeded) and odometry error for the mapper."""
from __future__ import annotations

import json
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from gapperc.config import check_fields
from gapperc.errors import ConfigError
from gapperc.sensors.trajectory import Trajectory


@dataclass(frozen=True)
class NoiseConfig:
    """Every lidar noise source with its parameter; zero (or 1 sub-ray) switches a source off."""

    range_sigma: float = 0.0
    """Gaussian range noise along the ray, m (the datasheet's accuracy is ±3 cm)."""
    range_bias_sigma: float = 0.0
    """Spread of the constant per-laser range bias, m (one draw per laser and simulator)."""
    range_bias: tuple[float, ...] = ()
    """A known constant range bias per laser id, m (a fitted preset's), added to any drawn one."""
    angle_sigma: float = 0.0
    """Angular jitter of each beam's direction, rad, per axis."""
    divergence: tuple[float, float] = (0.0, 0.0)
    """Full beam divergence (horizontal, vertical), rad; the VLP-16's is about 3.0 x 1.5 mrad."""
    subrays: int = 1
    """Sub-rays per axis across the divergence footprint (3 → 3x3 = 9 per beam)."""
    divergence_adaptive: bool = True
    """Cast the full footprint only where a beam's range jumps against the same laser's next firing
    (a vertical edge such as a door jamb, where the mixed pixels that fill narrow gaps arise);
    elsewhere the central ray stands for the footprint. Mixed pixels at horizontal edges (box
    tops, lintels) need ``False``, which casts every sub-ray of every beam."""
    edge_threshold: float = 0.05
    """Relative range difference between neighbouring beams that marks an edge (adaptive mode)."""
    merge_distance: float = 1.0
    """Sub-ray hits closer in range than this merge into one return at their energy-weighted mean
    range (a mixed pixel); farther apart they are two returns (strongest / last)."""
    min_return_fraction: float = 0.15
    """Fraction of the beam's energy a surface must intercept to give a return."""
    drop_rate: float = 0.0
    """Probability that any beam gives no return."""
    drop_range: float = float("inf")
    """Range-dependent drop: P(keep) x= exp(-(r / drop_range)^2), m."""
    drop_grazing: float = 0.0
    """Grazing drop: P(keep) x= 1 - exp(-cos(incidence) / drop_grazing)."""

    def __post_init__(self):
        check_fields(self)
        if not all(np.isfinite(b) and abs(b) <= 1.0 for b in self.range_bias):
            raise ConfigError("range_bias must be finite and within ±1 m per laser")
        vals = [self.range_sigma, self.range_bias_sigma, self.angle_sigma, *self.divergence, self.drop_grazing,
                self.merge_distance, self.edge_threshold]
        if any((not np.isfinite(v)) or v < 0 for v in vals) or self.subrays < 1 or not 0 <= self.drop_rate <= 1:
            raise ConfigError("noise parameters must be finite and >= 0, subrays >= 1, drop_rate in [0, 1]")
        if self.drop_range <= 0:
            raise ConfigError("drop_range must be > 0")

    @property
    def random(self) -> bool:
        """Whether a revolution draws random numbers."""
        return (self.range_sigma > 0 or self.range_bias_sigma > 0 or bool(self.range_bias) or self.angle_sigma > 0
                or self.drop_rate > 0 or np.isfinite(self.drop_range) or self.drop_grazing > 0)

    @property
    def n_subrays(self) -> int:
        return self.subrays**2 if self.subrays > 1 and max(self.divergence) > 0 else 1

    def replace(self, **kw) -> "NoiseConfig":
        return replace(self, **kw)


PRESETS = {
    "none": NoiseConfig(),
    "default": NoiseConfig(range_sigma=0.02, range_bias_sigma=0.005, angle_sigma=0.0005, divergence=(3.0e-3, 1.5e-3),
                           subrays=3, drop_rate=0.01, drop_range=150.0, drop_grazing=0.05),
    "harsh": NoiseConfig(range_sigma=0.03, range_bias_sigma=0.01, angle_sigma=0.001, divergence=(6.0e-3, 3.0e-3),
                         subrays=3, drop_rate=0.05, drop_range=60.0, drop_grazing=0.15, merge_distance=1.5),
}


FITTED_PRESETS = {"real-vlp16": "real_vlp16.json"}
"""Presets fitted from real recordings (``gapperc noise-report --real``), packaged beside this module."""


def fitted_preset_name(model: str) -> str:
    """The name of a preset fitted to a recording of ``model``: ``real-vlp16``, ``real-vlp32c``,
    ``real-hdl64es3``, ``real-vls128``, ..."""
    return "real-" + "".join(c for c in model.lower() if c.isalnum())


PRESET_NAMES = (*PRESETS, *FITTED_PRESETS)


def preset(name: str) -> NoiseConfig:
    if name in FITTED_PRESETS:
        return _fitted_preset(name)
    if name not in PRESETS:
        raise ConfigError(f"unknown noise preset {name!r}; known: {', '.join(PRESET_NAMES)}")
    return PRESETS[name]


@lru_cache(maxsize=None)
def _fitted_preset(name: str) -> NoiseConfig:
    """A packaged fitted preset, read once (every lidar grid source asks for its preset)."""
    return load_fitted_preset(Path(__file__).with_name(FITTED_PRESETS[name]))


def load_fitted_preset(path: Path) -> NoiseConfig:
    """The NoiseConfig of a fitted preset file (``{"noise": {...}, "uncertainty": {...}, ...}``)."""
    try:
        doc = json.loads(Path(path).read_text())
        kw = dict(doc["noise"])
        kw["divergence"] = tuple(kw.get("divergence", (0.0, 0.0)))
        kw["range_bias"] = tuple(kw.get("range_bias", ()))
        return NoiseConfig(**kw)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"{path}: not a fitted noise preset ({err})") from err


@dataclass(frozen=True)
class OdometryNoise:
    """Pose error of the poses handed to the mapper (never applied to the rays)."""

    drift_per_m: float = 0.0
    """Position drift per metre travelled, m/m, in one random direction per run."""
    yaw_drift_per_m: float = 0.0
    """Heading drift per metre travelled, rad/m, of random sign."""
    jitter_xy: float = 0.0
    """White position noise per pose sample, m."""
    jitter_yaw: float = 0.0
    """White heading noise per pose sample, rad."""


ODOMETRY_PRESETS = {
    "none": OdometryNoise(),
    "default": OdometryNoise(drift_per_m=0.01, yaw_drift_per_m=0.002, jitter_xy=0.005, jitter_yaw=0.002),
    "harsh": OdometryNoise(drift_per_m=0.03, yaw_drift_per_m=0.01, jitter_xy=0.02, jitter_yaw=0.005),
}


def odometry_preset(name: str) -> OdometryNoise:
    if name not in ODOMETRY_PRESETS:
        raise ConfigError(f"unknown odometry preset {name!r}; known: {', '.join(ODOMETRY_PRESETS)}")
    return ODOMETRY_PRESETS[name]


def drifted(pose6: np.ndarray, noise: OdometryNoise, distance: float, direction: float,
            yaw_sign: float = 1.0) -> np.ndarray:
    """A pose (6,) as odometry believes it after ``distance`` m of travel: position drift along
    ``direction`` (rad) and heading drift of sign ``yaw_sign``, both growing with distance (no jitter)."""
    return np.asarray(pose6, float) + np.array([noise.drift_per_m * distance * np.cos(direction),
                                                noise.drift_per_m * distance * np.sin(direction), 0, 0, 0,
                                                yaw_sign * noise.yaw_drift_per_m * distance])


class OdometryRun:
    """One run's odometry error, as :class:`OdometryNoise` describes it: position drift along a
    direction and heading drift of a sign, both drawn once per run and growing with the distance
    travelled, plus white jitter drawn for every pose sample (``jitter_xy`` m on x and y,
    ``jitter_yaw`` rad). ``rng`` draws the sign and the jitter; ``direction`` (rad) may be given."""

    def __init__(self, noise: OdometryNoise, rng: np.random.Generator, direction: float | None = None):
        self.noise, self.rng = noise, rng
        self.direction = float(rng.uniform(-np.pi, np.pi) if direction is None else direction)
        self.yaw_sign = float(rng.choice([-1.0, 1.0]))
        self.distance, self._at = 0.0, None

    def begin(self, pose6: np.ndarray) -> None:
        """Start the run's travel at the true ``pose6`` (6,), where odometry is exact."""
        self.distance, self._at = 0.0, np.asarray(pose6, float)[:2].copy()

    def travel(self, pose6: np.ndarray) -> np.ndarray:
        """The pose (6,) odometry reports on reaching the true ``pose6`` from the last pose
        travelled to (or :meth:`begin`'s), the distance between them added to the run's."""
        self.distance += float(np.linalg.norm(pose6[:2] - self._at))
        self._at = np.asarray(pose6, float)[:2].copy()
        return self.believed(pose6, self.distance)

    def believed(self, pose6: np.ndarray, distance: float) -> np.ndarray:
        """The pose (6,) odometry reports for the true ``pose6`` after ``distance`` m of travel."""
        n = self.noise
        p = drifted(pose6, n, distance, self.direction, self.yaw_sign)
        if n.jitter_xy > 0:
            p[:2] += self.rng.normal(0.0, n.jitter_xy, 2)
        if n.jitter_yaw > 0:
            p[5] += self.rng.normal(0.0, n.jitter_yaw)
        return p


def believed_trajectory(true: Trajectory, noise: OdometryNoise, rng: np.random.Generator) -> Trajectory:
    """The trajectory the robot believes: drift growing with distance travelled, plus jitter."""
    p = true.poses.copy()
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))])
    a = rng.uniform(-np.pi, np.pi)
    sign = rng.choice([-1.0, 1.0])
    p[:, 0] += noise.drift_per_m * dist * np.cos(a) + rng.normal(0, noise.jitter_xy, len(p)) * (noise.jitter_xy > 0)
    p[:, 1] += noise.drift_per_m * dist * np.sin(a) + rng.normal(0, noise.jitter_xy, len(p)) * (noise.jitter_xy > 0)
    p[:, 5] += sign * noise.yaw_drift_per_m * dist + rng.normal(0, noise.jitter_yaw, len(p)) * (noise.jitter_yaw > 0)
    return Trajectory(true.times, p)

"""Dataset specs: TOML files in ``datasets/``, every key with its default here."""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from gapperc.choices import Drive, Physics, values
from gapperc.config import build_config, check_fields
from gapperc.errors import ConfigError
from gapperc.sensors.noise import ODOMETRY_PRESETS, PRESET_NAMES

DATASET_SOURCES = ("gt", "lidar", "gt+noise")
"""The grid sources a dataset stores (``gt+view`` is a simulation source only)."""
DRIVERS = ("scripted", "stack", "go_to_goal", "random")
ENVS = ("selection", "gap")


@dataclass(frozen=True)
class DatasetSpec:
    """What ``build-dataset`` rolls out. Each episode is a pure function of the spec and its index."""

    world_set: str = "smoke"
    """Named world set (train, test, smoke) or a world-set folder, or several comma-separated."""
    episodes: int = 6
    driver: str = "scripted"
    """Who moves the robot: ``scripted`` (τ = its label; the scripted gap behaviour while τ > 0.5,
    ``go_to_goal`` otherwise), ``stack`` (as scripted, with the Hybrid A* stack for τ = 0),
    ``go_to_goal`` (never the gap behaviour) or ``random`` (uniform τ and random gap actions)."""
    env: str = "selection"
    """Start distribution: ``selection`` (4.5 m before m2, any heading) or ``gap`` (1.5 m before m2,
    targets m2 then m3)."""
    grid_sources: tuple[str, ...] = ("gt", "lidar")
    """Grids stored per step; ``gt`` is always stored."""
    three_state: bool = False
    """Also store the perceived three-state grid (free / occupied / unknown)."""
    noise: str = "default"
    """Lidar noise preset of the lidar grids."""
    odometry: str = "none"
    physics: str = "nominal"
    """The robot's physics preset (``gapperc/sim/physics.py``; ``legacy``: the fixed-traction model
    every dataset before 2026-12-20 was rolled out under)."""
    drive: str = "nominal"
    """How commands reach the tracks (``DRIVE_PRESETS``)."""
    noise_model: str = "default"
    """The ``gt+noise`` grids' corruption: ``default`` (the fitted model shipped with gapperc),
    ``handset`` (the first, hand-set one) or the path of a ``gapperc fit-noise`` model."""
    max_steps: int = 150
    seed: int = 0
    bags: bool = False
    """Also write each episode as a bag (not yet supported: refused)."""

    def __post_init__(self):
        check_fields(self)
        if self.episodes < 1 or self.max_steps < 1:
            raise ConfigError("episodes and max_steps must be >= 1")
        if self.driver not in DRIVERS:
            raise ConfigError(f"driver must be one of {', '.join(DRIVERS)}, got {self.driver!r}")
        if self.env not in ENVS:
            raise ConfigError(f"env must be one of {', '.join(ENVS)}, got {self.env!r}")
        bad = set(self.grid_sources) - set(DATASET_SOURCES)
        if bad:
            raise ConfigError(f"unknown grid source(s) {sorted(bad)}; known: {', '.join(DATASET_SOURCES)}")
        if self.noise not in PRESET_NAMES or self.odometry not in ODOMETRY_PRESETS:
            raise ConfigError(f"noise must be one of {', '.join(PRESET_NAMES)} and odometry one of "
                              f"{', '.join(ODOMETRY_PRESETS)}, got {self.noise!r} and {self.odometry!r}")
        if self.physics not in values(Physics) or self.drive not in values(Drive):
            raise ConfigError(f"physics must be one of {', '.join(values(Physics))} and drive one of "
                              f"{', '.join(values(Drive))}, got {self.physics!r} and {self.drive!r}")
        if self.seed < 0:
            raise ConfigError(f"seed must be >= 0, got {self.seed}")
        if self.bags:
            raise ConfigError("bags = true is not supported by build-dataset yet; use `gapperc record`")

    def to_dict(self) -> dict:
        return asdict(self)


def load_spec(path: str | Path) -> DatasetSpec:
    """A spec from a TOML file's ``[dataset]`` table; unknown keys are an error."""
    return build_config(DatasetSpec, path, section="dataset")

"""The conditions an evaluation runs under, by name: the robot's physics, how commands reach the
tracks, the lidar's noise, the odometry's error and where episodes start; and the robustness
suite's fixed matrix of them. Every condition is a frozen config with documented fields, resolved
from preset names and recorded next to the results it gave.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from gapperc.choices import Start, Suite
from gapperc.errors import ConfigError
from gapperc.sensors.noise import NoiseConfig, OdometryNoise, odometry_preset, preset
from gapperc.sim.model import RobotParams
from gapperc.sim.physics import DRIVE_PRESETS, PHYSICS_PRESETS, DriveParams


@dataclass(frozen=True)
class StartConfig:
    """Where an episode starts, relative to the environment's own start distribution (a disc before
    the gap, or before m2 for the selector, with headings about the gap's normal)."""

    closer_m: float = 0.0
    """The disc's centre this much nearer the gap, m."""
    radius_m: float = 1.5
    """Radius of the disc the start is drawn from, m."""
    extra_heading_rad: float = 0.0
    """Added to the environment's heading spread (at most ±π), rad."""


START_PRESETS = {
    Start.nominal.value: StartConfig(),
    Start.close.value: StartConfig(closer_m=0.5, radius_m=0.75),
    Start.wide.value: StartConfig(extra_heading_rad=0.5),
    Start.close_wide.value: StartConfig(closer_m=0.5, radius_m=0.75, extra_heading_rad=0.5),
}
"""Start distributions: the environment's own, a closer start, wider headings, both."""


def _pick(table: dict, name: str, what: str):
    if name not in table:
        raise ConfigError(f"unknown {what} preset {name!r}; known: {', '.join(table)}")
    return table[name]


@dataclass(frozen=True)
class Condition:
    """One evaluation condition, by preset names (``noise`` and ``odometry`` shape the lidar grids)."""

    physics: str = "nominal"
    drive: str = "nominal"
    noise: str = "default"
    odometry: str = "none"
    start: str = "nominal"

    def __post_init__(self):
        self.robot_params, self.drive_params, self.start_config  # unknown names fail here  # noqa: B018
        self.noise_config, self.odometry_noise  # noqa: B018

    @property
    def robot_params(self) -> RobotParams:
        return _pick(PHYSICS_PRESETS, self.physics, "physics")

    @property
    def drive_params(self) -> DriveParams:
        return _pick(DRIVE_PRESETS, self.drive, "drive")

    @property
    def start_config(self) -> StartConfig:
        return _pick(START_PRESETS, self.start, "start")

    @property
    def noise_config(self) -> NoiseConfig:
        return preset(self.noise)

    @property
    def odometry_noise(self) -> OdometryNoise:
        return odometry_preset(self.odometry)

    def env_kwargs(self, grid_source: str) -> dict:
        """The environment arguments of this condition with grids from ``grid_source`` (its noise and
        odometry shape only the lidar's)."""
        from gapperc.sim.grid_source import make_grid_source

        extra = {"noise": self.noise_config, "odometry": self.odometry_noise} if grid_source == "lidar" else {}
        return {"grid_source": make_grid_source(grid_source, **extra), "physics": self.robot_params,
                "drive": self.drive_params, "start": self.start_config}

    def record(self) -> dict:
        """The names and every field they resolve to: what a result's JSON carries."""
        return {"presets": asdict(self), "physics": asdict(self.robot_params), "drive": asdict(self.drive_params),
                "noise": _plain(asdict(self.noise_config)), "odometry": asdict(self.odometry_noise),
                "start": asdict(self.start_config)}

    def label(self) -> str:
        """The presets that differ from nominal, ``+``-joined ('nominal' when none)."""
        base = Condition()
        parts = [f"{k} {v}" for k, v in asdict(self).items() if v != getattr(base, k)]
        return " + ".join(parts) or "nominal"


def _plain(d: dict) -> dict:
    """JSON-ready: tuples as lists, an infinite range as None."""
    return {k: (list(v) if isinstance(v, tuple) else None if isinstance(v, float) and v == float("inf") else v)
            for k, v in d.items()}


SUITES = {
    Suite.robust.value: {
        "nominal": Condition(),
        "harsh noise": Condition(noise="harsh"),
        "harsh odometry": Condition(odometry="harsh"),
        "worn tracks": Condition(physics="worn"),
        "slippery floor": Condition(physics="slippery"),
        "heavy payload": Condition(physics="heavy"),
        "laggy drive": Condition(drive="laggy"),
        "close, wide start": Condition(start="close-wide"),
        "worst case": Condition(physics="worn", drive="laggy", noise="harsh", odometry="harsh", start="close-wide"),
    },
}
"""Fixed matrices of conditions: ``robust`` is each condition alone, then all of them together."""


def suite(name: str) -> dict[str, Condition]:
    return _pick(SUITES, name, "suite")

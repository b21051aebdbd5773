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


def pick_preset(table: dict, name: str, what: str):
    """``table[name]``, or a ConfigError naming the ``what`` presets known."""
    if name not in table:
        raise ConfigError(f"unknown {what} preset {name!r}; known: {', '.join(table)}")
    return table[name]


REACHES = {"noise": ("lidar",), "odometry": ("lidar", "gt+view")}
"""The grid sources each of a condition's lidar noise and odometry shapes (others ignore them)."""


@dataclass(frozen=True)
class Condition:
    """One evaluation condition, by preset names (``noise`` and ``odometry`` shape the lidar grids)."""

    physics: str = "nominal"
    """Robot physics: as modelled (traction from the contact, track modules and hubs), worn tracks, a
    slippery floor, a heavy high payload, box-hull (as modelled with a smooth box for a hull: the
    figures of 2026-12-20 and 21), legacy (the fixed-traction model of every figure before 2026-12-20),
    unlimited-belts (as modelled but with belt servos of unlimited torque: every figure until
    2026-12-21's belt fix), or belt-limited (the belt fix's model as its figures were measured,
    2026-12-21: loads read by touch sensors that count a wall's push too)."""
    drive: str = "nominal"
    """Command path: as modelled, 0.5 s lag and half the acceleration, 10 % noise."""
    noise: str = "default"
    """Lidar noise preset of the lidar grids."""
    odometry: str = "none"
    """Odometry error preset of the lidar grids."""
    start: str = "nominal"
    """Start distribution: the environment's, 0.5 m closer in a smaller disc, headings 0.5 rad wider, both."""

    def __post_init__(self):
        self.record()  # resolves every name: an unknown one fails here, before any episode

    @property
    def robot_params(self) -> RobotParams:
        return pick_preset(PHYSICS_PRESETS, self.physics, "physics")

    @property
    def drive_params(self) -> DriveParams:
        return pick_preset(DRIVE_PRESETS, self.drive, "drive")

    @property
    def start_config(self) -> StartConfig:
        return pick_preset(START_PRESETS, self.start, "start")

    @property
    def noise_config(self) -> NoiseConfig:
        return preset(self.noise)

    @property
    def odometry_noise(self) -> OdometryNoise:
        return odometry_preset(self.odometry)

    def unreached(self, grid_source: str) -> list[str]:
        """The presets of this condition that cannot shape ``grid_source``'s grids (:data:`REACHES`),
        as options."""
        asked = {"noise": self.noise != "default", "odometry": self.odometry != "none"}
        return [f"--{k} {getattr(self, k)}" for k, on in asked.items() if on and grid_source not in REACHES[k]]

    def check(self, grid_source: str) -> None:
        """Refuse a condition part of which would not reach these grids (a result that says harsh
        noise and was measured without it)."""
        if unreached := self.unreached(grid_source):
            raise ConfigError(f"{' and '.join(unreached)} cannot shape {grid_source} grids "
                              "(noise shapes lidar grids, odometry lidar and gt+view grids)")

    def env_kwargs(self, grid_source: str) -> dict:
        """The environment arguments of this condition with grids from ``grid_source`` (its noise
        and odometry where :data:`REACHES` says they shape them)."""
        from gapperc.sim.grid_source import make_grid_source

        given = {"noise": self.noise_config, "odometry": self.odometry_noise}
        extra = {k: v for k, v in given.items() if grid_source in REACHES[k]}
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


@dataclass(frozen=True)
class Randomisation:
    """What each training episode draws its condition from (domain randomisation): scales of the
    nominal physics and drive, uniform in each range, and presets drawn uniformly from each list
    (an empty list leaves the grid source's own)."""

    traction: tuple[float, float] = (1.0, 1.0)
    """Scale of the tracks' longitudinal friction (``mu_long``)."""
    lateral_grip: tuple[float, float] = (1.0, 1.0)
    """Scale of their lateral friction (``mu_lat``: lateral grip and skid-steer moment)."""
    turn_resistance: tuple[float, float] = (1.0, 1.0)
    """The skid-steer moment's multiplier (``turn_scale``)."""
    payload_mass_kg: tuple[float, float] = (0.5, 0.5)
    """The payload's mass (its height rises with it to the heavy preset's at 30 kg), kg."""
    lag_s: tuple[float, float] = (0.2, 0.2)
    """First-order lag of the track references, s."""
    accel_scale: tuple[float, float] = (1.0, 1.0)
    """Scale of the forward and yaw acceleration limits."""
    noise: tuple[str, ...] = ()
    """Lidar noise presets."""
    odometry: tuple[str, ...] = ()
    """Odometry error presets."""
    start: tuple[str, ...] = ("nominal",)
    """Start distribution presets."""
    nominal_share: float = 0.0
    """Share of the episodes that run the nominal condition whole (nominal physics, drive and start,
    the grid source's own noise and odometry), so that the policy keeps its nominal driving."""

    def __post_init__(self):
        if not 0 <= self.nominal_share <= 1:
            raise ConfigError(f"randomisation nominal_share: need 0 <= share <= 1, got {self.nominal_share}")
        for f in ("traction", "lateral_grip", "turn_resistance", "payload_mass_kg", "lag_s", "accel_scale"):
            lo, hi = getattr(self, f)
            if not 0 <= lo <= hi:
                raise ConfigError(f"randomisation {f}: need 0 <= low <= high, got ({lo}, {hi})")
        for name in self.noise:
            preset(name)
        for name in self.odometry:
            odometry_preset(name)
        for name in self.start:
            pick_preset(START_PRESETS, name, "start")

    def draw(self, rng) -> tuple[RobotParams, DriveParams, StartConfig, NoiseConfig | None, OdometryNoise | None]:
        """One episode's physics, drive, start, and lidar noise and odometry (None: the grid source's own)."""
        from dataclasses import replace

        u = lambda r: float(rng.uniform(*r))  # noqa: E731
        nominal, drive, heavy = PHYSICS_PRESETS["nominal"], DRIVE_PRESETS["nominal"], PHYSICS_PRESETS["heavy"]
        if self.nominal_share > 0 and rng.uniform() < self.nominal_share:
            return nominal, drive, START_PRESETS["nominal"], None, None
        mass = u(self.payload_mass_kg)
        share = (mass - nominal.payload_mass) / max(heavy.payload_mass - nominal.payload_mass, 1e-9)
        physics = replace(nominal, mu_long=nominal.mu_long * u(self.traction),
                          mu_lat=nominal.mu_lat * u(self.lateral_grip),
                          turn_scale=nominal.turn_scale * u(self.turn_resistance), payload_mass=mass,
                          payload_z=nominal.payload_z + share * (heavy.payload_z - nominal.payload_z))
        a = u(self.accel_scale)
        drive = replace(drive, lag_s=u(self.lag_s), accel_max=drive.accel_max * a,
                        yaw_accel_max=drive.yaw_accel_max * a)
        start = START_PRESETS[self.start[int(rng.integers(len(self.start)))]]
        noise = preset(self.noise[int(rng.integers(len(self.noise)))]) if self.noise else None
        odo = odometry_preset(self.odometry[int(rng.integers(len(self.odometry)))]) if self.odometry else None
        return physics, drive, start, noise, odo


RANDOMISATIONS = {
    "robust": Randomisation(traction=(0.5, 1.0), lateral_grip=(0.4, 1.0), turn_resistance=(0.7, 1.8),
                            payload_mass_kg=(0.5, 30.0), lag_s=(0.15, 0.6), accel_scale=(0.4, 1.0),
                            noise=("default", "harsh"), odometry=("none", "default", "harsh"),
                            start=("nominal", "close", "wide", "close-wide")),
    "suite": Randomisation(traction=(0.4, 1.0), lateral_grip=(0.4, 1.0), turn_resistance=(1.0, 1.5),
                           payload_mass_kg=(0.5, 30.0), lag_s=(0.2, 0.5), accel_scale=(0.5, 1.0),
                           noise=("default", "harsh"), odometry=("none", "default", "harsh"),
                           start=("nominal", "close", "wide", "close-wide"), nominal_share=0.5),
}
"""Named randomisations for ``OnlineConfig.randomise``: ``robust`` spans (and goes past) every
condition of the robustness suite; ``suite`` spans the suite's conditions and no further, and runs
half the episodes nominal."""


def randomisation(name: str) -> Randomisation | None:
    """The named randomisation; None for ""."""
    return None if not name else pick_preset(RANDOMISATIONS, name, "randomisation")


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
    return pick_preset(SUITES, name, "suite")

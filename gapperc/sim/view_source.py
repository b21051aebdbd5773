"""``gt+view``: the grid a lidar would build, from a 2-D raycast on the ground-truth raster instead
of the 3-D one on the mesh, in a fraction of its time.

Each control step casts ``azimuths`` rays in the obstacle band from the robot's pose over the
world's ground-truth raster (0.1 m). A ray ends at the first occupied cell, on the exact face of a
box part inside it; its end cell is a hit unless the return is lost (dropout, grazing incidence).
The map keeps the perception stack's two facts per cell: the obstacle band's log-odds (hits, and
misses along the rays, one update per cell per scan, a hit wins, OctoMap's defaults) and whether
the floor was seen. The floor seen is what the real lidar and perception stack see of an empty
floor in this revolution of the gimbal's turn (:func:`floor_masks`: the body's blind ring and the
sweep history), where a ray reaches past it. So walls come out whole, what lies behind an
obstacle stays unknown, the floor near the robot is known only once the gimbal has swept it, and
what the robot has passed stays known. The robot-centric grid is the map read at the pose.

The range noise is off by default: with the ``default`` preset's 2 cm, end points at grazing
incidence on a jamb's end face fall into the gap's cells, and ``read_gap`` reads the gap open on
42 % of the steps against the lidar's 95 % (``tools/bench_cheap_source.py``, ``val``); without it,
93 %. The 3-D lidar's returns there are sparser than a 2-D ray's.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from gapperc import robot
from gapperc.config import check_fields
from gapperc.errors import ConfigError
from gapperc.grid import CELL_X, CELL_Y, FREE, GRID_SIZE, OCCUPIED, UNKNOWN
from gapperc.perception.crop import Raster
from gapperc.perception.ground_truth import Z_MAX_M, Z_MIN_M, world_raster
from gapperc.perception.mapper import logit
from gapperc.sim.physics import CONTROL_DT
from gapperc.sim.view_kernels import crop_map, fuse_scan, rectangle_hits
from gapperc.world.world import World


@dataclass(frozen=True)
class ViewConfig:
    """The 2-D lidar of ``gt+view``; the log-odds are the perception stack's defaults."""

    azimuths: int = 360
    """Rays per scan, evenly over 360° (1°: 10 cm apart at the grid's 5.7 m corner; 720 gave the same
    grids on the bench's poses at twice the cost)."""
    step_m: float = 0.05
    """Margin short of a ray's end, m: the band cells it enters up to half of this before its end
    keep their evidence, and the floor it sees ends this much before its end."""
    max_range_m: float = 6.0
    """How far a ray reaches (the grid's corners are 5.66 m away)."""
    range_sigma_m: float = 0.0
    """Range noise of each end point, m (0: see the module's note on why it is off)."""
    drop_rate: float = 0.01
    """Chance that a return is lost (the ``default`` preset's)."""
    drop_grazing: float = 0.05
    """Grazing loss: a return off a face at incidence cosine c is kept with 1 - exp(-c / this)
    (the ``default`` preset's; 0: none)."""
    warmup: int = 5
    """Scans at the start pose before the first observation (the lidar source's warm-up)."""
    prob_hit: float = 0.7
    prob_miss: float = 0.4
    clamp_min: float = 0.12
    clamp_max: float = 0.97

    def __post_init__(self):
        check_fields(self)
        if self.azimuths < 8 or not 0 < self.step_m <= 0.1 or self.max_range_m <= 0 or self.range_sigma_m < 0:
            raise ConfigError("need azimuths >= 8, 0 < step_m <= 0.1, max_range_m > 0 and range_sigma_m >= 0")
        if not 0 < self.prob_miss < 0.5 < self.prob_hit < 1 or not 0 < self.clamp_min < self.clamp_max < 1:
            raise ConfigError("need 0 < prob_miss < 0.5 < prob_hit < 1 and 0 < clamp_min < clamp_max < 1")
        if not 0 <= self.drop_rate < 1 or self.drop_grazing < 0 or self.warmup < 0:
            raise ConfigError("need 0 <= drop_rate < 1, drop_grazing >= 0 and warmup >= 0")


_FOOT = np.stack(np.meshgrid(np.arange(-robot.LENGTH_M / 2, robot.LENGTH_M / 2 + 1e-9, 0.05),
                             np.arange(-robot.WIDTH_M / 2, robot.WIDTH_M / 2 + 1e-9, 0.05),
                             indexing="ij"), -1).reshape(-1, 2)
"""Points of the robot's footprint (P, 2), robot frame, m: the floor it stands on is free."""
_CX, _CY = np.meshgrid(CELL_X, CELL_Y, indexing="ij")
_CELLS = np.stack([_CX, _CY, np.hypot(_CX, _CY), np.arctan2(_CY, _CX)], -1)
"""Each grid cell's centre in the robot frame (80, 80, 4): x, y, range (m) and azimuth (rad)."""


@functools.lru_cache(maxsize=512)
def band_rectangles(world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The world's upright box parts that reach into the obstacle band, as rectangles in (x, y):
    centres (B, 2), unit axes (B, 2, 2) (rows: the box's x and y axes) and half extents (B, 2), m.
    Rays end on their exact faces; other parts (mesh parts, tilted boxes) only on the raster."""
    rows = []
    for p in world.parts:
        if p.size is None:
            continue
        tf = np.asarray(p.transform, float)
        half = np.asarray(p.size, float) / 2
        if abs(tf[2, 2]) < 1 - 1e-6 or not (tf[2, 3] - half[2] < Z_MAX_M and tf[2, 3] + half[2] > Z_MIN_M):
            continue
        rows.append((tf[:2, 3], tf[:2, :2].T, half[:2]))
    if not rows:
        return np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2))
    c, ax, h = zip(*rows)
    return np.stack(c), np.stack(ax), np.stack(h)


def rectangle_ranges(origin: np.ndarray, d: np.ndarray, rects) -> tuple[np.ndarray, np.ndarray]:
    """Range (A,) from ``origin`` (2,) along unit directions ``d`` (A, 2) to the first rectangle face
    (slab test), inf where a ray meets none, 0 from inside; and the cosine of the incidence on that
    face (A,) (1 where none)."""
    c, ax, h = rects
    return rectangle_hits(float(origin[0]), float(origin[1]), np.ascontiguousarray(d, float), c, ax, h)


@functools.lru_cache(maxsize=8)
def _directions(azimuths: int) -> np.ndarray:
    """A scan's ray directions (A, 2), unit."""
    a = np.arange(azimuths) * (2 * np.pi / azimuths)
    return np.stack([np.cos(a), np.sin(a)], -1)


@functools.lru_cache(maxsize=8)
def floor_masks(sensor=None) -> np.ndarray:
    """(P, 80, 80) bool: the robot-frame cells that one revolution of the real lidar and perception
    stack observes free on an empty floor, for each of the P revolutions of one gimbal turn
    (``gimbal_rev_s`` is turns per second): the floor a tilted, spinning puck sweeps, its blind
    ring and the gimbal's sweep history. ``sensor``: a :class:`~gapperc.sensors.SensorConfig`
    (None: the default). Computed once per sensor and process."""
    import trimesh

    from gapperc.perception import PerceptionStack
    from gapperc.sensors import LidarSimulator, NoiseConfig, SensorConfig, Trajectory
    from gapperc.world.doorway import assemble
    from gapperc.world.world import scene_meta

    sensor = sensor or SensorConfig()
    tf = trimesh.transformations.translation_matrix([0.0, 0.0, -0.025])
    floor = [("floor", "floor", (40.0, 40.0, 0.05), tf, 0.3, None)]
    world = assemble("empty floor", floor, scene_meta(trimesh.creation.box((40.0, 40.0, 0.05), tf)))
    lidar = LidarSimulator(world, sensor, NoiseConfig(), seed=0, threads=1)
    still = Trajectory.static(np.zeros(3))
    periods = max(1, int(round(1 / (abs(sensor.gimbal_rev_s) * CONTROL_DT)))) if sensor.gimbal_rev_s else 1
    out = []
    for k in range(periods):
        stack = PerceptionStack(sensor=sensor)
        stack.update(lidar.scan(still, k * CONTROL_DT, (k + 1) * CONTROL_DT), still)
        out.append(stack.states(np.zeros((1, 3)))[0] == FREE)
    return np.stack(out)


class ViewMap:
    """One episode's world-frame map on a world raster's lattice, in two layers as the perception
    stack's: the obstacle band, log-odds of hits at ray ends and misses along the rays; and the
    floor, observed where the gimbal's sweep has seen it. A cell is occupied where the band is,
    free where the floor was seen and the band is not occupied, unknown elsewhere."""

    def __init__(self, lattice: Raster, cfg: ViewConfig, sensor=None):
        self.cfg, self.lattice = cfg, lattice
        self.sweeps = [np.ascontiguousarray(_CELLS[m]) for m in floor_masks(sensor)]
        """Each revolution's floor cells (S, 4) as :data:`_CELLS` has them."""
        self.scans = 0
        self.band = np.zeros(lattice.values.size, np.float32)
        self.floor = np.zeros(lattice.values.size, bool)
        self._mark = np.zeros(lattice.values.size, np.uint8)
        self._touched = np.empty(lattice.values.size, np.intp)
        self.logits = tuple(float(logit(p)) for p in (cfg.prob_miss, cfg.prob_hit, cfg.clamp_min, cfg.clamp_max))
        """The band's log-odds of a miss, a hit and its clamps."""

    def scan(self, world: World, pose: np.ndarray, rng: np.random.Generator,
             believed: np.ndarray | None = None) -> np.ndarray:
        """Fuse the next revolution's 2-D scan of ``world`` (as it is now: its raster shares the
        map's lattice) from ``pose`` (3,) and return each ray's range (A,), m
        (:func:`~gapperc.sim.view_kernels.fuse_scan`). The scan goes into the map at ``believed``
        (3,), the pose odometry reports (None: ``pose``). The floor this revolution of the gimbal
        sweeps (:func:`floor_masks`) is seen where a ray reaches past it, and so is the floor under
        the robot; in the band, one update per cell, a hit wins."""
        cfg, occ = self.cfg, world_raster(world)
        d = _directions(cfg.azimuths)
        noise = rng.normal(0.0, cfg.range_sigma_m, len(d)) if cfg.range_sigma_m else np.zeros(len(d))
        u_drop = rng.random(len(d))
        u_graze = rng.random(len(d)) if cfg.drop_grazing else u_drop
        sweep = self.sweeps[self.scans % len(self.sweeps)]
        self.scans += 1
        return fuse_scan(occ.values.reshape(-1), *occ.values.shape, float(occ.origin[0]), float(occ.origin[1]),
                         float(occ.res), occ.fill != 0, *(float(v) for v in pose[:3]),
                         np.asarray(pose if believed is None else believed, float)[:3], d, cfg.max_range_m,
                         cfg.step_m, *band_rectangles(world), noise, u_drop, u_graze, cfg.drop_rate,
                         cfg.drop_grazing, sweep, _FOOT, self.band, self.floor, self._mark, self._touched,
                         *self.logits)

    def grid(self, pose: np.ndarray) -> np.ndarray:
        """The map's robot-centric FREE / OCCUPIED / UNKNOWN grid at ``pose`` (3,) → (80, 80) uint8
        (UNKNOWN outside the lattice), as :func:`~gapperc.perception.crop.crop` reads a raster."""
        nx, ny = self.lattice.values.shape
        return crop_map(self.band, self.floor, nx, ny, float(self.lattice.origin[0]), float(self.lattice.origin[1]),
                        float(self.lattice.res), *(float(v) for v in pose[:3]), CELL_X, CELL_Y, FREE, OCCUPIED,
                        UNKNOWN, np.empty((GRID_SIZE, GRID_SIZE), np.uint8))

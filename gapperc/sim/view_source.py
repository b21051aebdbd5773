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
what the robot has passed stays known. The robot-centric grid is the map cropped at the pose.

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
from gapperc.grid import CELL_X, CELL_Y, FREE, OCCUPIED, UNKNOWN
from gapperc.perception.crop import Raster
from gapperc.perception.ground_truth import Z_MAX_M, Z_MIN_M, world_raster
from gapperc.perception.mapper import logit
from gapperc.sim.physics import CONTROL_DT
from gapperc.world.world import World


@dataclass(frozen=True)
class ViewConfig:
    """The 2-D lidar of ``gt+view``; the log-odds are the perception stack's defaults."""

    azimuths: int = 360
    """Rays per scan, evenly over 360° (1°: 10 cm apart at the grid's 5.7 m corner; 720 gave the same
    grids on the bench's poses at twice the cost)."""
    step_m: float = 0.05
    """Spacing of a ray's samples on the raster (half a cell, so no cell a ray crosses is skipped)."""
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
_RANGE, _AZIMUTH = np.hypot(_CX, _CY), np.arctan2(_CY, _CX)
"""Each grid cell's centre in the robot frame (80, 80): x, y, range (m) and azimuth (rad)."""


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
    (slab test, all rays against all rectangles at once), inf where a ray meets none, 0 from inside;
    and the cosine of the incidence on that face (A,) (1 where none)."""
    c, ax, h = rects
    if not len(c):
        return np.full(len(d), np.inf), np.ones(len(d))
    o = (ax @ (origin - c)[:, :, None])[..., 0]  # (B, 2): the origin in each box's frame
    dd = (ax.reshape(-1, 2) @ d.T).T.reshape(len(d), len(c), 2)  # (A, B, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-h - o) / dd, (h - o) / dd
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    near = np.minimum(t1, t2)
    face = near.argmax(-1)  # (A, B): the axis whose slab the ray enters last is the face it hits
    tmin = np.take_along_axis(near, face[..., None], -1)[..., 0]
    tmax = np.maximum(t1, t2).min(-1)
    t = np.where(tmax >= np.maximum(tmin, 0.0), np.maximum(tmin, 0.0), np.inf)
    first = t.argmin(1)
    rows = np.arange(len(d))
    cos = np.abs(np.take_along_axis(dd[rows, first], face[rows, first, None], -1)[:, 0])
    return t[rows, first], cos


def _cells(raster: Raster, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Raster indices of world points and whether each lies inside the raster."""
    i = np.floor((x - raster.origin[0]) / raster.res).astype(np.intp)
    j = np.floor((y - raster.origin[1]) / raster.res).astype(np.intp)
    nx, ny = raster.values.shape
    return i * ny + j, (i >= 0) & (i < nx) & (j >= 0) & (j < ny)


@functools.lru_cache(maxsize=8)
def _rays(cfg: ViewConfig) -> tuple[np.ndarray, ...]:
    """A scan's ray directions (A, 2), sample ranges (S,) and sample offsets x, y (A, S), m."""
    a = np.arange(cfg.azimuths) * (2 * np.pi / cfg.azimuths)
    d = np.stack([np.cos(a), np.sin(a)], -1)
    r = np.arange(1, int(np.ceil(cfg.max_range_m / cfg.step_m)) + 1) * cfg.step_m
    return d, r, r * d[:, :1], r * d[:, 1:]


def cast(world: World, occ: Raster, pose: np.ndarray, cfg: ViewConfig,
         rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One 2-D scan from ``pose`` (3,) of ``world``, whose occupancy raster is ``occ``: each ray's
    range (A,) (``max_range_m`` where it meets nothing), the flat raster indices of the hit cells
    and those of the cells the rays cross before their ends (inside the raster, with repeats). A
    ray ends at the first occupied cell of the raster, or on the exact face of a box part where one
    lies inside that cell (the raster marks every cell a part touches), plus the range noise.
    Vectorised over rays and samples."""
    d, r, dx, dy = _rays(cfg)
    flat = occ.values.reshape(-1)

    def occupied(k, inside):  # outside the raster: its fill
        return np.where(inside, flat[np.where(inside, k, 0)] != 0, occ.fill != 0)

    k, kin = _cells(occ, pose[0] + dx, pose[1] + dy)  # every sample's cell (A, S)
    hit = occupied(k, kin)
    ends = hit.any(1)
    first = np.argmax(hit, 1)
    lo, hi = np.where(first > 0, r[first - 1], 0.0), r[first]
    for _ in range(4):  # the occupied cell's edge to within step / 16
        mid = (lo + hi) / 2
        blocked = occupied(*_cells(occ, pose[0] + mid * d[:, 0], pose[1] + mid * d[:, 1]))
        lo, hi = np.where(blocked, lo, mid), np.where(blocked, mid, hi)
    exact, cos = rectangle_ranges(np.asarray(pose[:2], float), d, band_rectangles(world))
    on_face = exact <= hi + occ.res * np.sqrt(2)
    end = np.where(ends, np.where(on_face, np.maximum(exact, lo), hi), cfg.max_range_m)
    if cfg.range_sigma_m:
        end = np.where(ends, np.maximum(end + rng.normal(0.0, cfg.range_sigma_m, len(end)), 0.0), end)
    keep = rng.random(len(end)) >= cfg.drop_rate
    if cfg.drop_grazing:
        keep &= ~on_face | (rng.random(len(end)) < 1 - np.exp(-cos / cfg.drop_grazing))
    ends &= keep  # a dropped return leaves no hit; its ray still clears the cells before the face
    hits, inside = _cells(occ, pose[0] + end[ends] * d[ends, 0], pose[1] + end[ends] * d[ends, 1])
    path = k[kin & (r[None, :] < end[:, None] - cfg.step_m / 2)]
    return end, hits[inside], path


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
        self.masks = floor_masks(sensor)
        self.scans = 0
        self.band = np.zeros(lattice.values.size, np.float32)
        self.floor = np.zeros(lattice.values.size, bool)
        self.l_hit, self.l_miss = logit(cfg.prob_hit), logit(cfg.prob_miss)
        self.l_min, self.l_max = logit(cfg.clamp_min), logit(cfg.clamp_max)

    def scan(self, world: World, pose: np.ndarray, rng: np.random.Generator) -> None:
        """Fuse the next revolution's 2-D scan of ``world`` (as it is now: its raster shares the
        map's lattice) from ``pose`` (3,). The floor this revolution of the gimbal sweeps
        (:func:`floor_masks`) is seen where a ray reaches past it, and so is the floor under the
        robot; in the band, one update per cell, a hit wins."""
        pose = np.asarray(pose, float)
        occ = world_raster(world)
        end, hits, path = cast(world, occ, pose, self.cfg, rng)
        sweep = self.masks[self.scans % len(self.masks)]
        self.scans += 1
        az = np.round((_AZIMUTH[sweep] + pose[2]) * (self.cfg.azimuths / (2 * np.pi))).astype(np.intp)
        az %= self.cfg.azimuths
        seen = _RANGE[sweep] < end[az] - self.cfg.step_m
        c, s = np.cos(pose[2]), np.sin(pose[2])
        x, y = _CX[sweep][seen], _CY[sweep][seen]
        k, inside = _cells(occ, pose[0] + c * x - s * y, pose[1] + s * x + c * y)
        fx, fy = _FOOT[:, 0], _FOOT[:, 1]
        fk, finside = _cells(occ, pose[0] + c * fx - s * fy, pose[1] + s * fx + c * fy)
        self.floor[k[inside]] = True
        self.floor[fk[finside]] = True
        update = np.zeros(self.band.size, np.float32)
        update[path] = self.l_miss
        update[hits] = self.l_hit
        self.band += update
        np.clip(self.band, self.l_min, self.l_max, out=self.band)

    def states(self) -> Raster:
        """The map as a FREE / OCCUPIED / UNKNOWN raster (UNKNOWN outside)."""
        v = np.where(self.band > 0, OCCUPIED, np.where(self.floor, FREE, UNKNOWN)).astype(np.uint8)
        return Raster(v.reshape(self.lattice.values.shape), self.lattice.origin, self.lattice.res, fill=UNKNOWN)

"""The perception stack: scans and believed poses in, robot-centric grids out.

Per scan (:meth:`PerceptionStack.update`):

1. **De-skew** every return with the believed pose at its firing time (:mod:`.deskew`); drop
   non-finite points (counted in ``stats``).
2. **Ground / obstacle split, relative to the robot**: a rolling ground layer keeps, per cell, the
   lowest return seen; a point's ground is the lowest ground of its 3 x 3 neighbourhood, clamped to
   ``ground_window`` below and ``ground_rise`` above the robot's base height (cells never seen use
   the base height). Heights in
   (``obstacle_min``, ``obstacle_max``] above that ground are obstacles; points higher than
   ``obstacle_max`` above the robot's base are ignored; a step up of more than ``obstacle_min``
   within a neighbourhood shows as an obstacle like any other.
3. **Layers and ray clearing**: the band is split into height ``layers`` above the local ground,
   each with its own log-odds, a coarse 3D map: a ray passing above a low box clears only the
   layers it passes through, never the box's. Each ray (sensor to return, or a no-return beam up
   to ``no_return_clear_m``) is clipped in 3D to every layer, and the cells under each clipped part
   are observed free in that layer. The sweep runs on a polar raster (``polar_deg`` x ``polar_m``
   bins) about the scan's mean sensor position, out to ``clear_radius_m``, each ray taken from
   that centre along its own bearing: a ray is shifted sideways by at most its origin's distance
   from the mean (the robot's motion during one revolution, centimetres); ground returns also free
   their own cell.
4. **Log-odds** (OctoMap defaults): each cell of each layer is updated at most once per scan, hit
   wins over miss; clamped. A column is occupied if any layer is; free if its lowest layer is
   observed free and none is occupied (anything the robot could hit stands on the floor or is
   seen in a layer); unknown otherwise. A ray grazing over a box can erode the box's top layer,
   as in OctoMap, but never makes the box's column free, since its lowest layer is never seen.

The map is world-aligned, ``map_cells`` square at 0.1 m, and rolls with the robot as a ring buffer:
recentring clears only the rows and columns that leave the window (no copy of the rest).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gapperc import robot
from gapperc.config import check_fields
from gapperc.errors import PerceptionError
from gapperc.grid import CELL_X, CELL_Y, FREE, GRID_RES, GRID_SIZE, OCCUPIED, UNKNOWN
from gapperc.limits import MAX_POINT_RANGE_M
from gapperc.perception.crop import Raster
from gapperc.perception.deskew import deskew
from gapperc.perception.kernels import FusionParams, crop_states, fuse_scan, may_clear
from gapperc.sensors.kernels import boxes_min_slope2
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.scan import Scan, timed
from gapperc.sensors.trajectory import Trajectory



def logit(p: float) -> float:
    return float(np.log(p / (1 - p)))


@dataclass(frozen=True)
class PerceptionConfig:
    """Every threshold of the stack, with its default."""

    res: float = GRID_RES
    map_cells: int = 200
    """Side of the rolling map, cells (200 x 0.1 m = 20 m)."""
    recentre_m: float = 2.0
    """Recentre the rolling window when the robot is this far from its centre."""
    prob_hit: float = 0.7
    prob_miss: float = 0.4
    clamp_min: float = 0.12
    clamp_max: float = 0.97
    occupied_threshold: float = 0.5
    """Probability above which a cell is occupied (OctoMap's default)."""
    obstacle_min: float = 0.10
    """Height above the local ground from which a point is an obstacle (the ground truth's band)."""
    obstacle_max: float = robot.TOP_M
    """Top of the obstacle band above the robot's base; higher points pass overhead."""
    ground_window: float = 0.5
    """How far the local ground may lie below the robot's base height, m."""
    ground_rise: float = 0.10
    """How far the local ground may lie above the robot's base height, m: higher returns are never
    ground, so the top of a box or a step up reads as an obstacle."""
    self_filter_margin: float = 0.05
    """Returns inside the robot's footprint box grown by this margin are the robot itself."""
    footprint_free: bool = True
    """Cells under the robot's footprint are observed free each scan (the robot stands there; its
    body hides them from its own lidar)."""
    max_range: float = 30.0
    """Returns farther than this are not fused."""
    no_return_clear_m: float = 5.0
    """No-return beams clear free space up to this range."""
    layers: tuple[float, ...] = (0.10, 0.30, 0.60, robot.TOP_M)
    """Layer boundaries above the local ground, m; the first is ``obstacle_min``, the last
    ``obstacle_max``."""
    polar_deg: float = 0.5
    """Bearing bins of the clearing raster (0.5° is 5 cm at the grid's 5.7 m corner)."""
    polar_m: float = 0.05
    clear_radius_m: float = 6.0
    """Ray clearing reaches this far from the sensor (the grid's corners are 5.66 m away)."""

    def __post_init__(self):
        check_fields(self)
        if not 0 < self.prob_miss < 0.5 < self.prob_hit < 1 or not 0 < self.clamp_min < self.clamp_max < 1:
            raise PerceptionError("need 0 < prob_miss < 0.5 < prob_hit < 1 and 0 < clamp_min < clamp_max < 1")
        if self.obstacle_min >= self.obstacle_max or self.map_cells < 100 or self.res <= 0:
            raise PerceptionError("need obstacle_min < obstacle_max, map_cells >= 100 and res > 0")
        if (len(self.layers) < 2 or list(self.layers) != sorted(self.layers) or self.layers[0] != self.obstacle_min
                or self.layers[-1] != self.obstacle_max):
            raise PerceptionError("layers must increase from obstacle_min to obstacle_max")
        if len(self.layers) > 9:
            raise PerceptionError("at most 8 layers (9 boundaries)")
        if not 2 * self.clear_radius_m < self.map_cells * self.res:
            raise PerceptionError("clear_radius_m must be under half the map's side")

    def kernel_params(self, steep: float) -> FusionParams:
        """The scalars :func:`~.kernels.fuse_scan` takes; ``steep`` is the slope beyond which a
        no-return beam may land on the robot's body (it depends on the mount)."""
        return FusionParams(
            res=self.res, map_cells=self.map_cells, margin=self.self_filter_margin, half_l=robot.LENGTH_M / 2,
            half_w=robot.WIDTH_M / 2, top=robot.TOP_M, max_range=self.max_range, obstacle_min=self.obstacle_min,
            obstacle_max=self.obstacle_max, ground_window=self.ground_window, ground_rise=self.ground_rise,
            clear_m=self.no_return_clear_m, polar_m=self.polar_m, n_bearings=int(round(360.0 / self.polar_deg)),
            n_ranges=int(np.ceil(self.clear_radius_m / self.polar_m)) + 1,
            radius_cells=int(np.ceil(self.clear_radius_m / self.res)), footprint_free=bool(self.footprint_free),
            steep=float(steep), l_hit=logit(self.prob_hit), l_miss=logit(self.prob_miss), l_min=logit(self.clamp_min),
            l_max=logit(self.clamp_max))


@dataclass
class FusionStats:
    scans: int = 0
    points: int = 0
    rejected_non_finite: int = 0
    rejected_out_of_range: int = 0
    """Returns farther than MAX_POINT_RANGE_M, or timed outside ±MAX_SCAN_S of their scan."""
    self_points: int = 0
    obstacle_points: int = 0
    extra: dict = field(default_factory=dict)


class PerceptionStack:
    """Fuses scans into a rolling log-odds map; crops robot-centric grids from it.

    Drive it the same way from a simulation step, a bag replay or a dataset build:
    ``update(scan, poses)`` with the believed trajectory, then ``grid(pose)``. The per-beam work
    runs in compiled kernels (:mod:`.kernels`).
    """

    def __init__(self, config: PerceptionConfig = PerceptionConfig(), sensor: SensorConfig = SensorConfig()):
        self.cfg, self.sensor = config, sensor
        n, K = config.map_cells, len(config.layers) - 1
        self.logodds = np.zeros((K, n, n), np.float32)
        self.ground = np.full((n, n), np.nan, np.float32)
        self.origin = None  # world cell index (ix, iy) of the window's low corner
        self.stats = FusionStats()
        self._l_occ = logit(config.occupied_threshold)
        self._logodds_flat, self._ground_flat = self.logodds.reshape(K, -1), self.ground.reshape(-1)  # views
        self._counts = np.zeros(3, np.int64)
        self._stamp = np.zeros((K, n * n), np.int64)  # last scan that hit each cell of each layer
        self._layers = np.asarray(config.layers, np.float64)
        # from above the body, only beams descending more steeply than this can reach it
        mx, my, mz = sensor.mount_xyz
        steep = 0.9 * np.sqrt(boxes_min_slope2(robot.BODY_BOXES, sensor.kernel_params.xyz, 0.0))
        self._params = config.kernel_params(steep)
        self._diff = np.zeros((self._params.n_bearings, self._params.n_ranges + 1, K), np.int32)
        self._tilt_z = sensor.kernel_params.tilt[2]  # climb of a velodyne vector in base_link
        self._rise = config.obstacle_max - mz + 0.02  # 2 cm to spare for the robot's climb in a scan
        self._mount_r = float(np.linalg.norm(sensor.mount_xyz))  # how far a lean moves the sensor, per rad
        # a beam steeper than this lands inside the circle the sensor's xy inscribes in a box's top
        self._body_slope = min([(mz - hi[2]) / r for lo, hi in robot.BODY_BOXES
                                if mz > hi[2] and (r := min(hi[0] - mx, mx - lo[0], hi[1] - my, my - lo[1])) > 0]
                               or [np.inf])

    # -- the rolling window ---------------------------------------------------------------------
    def _recentre(self, xy: np.ndarray) -> None:
        n, res = self.cfg.map_cells, self.cfg.res
        centre = np.floor(np.asarray(xy) / res).astype(np.int64) - n // 2
        if self.origin is None:
            self.origin = centre
            return
        if np.all(np.abs(centre - self.origin) * res < self.cfg.recentre_m):
            return
        for axis in (0, 1):
            old, new = int(self.origin[axis]), int(centre[axis])
            if abs(new - old) >= n:
                self.logodds[:] = 0
                self.ground[:] = np.nan
                break
            lo, hi = (old + n, new + n) if new > old else (new, old)
            idx = np.arange(lo, hi) % n  # ring rows entering the window: clear them
            if axis == 0:
                self.logodds[:, idx, :], self.ground[idx, :] = 0, np.nan
            else:
                self.logodds[:, :, idx], self.ground[:, idx] = 0, np.nan
        self.origin = centre

    # -- fusion ---------------------------------------------------------------------------------
    def update(self, scan: Scan, poses: Trajectory) -> None:
        """Fuse one scan with the believed ``poses`` (a trajectory covering the scan's times). Returns
        farther than ``MAX_POINT_RANGE_M``, and points and beams timed outside ±``MAX_SCAN_S`` (or not
        at all), are rejected here (``stats.rejected_out_of_range``), before the kernels index
        anything with them; non-finite points are counted by the kernel."""
        if not np.isfinite(scan.stamp):
            raise PerceptionError(f"scan stamp {scan.stamp} is not finite")
        p = scan.points
        t_ok, nr_ok = timed(p["time"]), timed(scan.no_return["time"])
        with np.errstate(invalid="ignore"):
            far = (np.abs(p["x"]) > MAX_POINT_RANGE_M) | (np.abs(p["y"]) > MAX_POINT_RANGE_M) | \
                  (np.abs(p["z"]) > MAX_POINT_RANGE_M)
        far &= np.isfinite(p["x"]) & np.isfinite(p["y"]) & np.isfinite(p["z"])  # non-finite ones are counted below
        t_ok &= ~far
        if not (t_ok.all() and nr_ok.all()):
            self.stats.rejected_out_of_range += int((~t_ok).sum() + (~nr_ok).sum())
            scan = Scan(scan.stamp, scan.points[t_ok], scan.no_return[nr_ok],
                        scan.world[t_ok] if len(scan.world) else scan.world)
        if len(scan.no_return):
            scan = Scan(scan.stamp, scan.points, np.compress(self._may_clear(scan.no_return, poses), scan.no_return),
                        scan.world)
        pts, org, nr_d, nr_o = deskew(scan, poses, self.sensor)
        mid_t = scan.stamp + (float(scan.points["time"].max()) / 2 if len(scan.points) else 0.0)
        base = poses.at(np.array([mid_t]))[0]
        self._recentre(base[:2])
        counts = self._counts
        fuse_scan(pts, org, nr_d, nr_o, base, self._logodds_flat, self._ground_flat, self._stamp,
                  self.stats.scans + 1, self.origin, self._diff, self._params, self._layers, robot.BODY_BOXES, counts)
        self.stats.rejected_non_finite += int(counts[0])
        self.stats.self_points += int(counts[1])
        self.stats.obstacle_points += int(counts[2])
        self.stats.scans += 1
        self.stats.points += len(scan.points)

    def _may_clear(self, no_return: np.ndarray, poses: Trajectory) -> np.ndarray:
        """(m,) bool: the no-return beams worth de-skewing (:func:`~.kernels.may_clear`); all of them
        when the robot leans more than 0.1 rad."""
        if poses.lean > 0.1:
            return np.ones(len(no_return), bool)
        return may_clear(no_return["x"], no_return["y"], no_return["z"], self._tilt_z,
                         self._rise + self._mount_r * poses.lean, robot.WIDTH_M / 2, self._body_slope, poses.lean)

    # -- output ---------------------------------------------------------------------------------
    def state_raster(self) -> Raster:
        """The window as a world-aligned Raster of FREE / OCCUPIED / UNKNOWN (outside: UNKNOWN)."""
        if self.origin is None:
            raise PerceptionError("no scan fused yet")
        n = self.cfg.map_cells
        lo = np.roll(self.logodds, (-int(self.origin[0] % n), -int(self.origin[1] % n)), axis=(1, 2))
        st = np.full(lo.shape[1:], UNKNOWN, np.uint8)
        st[lo[0] < 0] = FREE
        st[(lo > self._l_occ).any(0)] = OCCUPIED
        return Raster(st, (self.origin[0] * self.cfg.res, self.origin[1] * self.cfg.res), self.cfg.res, fill=UNKNOWN)

    def states(self, poses: np.ndarray) -> np.ndarray:
        """Three-state robot-centric crops at believed ``poses`` (N, 3) → (N, 80, 80) uint8, read
        straight from the ring buffer (the same cells :func:`crop` of :meth:`state_raster` reads)."""
        if self.origin is None:
            raise PerceptionError("no scan fused yet")
        poses = np.ascontiguousarray(poses, np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(poses)):
            raise PerceptionError("poses must be finite")
        out = np.empty((len(poses), GRID_SIZE, GRID_SIZE), np.uint8)
        return crop_states(self._logodds_flat, self.origin, self.cfg.map_cells, self.cfg.res, self._l_occ, poses,
                           CELL_X, CELL_Y, FREE, OCCUPIED, UNKNOWN, out)

    def grids(self, poses: np.ndarray) -> np.ndarray:
        """Policy grids at ``poses`` (N, 3) → (N, 80, 80) uint8: 0 known free, 1 unknown or occupied
        (the same signature and encoding as :func:`ground_truth_grids`)."""
        return (self.states(poses) != FREE).astype(np.uint8)

    def grid(self, pose) -> np.ndarray:
        """One policy grid at ``pose`` (3,) → (80, 80)."""
        return self.grids(np.asarray(pose, float)[None])[0]

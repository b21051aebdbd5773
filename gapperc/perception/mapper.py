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
from gapperc.errors import PerceptionError
from gapperc.perception.crop import GRID_RES, Raster, crop
from gapperc.perception.deskew import deskew
from gapperc.sensors.lidar import ROBOT_BOXES, ray_box_distance
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.scan import Scan
from gapperc.sensors.trajectory import Trajectory

FREE, OCCUPIED, UNKNOWN = 0, 1, 2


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
        if not 0 < self.prob_miss < 0.5 < self.prob_hit < 1 or not 0 < self.clamp_min < self.clamp_max < 1:
            raise PerceptionError("need 0 < prob_miss < 0.5 < prob_hit < 1 and 0 < clamp_min < clamp_max < 1")
        if self.obstacle_min >= self.obstacle_max or self.map_cells < 100 or self.res <= 0:
            raise PerceptionError("need obstacle_min < obstacle_max, map_cells >= 100 and res > 0")
        if (len(self.layers) < 2 or list(self.layers) != sorted(self.layers) or self.layers[0] != self.obstacle_min
                or self.layers[-1] != self.obstacle_max):
            raise PerceptionError("layers must increase from obstacle_min to obstacle_max")
        if not 2 * self.clear_radius_m < self.map_cells * self.res:
            raise PerceptionError("clear_radius_m must be under half the map's side")


@dataclass
class FusionStats:
    scans: int = 0
    points: int = 0
    rejected_non_finite: int = 0
    self_points: int = 0
    obstacle_points: int = 0
    extra: dict = field(default_factory=dict)


class PerceptionStack:
    """Fuses scans into a rolling log-odds map; crops robot-centric grids from it.

    Drive it the same way from a simulation step, a bag replay or a dataset build:
    ``update(scan, poses)`` with the believed trajectory, then ``grid(pose)``.
    """

    def __init__(self, config: PerceptionConfig = PerceptionConfig(), sensor: SensorConfig = SensorConfig()):
        self.cfg, self.sensor = config, sensor
        n = config.map_cells
        self.logodds = np.zeros((len(config.layers) - 1, n, n), np.float32)
        self.ground = np.full((n, n), np.nan, np.float32)
        self.origin = None  # world cell index (ix, iy) of the window's low corner
        self.stats = FusionStats()
        self._l_hit, self._l_miss = logit(config.prob_hit), logit(config.prob_miss)
        self._l_min, self._l_max = logit(config.clamp_min), logit(config.clamp_max)
        self._l_occ = logit(config.occupied_threshold)
        R = int(np.ceil(config.clear_radius_m / config.res))
        self._n_t = int(round(360.0 / config.polar_deg))
        self._n_r = int(np.ceil(config.clear_radius_m / config.polar_m)) + 1
        self._offsets = np.arange(-R, R + 1)

    def _polar_table(self, centre: np.ndarray, centre_cell: np.ndarray) -> np.ndarray:
        """(2R+1, 2R+1) flat polar-raster index of each cell centre about ``centre_cell`` seen from
        ``centre`` (x, y); ``n_r`` (a bin never set) beyond the clearing radius."""
        res = self.cfg.res
        cx = (centre_cell[0] + self._offsets + 0.5) * res - centre[0]
        cy = (centre_cell[1] + self._offsets + 0.5) * res - centre[1]
        pt = (np.floor((np.arctan2(cy[None, :], cx[:, None]) + np.pi) * (self._n_t / (2 * np.pi))).astype(np.int64)
              % self._n_t)
        pr = (np.hypot(cx[:, None], cy[None, :]) / self.cfg.polar_m).astype(np.int64)
        return np.where(pr < self._n_r, pt * (self._n_r + 1) + pr, self._n_r)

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

    def _ring(self, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World cell indices (n, 2) → (flat ring index (n,), inside-window mask (n,))."""
        n = self.cfg.map_cells
        rel = cells - self.origin
        ok = (rel >= 0).all(1) & (rel < n).all(1)
        ring = cells % n
        return ring[:, 0] * n + ring[:, 1], ok

    # -- fusion ---------------------------------------------------------------------------------
    def update(self, scan: Scan, poses: Trajectory) -> None:
        """Fuse one scan with the believed ``poses`` (a trajectory covering the scan's times)."""
        cfg, res, n = self.cfg, self.cfg.res, self.cfg.map_cells
        if poses.planar and len(scan.no_return):
            scan = Scan(scan.stamp, scan.points, scan.no_return[self._may_clear(scan.no_return)], scan.world)
        pts, org, nr_d, nr_o = deskew(scan, poses, self.sensor)
        finite = np.isfinite(pts).all(1) & np.isfinite(org).all(1)
        self.stats.rejected_non_finite += int((~finite).sum())
        pts, org = pts[finite], org[finite]
        mid_t = scan.stamp + (float(scan.points["time"].max()) / 2 if len(scan.points) else 0.0)
        base = poses.at(np.array([mid_t]))[0]
        self._recentre(base[:2])
        nr_ok = np.isfinite(nr_d).all(1) & np.isfinite(nr_o).all(1)
        # beams rising out of the band above the robot's own footprint cannot clear anything
        with np.errstate(divide="ignore", invalid="ignore"):
            exit_h = (base[2] + cfg.obstacle_max - nr_o[:, 2]) / nr_d[:, 2] * np.hypot(nr_d[:, 0], nr_d[:, 1])
        nr_ok &= ~((nr_d[:, 2] > 0) & (exit_h < robot.WIDTH_M / 2))
        nr_ok[nr_ok] = ~self._into_body(nr_o[nr_ok], nr_d[nr_ok], base)
        nr_d, nr_o = nr_d[nr_ok], nr_o[nr_ok]
        # the robot's own body, and returns too far to trust
        c, s = np.cos(base[5]), np.sin(base[5])
        d = pts[:, :2] - base[:2]
        bx, by = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
        m = cfg.self_filter_margin
        body = (np.abs(bx) < robot.LENGTH_M / 2 + m) & (np.abs(by) < robot.WIDTH_M / 2 + m) & (pts[:, 2] - base[2] < robot.TOP_M)
        keep = ~body & (np.einsum("ij,ij->i", pts - org, pts - org) <= cfg.max_range**2)
        self.stats.self_points += int(body.sum())
        pts, org = pts[keep], org[keep]

        cells = np.floor(pts[:, :2] / res).astype(np.int64)
        flat, inside = self._ring(cells)
        g = self.ground.reshape(-1)
        np.fmin.at(g, flat[inside], pts[inside, 2].astype(np.float32))
        ground = self._local_ground(cells, inside, base[2])
        h = pts[:, 2] - ground
        layers = np.asarray(cfg.layers)
        layer = np.searchsorted(layers, h, side="left") - 1  # (lo, hi] → index; -1 below, K above
        K = len(layers) - 1
        obstacle = (layer >= 0) & (layer < K) & inside
        self.stats.obstacle_points += int(obstacle.sum())

        # ray clearing, all layers in one sweep of the polar raster about the centre cell
        centre = (org.mean(0) if len(org) else base)[:2]
        centre_cell = np.floor(centre / res).astype(np.int64)
        o, e, gz, ext = org, pts, ground, h <= cfg.obstacle_min
        if len(nr_d):
            near_hit = self._nearest_hits(centre, pts[obstacle])
            o = np.concatenate([o, nr_o])
            e = np.concatenate([e, self._cap_no_returns(centre, nr_o, nr_d, near_hit)])
            gz = np.concatenate([gz, np.full(len(nr_o), base[2])])
            ext = np.concatenate([ext, np.zeros(len(nr_o), bool)])
        free = self._sweep(o, e, gz, ext, self._polar_table(centre, centre_cell))  # (K, 2R+1, 2R+1)
        win = centre_cell[:, None] + self._offsets[None, :]  # (2, 2R+1) world cell indices swept
        inwin = ((win[0] >= self.origin[0]) & (win[0] < self.origin[0] + n))[:, None] & \
                ((win[1] >= self.origin[1]) & (win[1] < self.origin[1] + n))[None, :]
        ring = (win[0] % n)[:, None] * n + (win[1] % n)[None, :]
        if cfg.footprint_free:
            ix, iy = np.meshgrid(self._offsets, self._offsets, indexing="ij")
            cx = (centre_cell[0] + ix + 0.5) * res - base[0]
            cy = (centre_cell[1] + iy + 0.5) * res - base[1]
            fx, fy = c * cx + s * cy, -s * cx + c * cy
            free |= ((np.abs(fx) < robot.LENGTH_M / 2) & (np.abs(fy) < robot.WIDTH_M / 2))[None]
        for k in range(K):
            lo_flat = self.logodds[k].reshape(-1)
            hit = np.zeros(n * n, bool)
            hit[flat[obstacle & (layer == k)]] = True
            fr = ring[free[k] & inwin]
            fr = fr[~hit[fr]]
            lo_flat[hit] += self._l_hit
            lo_flat[fr] += self._l_miss
        np.clip(self.logodds, self._l_min, self._l_max, out=self.logodds)
        self.stats.scans += 1
        self.stats.points += len(scan.points)

    def _local_ground(self, cells: np.ndarray, inside: np.ndarray, base_z: float) -> np.ndarray:
        """Ground height under each point (n,): the lowest of its 3 x 3 ground cells, clamped to
        [base - ground_window, base + ground_rise]; ``base_z`` where nothing was seen."""
        n = self.cfg.map_cells
        low = np.full(len(cells), np.inf)
        ci = cells[inside]
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                v = self.ground[(ci[:, 0] + di) % n, (ci[:, 1] + dj) % n]
                low[inside] = np.fmin(low[inside], v)
        low = np.where(np.isfinite(low), low, base_z)
        return np.clip(low, base_z - self.cfg.ground_window, base_z + self.cfg.ground_rise)

    def _may_clear(self, nr: np.ndarray) -> np.ndarray:
        """(m,) no-return beams worth de-skewing on a planar trajectory: the others rise out of the
        band above the footprint (their height gain does not depend on the gimbal or the yaw)."""
        d = np.column_stack([nr["x"], nr["y"], nr["z"]]).astype(np.float64)
        dz = d @ self.sensor.tilt_matrix()[2]
        rise = self.cfg.obstacle_max - self.sensor.mount_xyz[2] + 0.02
        with np.errstate(divide="ignore", invalid="ignore"):
            reach = rise / dz * np.sqrt(np.maximum(0.0, 1 - dz**2))
        return ~((dz > 0) & (reach < robot.WIDTH_M / 2)) | ~np.isfinite(d).all(1)

    def _into_body(self, o: np.ndarray, d: np.ndarray, base: np.ndarray) -> np.ndarray:
        """(n,) whether beams o + t d point into the robot's own body or payload: a real VLP-16
        gives no return there (closer than its minimum range), which says nothing about the world."""
        c, s = np.cos(base[5]), np.sin(base[5])
        rel = o - base[:3]
        ob = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]])
        db = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])
        hit = np.zeros(len(o), bool)
        # from above the body, only beams descending steeper than its nearest top edge can reach it
        mx, my, mz = self.sensor.mount_xyz
        slopes = [(mz - hi[2]) / np.hypot(max(abs(lo[0]), abs(hi[0])) + abs(mx), max(abs(lo[1]), abs(hi[1])) + abs(my))
                  for lo, hi in ROBOT_BOXES]
        steep = max(0.0, min(slopes)) * 0.9
        down = np.flatnonzero(db[:, 2] < -steep / np.sqrt(1 + steep**2))
        for lo, hi in ROBOT_BOXES:  # the body's exact boxes: the sensor sits just above the payload
            hit[down] |= np.isfinite(ray_box_distance(ob[down], db[down], lo - 0.01, hi + 0.01))
        return hit

    def _nearest_hits(self, centre: np.ndarray, hits: np.ndarray) -> np.ndarray:
        """(n_t,) nearest obstacle return per polar bearing bin (inf where none)."""
        d = hits[:, :2] - centre
        ti = np.floor((np.arctan2(d[:, 1], d[:, 0]) + np.pi) * (self._n_t / (2 * np.pi))).astype(np.int64) % self._n_t
        near = np.full(self._n_t, np.inf)
        np.minimum.at(near, ti, np.hypot(d[:, 0], d[:, 1]))
        return near

    def _cap_no_returns(self, centre, o, d, near_hit) -> np.ndarray:
        """End points of no-return beams: ``no_return_clear_m`` along the beam, but never past the
        nearest obstacle return on the same bearing (a dropped beam does not see through a wall)."""
        e = o + d * self.cfg.no_return_clear_m
        de = e[:, :2] - centre
        ti = np.floor((np.arctan2(de[:, 1], de[:, 0]) + np.pi) * (self._n_t / (2 * np.pi))).astype(np.int64) % self._n_t
        r_e = np.hypot(de[:, 0], de[:, 1])
        scale = np.minimum(1.0, np.maximum(near_hit[ti] - self.cfg.res, 0.0) / np.maximum(r_e, 1e-9))
        return o + (e - o) * scale[:, None]

    def _sweep(self, o: np.ndarray, e: np.ndarray, gz: np.ndarray, extend: np.ndarray, table: np.ndarray) -> np.ndarray:
        """(K, 2R+1, 2R+1) masks of the cells (``table``: their polar bins) that rays o→e (n, 3)
        pass through in each layer (heights above ``gz`` (n,)), swept on the polar raster.

        Each ray is laid from the raster's centre along its own bearing, its distance from its
        origin growing linearly along it, so clipping in height is clipping of [0, |e - o|].
        ``extend`` rays (ground hits) also cover their own end in the lowest layer."""
        n_t, n_r, K = self._n_t, self._n_r, len(self.cfg.layers) - 1
        v = e[:, :2] - o[:, :2]
        r_o, r_e = np.zeros(len(v)), np.hypot(v[:, 0], v[:, 1])
        ti = np.floor((np.arctan2(v[:, 1], v[:, 0]) + np.pi) * (n_t / (2 * np.pi))).astype(np.int64) % n_t
        z_o, dz = o[:, 2] - gz, e[:, 2] - o[:, 2]
        layers = np.asarray(self.cfg.layers)[:, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            s_at = (layers - z_o) / dz  # (K+1, n) where the ray crosses each boundary
        flat_ray = dz == 0
        up = dz > 0
        s_lo, s_hi = np.where(up, s_at[:-1], s_at[1:]), np.where(up, s_at[1:], s_at[:-1])
        inside_flat = (z_o > layers[:-1]) & (z_o <= layers[1:])
        s_lo = np.where(flat_ray, np.where(inside_flat, 0.0, 1.0), s_lo)
        s_hi = np.where(flat_ray, np.where(inside_flat, 1.0, 0.0), s_hi)
        s0, s1 = np.clip(s_lo, 0, 1), np.clip(s_hi, 0, 1)
        s1[0] = np.where(extend, 1.0, s1[0])
        dr = r_e - r_o
        w = n_r + 1
        r0 = np.minimum(((r_o + s0 * dr) / self.cfg.polar_m).astype(np.int64), n_r)
        r1 = np.minimum(((r_o + s1 * dr) / self.cfg.polar_m).astype(np.int64) + 1, n_r)
        live = (s1 > s0) & (r1 > r0)
        k_idx = np.broadcast_to(np.arange(K)[:, None], live.shape)[live]
        base = (k_idx * n_t + np.broadcast_to(ti, live.shape)[live]) * w
        size = K * n_t * w
        diff = np.bincount(base + r0[live], minlength=size).astype(np.int32)
        diff -= np.bincount(base + r1[live], minlength=size).astype(np.int32)
        polar = np.cumsum(diff.reshape(K, n_t, w), axis=2, dtype=np.int32) > 0
        polar[:, :, -1] = False
        return polar.reshape(K, -1)[:, table]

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
        """Three-state robot-centric crops at believed ``poses`` (N, 3) → (N, 80, 80) uint8."""
        return crop(self.state_raster(), poses)

    def grids(self, poses: np.ndarray) -> np.ndarray:
        """Policy grids at ``poses`` (N, 3) → (N, 80, 80) uint8: 0 known free, 1 unknown or occupied
        (the same signature and encoding as :func:`ground_truth_grids`)."""
        return (self.states(poses) != FREE).astype(np.uint8)

    def grid(self, pose) -> np.ndarray:
        """One policy grid at ``pose`` (3,) → (80, 80)."""
        return self.grids(np.asarray(pose, float)[None])[0]

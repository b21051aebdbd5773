"""The simulated Velodyne (VLP-16 by default) on its spinning mount, raycast against a world with open3d (Embree).

Per firing: the laser's direction in the ``velodyne`` frame (with jitter and divergence sub-rays),
the velodyne frame at that instant from the gimbal angle and the interpolated robot pose, one
``RaycastingScene.cast_rays`` call per revolution, then returns formed from the sub-ray hits
(mixed pixels, strongest/last/dual), range noise, drop and intensity. The robot's body and
payload (boxes in base_link) occlude beams and return points like any surface; beams that stop at
them are found analytically and not cast (see :meth:`LidarSimulator.hits`).
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from gapperc import robot
from gapperc.errors import SensorError
from gapperc.sensors.kernels import (NO_OFFSET, Knots, body_hits, central_returns, fill_clouds, fire, frames,
                                     merge_hits, split_at_body)
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.noise import NoiseConfig
from gapperc.sensors.scan import POINT_DTYPE, Scan
from gapperc.sensors.trajectory import Trajectory
from gapperc.world.measure import raycasting_scene
from gapperc.world.world import World

ROBOT_REFLECTIVITY = 0.3
_AT_REST = Knots(np.zeros(1), np.zeros((1, 6)))
"""A trajectory that stays at the origin: frames in base_link."""


@dataclass(frozen=True)
class Beams:
    """Firings of one time window: the rays in ``map`` and what the returns need. ``rotate`` maps
    velodyne-frame vectors (n, 3) of the firings ``idx`` to map."""

    t: np.ndarray        # (B,) s
    laser: np.ndarray    # (B,) laser id
    dv: np.ndarray       # (B, 3) unit direction in the velodyne frame (jittered)
    ov_z: np.ndarray     # (B,) laser origin offset along velodyne z
    rays: np.ndarray     # (B, 6) float32 origin and direction in map
    t_body: np.ndarray   # (B,) float32 range to the robot's own body, inf where missed (or not simulated)
    rotate: object       # (idx, vecs) -> vecs in map
    base_ray: object     # (idx) -> (origins, directions) in base_link

    @property
    def ow(self) -> np.ndarray:
        return self.rays[:, :3]

    @property
    def dw(self) -> np.ndarray:
        return self.rays[:, 3:]


class LidarSimulator:
    """Simulates scans of ``world`` along a ``trajectory``; ``seed`` fixes every random draw."""

    def __init__(self, world: World, sensor: SensorConfig = SensorConfig(), noise: NoiseConfig = NoiseConfig(),
                 *, seed: int = 0, self_occlusion: bool = True, threads: int | None = None):
        self.world, self.sensor, self.noise = world, sensor, noise
        self.self_occlusion = self_occlusion
        self.threads = threads if threads is not None else (os.cpu_count() or 1)
        self.seed = seed
        rng = np.random.default_rng([seed, 0])
        self.model = sensor.lidar
        n_lasers = self.model.lasers
        self.bias = rng.normal(0.0, noise.range_bias_sigma, n_lasers) if noise.range_bias_sigma > 0 \
            else np.zeros(n_lasers)
        if noise.range_bias:
            if len(noise.range_bias) != n_lasers:
                raise SensorError(f"noise range_bias has {len(noise.range_bias)} values, the {self.model.name} "
                                  f"has {n_lasers} lasers")
            self.bias = self.bias + np.asarray(noise.range_bias, np.float64)
        self.scene = raycasting_scene(world)
        self.face_reflectivity = np.append(world.face_reflectivity, ROBOT_REFLECTIVITY).astype(np.float32)
        self._tilt = sensor.kernel_params.tilt
        self._tables: dict = {}
        self._elev = np.deg2rad(self.model.elevation_deg)
        h, v = noise.divergence
        n = noise.subrays if noise.n_subrays > 1 else 1
        g = (np.arange(n) - (n - 1) / 2) / n if n > 1 else np.zeros(1)
        gu, gv = np.meshgrid(g * h, g * v, indexing="ij")
        self._sub_u, self._sub_v = gu.ravel(), gv.ravel()
        w = np.exp(-0.5 * ((gu / max(h / 4, 1e-12)) ** 2 + (gv / max(v / 4, 1e-12)) ** 2)).ravel()
        self._sub_w = (w / w.sum()).astype(np.float32)
        self._centre = int(np.argmin(np.abs(self._sub_u) + np.abs(self._sub_v)))

    # -- geometry -------------------------------------------------------------------------------
    def _table(self, window: float):
        """Firing offsets from the revolution start (B,), laser ids, unit directions (B, 3) in the
        velodyne and lidar_mount frames, laser origin offsets (B,) and rings (B,). Every revolution
        restarts its firing cycles at ``puck_azimuth0``, as the driver cuts revolutions at a fixed
        azimuth, so the table is computed once per window."""
        key = round(window, 9)
        if key not in self._tables:
            m = self.model
            rel, laser = m.firing_times(0.0, window)
            if self.sensor.firing_stride > 1:
                kept = (np.arange(len(rel)) // m.lasers) % self.sensor.firing_stride == 0
                rel, laser = rel[kept], laser[kept]
            el = self._elev[laser]
            az = self.sensor.puck_azimuth(rel) + np.deg2rad(m.azimuth_offset_deg)[laser]
            ce = np.cos(el)
            dv = np.column_stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)])
            self._tables[key] = (rel, laser, dv, dv @ self._tilt.T, m.vertical_offset_m[laser], m.ring[laser])
        return self._tables[key]

    def _rng(self, t0: float) -> np.random.Generator:
        """The random stream of the revolution starting at ``t0``: a pure function of seed and start,
        so revolutions can be simulated in any order, in parallel, with the same bytes."""
        return np.random.default_rng([self.seed, 1, int(round(t0 * 1e6))])

    def beams(self, trajectory: Trajectory, t0: float, t1: float, rng: np.random.Generator | None = None) -> Beams:
        """Every firing in [t0, t1) with its ray in map (the sensor pose at each firing)."""
        rel, laser, dv, dm, ov_z, _ = self._table(t1 - t0)
        t = t0 + rel
        if self.noise.angle_sigma > 0:
            rng = rng or self._rng(t0)
            dv = dv + rng.normal(0.0, self.noise.angle_sigma, dv.shape)
            dv /= np.linalg.norm(dv, axis=1, keepdims=True)
            dm = dv @ self._tilt.T
        mount, knots = self.sensor.kernel_params, trajectory.knots
        rays = np.empty((len(t), 6), np.float32)
        t_body = np.full(len(t), np.inf, np.float32)
        fire(dm, ov_z, rel, t0, knots, mount, robot.BODY_BOXES, rays, t_body if self.self_occlusion else t_body[:0])

        def rotate(idx, vecs):
            flat = vecs.reshape(-1, 3)
            times = np.repeat(rel[idx], len(flat) // max(len(idx), 1))
            out, org = np.empty_like(flat), np.empty_like(flat)
            frames(*flat.T, NO_OFFSET, times, t0, knots, mount, False, out, org)
            return out.reshape(vecs.shape)

        def base_ray(idx):
            o, d = np.empty((len(idx), 3)), np.empty((len(idx), 3))
            frames(*dv[idx].T, ov_z[idx], rel[idx], t0, _AT_REST, mount, False, d, o)
            return o, d

        return Beams(t, laser, dv, ov_z, rays, t_body, rotate, base_ray)

    def _cast(self, rays: np.ndarray):
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays, np.float32).reshape(-1, 6)))
        t_hit = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        nrm = ans["primitive_normals"].numpy()
        prim[~np.isfinite(t_hit)] = -1
        return t_hit, prim, nrm

    def hits(self, b: Beams):
        """What each beam's central ray hits first, the robot's body included: range (B,) float32
        (``inf``: nothing), primitive (B,) (the body is the last; -1 nothing), incidence cosine (B,)
        and reflectivity (B,). Only beams that miss the body are cast in full; for those that reach
        it, a probe from the body back to the sensor asks whether the world lies in front (it does
        where the world reaches into the robot's space, rarely), unless the world is nowhere near
        them. The probes mostly fly off into the sky, which costs Embree far less than full beams
        that would go on to the ground."""
        n, body_prim = len(b.t), len(self.face_reflectivity) - 1
        t_hit, prim, cos_inc, refl = body_hits(b.t_body, body_prim, self.face_reflectivity)
        cast, idx, bounds = np.empty((n, 6), np.float32), np.empty(n, np.int64), np.empty((2, 3), np.float32)
        n_w = split_at_body(b.rays, b.t_body, cast, idx, bounds)
        if n_w < n:  # no probe can meet the world when none of it comes near the box that holds them all
            centre, reach = bounds.mean(0, keepdims=True), np.linalg.norm(bounds[1] - bounds[0]) / 2
            if self.scene.compute_distance(o3d.core.Tensor.from_numpy(centre)).numpy()[0] > reach * 1.001 + 1e-4:
                cast = cast[:n_w]
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(cast))
        t_cast = ans["t_hit"].numpy()
        ray = ans["primitive_ids"].numpy(), ans["primitive_normals"].numpy()
        merge_hits(idx[:n_w], t_cast[:n_w], ray[0][:n_w], ray[1][:n_w], b.dw, self.face_reflectivity,
                   t_hit, prim, cos_inc, refl)
        front = idx[n_w:len(t_cast)][t_cast[n_w:] < 1.0]
        if len(front):
            th, pr, nm = self._cast(b.rays[front])
            merge_hits(front, th, pr, nm, b.dw, self.face_reflectivity, t_hit, prim, cos_inc, refl)
        return t_hit, prim, cos_inc, refl

    # -- simulation -----------------------------------------------------------------------------
    def returns_per_beam(self) -> int:
        """The most returns one beam can give: 2 in dual mode."""
        return 2 if self.sensor.return_mode == "dual" else 1

    def scan(self, trajectory: Trajectory, t0: float, t1: float | None = None, *, out=None) -> Scan:
        """Simulate the firings in [t0, t1) (default: one puck revolution) as one Scan. With ``out``
        (points (m,) POINT_DTYPE, world (m, 3) float32; m at least the firings times
        :meth:`returns_per_beam`) the clouds are views of those arrays."""
        if t1 is None:
            t1 = t0 + self.sensor.revolution_s
        if not t1 > t0:
            raise SensorError(f"empty time window [{t0}, {t1})")
        nz = self.noise
        rng = self._rng(t0) if nz.random else None
        b = self.beams(trajectory, t0, t1, rng)
        dw = b.dw
        t_hit, prim, cos_inc, refl = self.hits(b)
        r_min, r_max = self.sensor.range_min, self.sensor.range_max
        hit = t_hit <= r_max
        # returns: list of (beam index, range, energy share) tuples as arrays
        if nz.n_subrays > 1:
            beam_idx, ranges, inten = self._divergent_returns(b, dw, t_hit, prim, refl, cos_inc, hit)
        else:
            beam_idx, ranges, inten = central_returns(t_hit, refl, cos_inc, r_max)
        # range noise: along the ray, per laser bias plus Gaussian
        if nz.range_sigma > 0 or nz.range_bias_sigma > 0 or nz.range_bias:
            ranges = ranges + self.bias[b.laser[beam_idx]] + rng.normal(0.0, nz.range_sigma, len(ranges))
        # drop: random, with range and grazing incidence (per beam: all its returns go together)
        ok = (ranges >= r_min) & (ranges <= r_max)
        if nz.drop_rate > 0 or np.isfinite(nz.drop_range) or nz.drop_grazing > 0:
            keep_p = np.full(len(b.t), 1.0 - nz.drop_rate)
            if np.isfinite(nz.drop_range):
                keep_p *= np.exp(-(np.where(hit, t_hit, 0.0) / nz.drop_range) ** 2)
            if nz.drop_grazing > 0:
                keep_p *= np.where(hit, 1.0 - np.exp(-cos_inc / nz.drop_grazing), 1.0)
            ok &= (rng.random(len(b.t)) < keep_p)[beam_idx]
        beam_idx, ranges, inten = beam_idx[ok], ranges[ok], inten[ok]
        n_returned = np.count_nonzero(np.bincount(beam_idx, minlength=len(b.t))) if len(beam_idx) else 0
        n_ret, n_no = len(beam_idx), len(b.t) - n_returned
        if out is None:
            out = np.empty(n_ret + n_no, POINT_DTYPE), np.empty((n_ret, 3), np.float32)
        slab, w_slab = out
        pts, no, world = slab[:n_ret], slab[n_ret:n_ret + n_no], w_slab[:n_ret]
        rel, _, _, _, _, ring = self._table(t1 - t0)
        fill_clouds(beam_idx, ranges, inten, b.dv, b.ov_z, ring, rel, b.rays, pts, world, no)
        return Scan(float(t0), pts, no, world)

    def _divergent_returns(self, b: Beams, dw, t_hit, prim, refl, cos_inc, hit):
        """Sub-rays across each beam's footprint → (beam index, range, intensity) of its returns."""
        nz = self.noise
        n_beams, n_subs = len(b.t), len(self._sub_w)
        if nz.divergence_adaptive:
            # the footprint (3 mrad) is about one azimuth step wide and far narrower than the 2° between
            # lasers, so an edge inside it shows as a range jump to the same laser's next firing
            r = np.where(hit, t_hit, np.float32(1e6))
            L = self.model.lasers
            a, c = r[:-L], r[L:]
            jump = np.abs(a - c) > nz.edge_threshold * np.minimum(a, c)
            edge = np.zeros(n_beams, bool)
            edge[:-L] |= jump
            edge[L:] |= jump
            if n_beams >= 2 * L:  # a revolution's first and last cycles are neighbours in azimuth
                a, c = r[:L], r[-L:]
                wrap = np.abs(a - c) > nz.edge_threshold * np.minimum(a, c)
                edge[:L] |= wrap
                edge[-L:] |= wrap
            sel = np.flatnonzero(edge)
        else:
            sel = np.arange(n_beams)
        # sub-ray directions: offsets along the puck's azimuth and elevation directions, in map
        d_centre = b.dv[sel]
        across = np.column_stack([-d_centre[:, 1], d_centre[:, 0], np.zeros(len(d_centre))])
        across /= np.maximum(np.linalg.norm(across, axis=1, keepdims=True), 1e-12)
        up = np.cross(d_centre, across)
        d_sub = (d_centre[:, None, :] + self._sub_u[None, :, None] * across[:, None, :]
                 + self._sub_v[None, :, None] * up[:, None, :])
        d_sub_w = b.rotate(sel, d_sub)
        o_sub = np.broadcast_to(b.ow[sel][:, None, :], d_sub_w.shape)
        t_sub, prim_sub, normal_sub = self._cast(np.concatenate([o_sub, d_sub_w], axis=-1))
        t_sub, prim_sub = t_sub.reshape(len(sel), n_subs), prim_sub.reshape(len(sel), n_subs)
        normal_sub = normal_sub.reshape(len(sel), n_subs, 3)
        if self.self_occlusion:  # the body is centimetres away: the central ray decides for the footprint
            body = prim[sel] == len(self.face_reflectivity) - 1
            t_sub[body], prim_sub[body] = t_hit[sel][body, None], prim[sel][body, None]
            normal_sub[body] = -dw[sel][body, None, :]
        hit_sub = np.isfinite(t_sub) & (t_sub <= self.sensor.range_max)
        cos_sub = np.abs(np.einsum("ksi,ksi->ks", normal_sub, d_sub_w))
        energy = (self._sub_w * self.face_reflectivity[prim_sub] * cos_sub
                  / np.maximum(np.where(hit_sub, t_sub, 1.0), 1.0) ** 2)
        energy = np.where(hit_sub, energy, 0.0)
        weight = np.where(hit_sub, self._sub_w, 0.0)
        with np.errstate(all="ignore"):
            r_first = np.where(hit_sub, t_sub, np.inf).min(axis=1)
            r_last = np.where(hit_sub, t_sub, -np.inf).max(axis=1)
            split = (r_last - r_first) > nz.merge_distance
            mid = (r_first + r_last) / 2
            near = hit_sub & (~split[:, None] | (t_sub <= mid[:, None]))
            far = hit_sub & split[:, None] & (t_sub > mid[:, None])
            out = []
            for surface in (near, far):
                energy_in = (energy * surface).sum(1)
                weight_in = (weight * surface).sum(1)
                ranges = (energy * surface * np.where(surface, t_sub, 0)).sum(1) / energy_in
                inten = (weight * surface * self.face_reflectivity[prim_sub] * cos_sub).sum(1) / weight_in
                out.append((energy_in, weight_in >= nz.min_return_fraction, ranges, inten))
        (en_n, ok_n, r_n, i_n), (en_f, ok_f, r_f, i_f) = out  # the near and the far surface
        mode = self.sensor.return_mode
        if mode == "strongest":
            pick_far = ok_f & (~ok_n | (en_f > en_n))
            ok = ok_n | ok_f
            r_sel, i_sel = np.where(pick_far, r_f, r_n), np.where(pick_far, i_f, i_n)
            idx_s, r_s, i_s = sel[ok], r_sel[ok], i_sel[ok]
        elif mode == "last":
            ok = ok_n | ok_f
            r_sel, i_sel = np.where(ok_f, r_f, r_n), np.where(ok_f, i_f, i_n)
            idx_s, r_s, i_s = sel[ok], r_sel[ok], i_sel[ok]
        else:  # dual: both surfaces where both return
            idx_s = np.concatenate([sel[ok_n], sel[ok_f]])
            r_s = np.concatenate([r_n[ok_n], r_f[ok_f]])
            i_s = np.concatenate([i_n[ok_n], i_f[ok_f]])
        # beams outside the adaptive selection: the central ray for the whole footprint
        rest = np.ones(n_beams, bool)
        rest[sel] = False
        rest &= hit
        idx = np.concatenate([idx_s, np.flatnonzero(rest)])
        ranges = np.concatenate([r_s, t_hit[rest]]).astype(np.float64)
        inten = np.concatenate([i_s, (refl * cos_inc)[rest]])
        order = np.argsort(idx, kind="stable")
        return idx[order], ranges[order], inten[order]

    def simulate(self, trajectory: Trajectory, duration: float, *, t_start: float = 0.0, progress=None) -> list[Scan]:
        """Consecutive revolutions covering [t_start, t_start + duration). Their clouds are views of
        one block: a large block is mapped in huge pages, many small ones page by page, which on a VM
        costs about as much as simulating the points (a scan kept alone keeps the block alive; copy
        its arrays to keep just them)."""
        T = self.sensor.revolution_s
        n = max(1, int(np.ceil(duration / T - 1e-9)))
        windows = [(t_start + k * T, t_start + min((k + 1) * T, duration)) for k in range(n)]
        ends = np.cumsum([0] + [len(self._table(t1 - t0)[0]) * self.returns_per_beam() for t0, t1 in windows])
        slab, w_slab = np.empty(ends[-1], POINT_DTYPE), np.empty((ends[-1], 3), np.float32)

        def one(k):
            part = slice(ends[k], ends[k + 1])
            scan = self.scan(trajectory, *windows[k], out=(slab[part], w_slab[part]))
            if progress is not None:
                progress(1)
            return scan

        if n < 4 or self.threads <= 1:
            return [one(k) for k in range(n)]
        # numpy releases the GIL: revolutions in threads use every core (Embree already does)
        with ThreadPoolExecutor(self.threads) as pool:
            return list(pool.map(one, range(n)))

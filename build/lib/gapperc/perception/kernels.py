"""The mapper's inner loops, compiled with numba: one pass over a scan's beams, one over the
clearing window. What they compute, and every threshold, is described in :mod:`.mapper`; these
functions only make it fast (a scan of 30,000 beams in about a millisecond on one core).

All lengths in m, angles in rad, world cells of ``res`` with ring index ``(ix % n) * n + iy % n``.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from gapperc.sensors.kernels import ray_box

_JIT = dict(cache=True, nogil=True, error_model="numpy")
TWO_PI = 2.0 * math.pi


@njit(inline="always", **_JIT)
def bearing_bin(x, y, n_t):
    """Polar bearing bin (0 .. n_t-1) of the direction (x, y): atan2 by a minimax polynomial
    (error about 1e-5 rad, a thousandth of a 0.5° bin), several times cheaper than libm's."""
    ax, ay = abs(x), abs(y)
    hi, lo = max(ax, ay), min(ax, ay)
    a = lo / hi if hi > 0.0 else 0.0
    a2 = a * a
    ang = a * (0.9998660 + a2 * (-0.3302995 + a2 * (0.1801410 + a2 * (-0.0851330 + a2 * 0.0208351))))
    if ay > ax:
        ang = 0.5 * math.pi - ang
    if x < 0.0:
        ang = math.pi - ang
    if y < 0.0:
        ang = -ang
    b = int((ang + math.pi) * (n_t / TWO_PI))
    return b - n_t if b >= n_t else b


@njit(**_JIT)
def _ring_rows(origin, n):
    """Ring row of every window offset u = -1 .. n (index u + 1): (origin + u) mod n."""
    rows = np.empty(n + 2, np.int64)
    for u in range(-1, n + 1):
        rows[u + 1] = (origin + u) % n
    return rows


@njit(**_JIT)
def may_clear(x, y, z, tilt_z, rise, half_w, body_slope, tilt):
    """(m,) bool: which no-return beams, unit vectors (x, y, z) in ``velodyne``, may clear anything;
    the others need no de-skewing. The gimbal turns about the base's z axis, so a beam's climb
    ``dz = tilt_z · v`` per metre in base_link depends on neither the gimbal nor the yaw, and in
    map it is within ``tilt`` (the most the base's z axis leans, rad) of that. A beam climbing out
    of the band (``rise`` m above the sensor) before it leaves the footprint (``half_w`` m) clears
    nothing, nor does one descending more steeply than ``body_slope``, which lands on the robot's
    own body whatever its bearing. Non-finite beams are kept (the fusion counts and drops them)."""
    out = np.empty(len(x), np.bool_)
    for i in range(len(x)):
        dz = tilt_z[0] * x[i] + tilt_z[1] * y[i] + tilt_z[2] * z[i]
        up = dz - tilt
        out[i] = not ((up > 0.0 and rise * math.sqrt(max(0.0, 1.0 - up * up)) < half_w * up)
                      or (dz < 0.0 and -dz > body_slope * math.sqrt(max(0.0, 1.0 - dz * dz))))
    return out


class FusionParams(NamedTuple):
    """The scalar parameters of :func:`fuse_scan`, built by ``PerceptionConfig.kernel_params``
    (every field is documented on :class:`~.mapper.PerceptionConfig`)."""

    res: float
    map_cells: int
    margin: float
    half_l: float
    half_w: float
    top: float
    max_range: float
    obstacle_min: float
    obstacle_max: float
    ground_window: float
    ground_rise: float
    clear_m: float
    polar_m: float
    n_bearings: int
    n_ranges: int
    radius_cells: int
    footprint_free: bool
    steep: float
    """Slope (descent per horizontal metre) beyond which a no-return beam may land on the body."""
    l_hit: float
    l_miss: float
    l_min: float
    l_max: float


@njit(**_JIT)
def fuse_scan(pts, org, nr_d, nr_o, base, logodds, ground, stamp, scan_id, origin, diff, P, layers, boxes, out_stats):
    """Fuse one de-skewed scan into the ring-buffer map, in place.

    ``pts``/``org`` (n, 3) returns and their sensor origins, ``nr_d``/``nr_o`` (m, 3) no-return
    beams (unit directions, origins), ``base`` (6,) the believed pose at mid-scan, ``logodds``
    (K, n*n) float32, ``ground`` (n*n,) float32 lowest return per cell (NaN: none), ``stamp``
    (K, n*n) the last scan id that hit each cell, ``origin`` (2,) world cell of the window's low
    corner, ``diff`` (n_t, n_r + 1, K) int32 scratch, all zero (and left so), ``P`` the
    :class:`FusionParams`, ``layers`` (K + 1,) band heights, ``boxes`` (2, 2, 3) the robot's body.
    ``out_stats`` (3,) receives rejected non-finite, self and obstacle point counts.
    """
    rx_of, ry_of = _ring_rows(origin[0], P.map_cells), _ring_rows(origin[1], P.map_cells)
    keep, flat, inside, cx_of, cy_of, centre_x, centre_y, n_bad, n_self = _select_returns(
        pts, org, base, ground, origin, rx_of, ry_of, P)
    gz, extend, near, n_obs = _hit_returns(pts, keep, flat, inside, cx_of, cy_of, base, ground, logodds, stamp,
                                           scan_id, rx_of, ry_of, layers, centre_x, centre_y, P)
    reach = _lay_rays(pts, org, keep, gz, extend, nr_d, nr_o, base, near, centre_x, centre_y, layers, boxes, diff, P)
    free = _free_bits(diff, reach, len(layers) - 1)
    _miss_window(free, reach, base, logodds, stamp, scan_id, origin, rx_of, ry_of, centre_x, centre_y,
                 len(layers) - 1, P)
    out_stats[0], out_stats[1], out_stats[2] = n_bad, n_self, n_obs


@njit(**_JIT)
def _select_returns(pts, org, base, ground, origin, rx_of, ry_of, P):
    """Reject non-finite returns, the robot itself and far points; lower the ground layer under the
    rest. Returns the kept mask, each return's ring cell and window cell, the mean sensor position
    of the kept returns (the polar raster's centre) and the non-finite and self counts."""
    res, n = P.res, P.map_cells
    c, s = math.cos(base[5]), math.sin(base[5])
    m = len(pts)
    keep = np.zeros(m, np.bool_)
    flat = np.empty(m, np.int64)
    inside = np.zeros(m, np.bool_)
    cx_of, cy_of = np.empty(m, np.int64), np.empty(m, np.int64)
    n_bad = n_self = n_kept = 0
    sx = sy = 0.0
    for i in range(m):
        px, py, pz, ox, oy, oz = pts[i, 0], pts[i, 1], pts[i, 2], org[i, 0], org[i, 1], org[i, 2]
        if not (np.isfinite(px) and np.isfinite(py) and np.isfinite(pz)
                and np.isfinite(ox) and np.isfinite(oy) and np.isfinite(oz)):
            n_bad += 1
            continue
        dx, dy = px - base[0], py - base[1]
        bx, by = c * dx + s * dy, -s * dx + c * dy
        if abs(bx) < P.half_l + P.margin and abs(by) < P.half_w + P.margin and pz - base[2] < P.top:
            n_self += 1
            continue
        if (px - ox) ** 2 + (py - oy) ** 2 + (pz - oz) ** 2 > P.max_range * P.max_range:
            continue
        keep[i] = True
        n_kept += 1
        sx += ox
        sy += oy
        ix, iy = int(math.floor(px / res)), int(math.floor(py / res))
        u, v = ix - origin[0], iy - origin[1]
        if 0 <= u < n and 0 <= v < n:
            cx_of[i], cy_of[i] = u, v
            flat[i] = rx_of[u + 1] * n + ry_of[v + 1]
            inside[i] = True
            g, z32 = ground[flat[i]], np.float32(pz)
            if not g <= z32:
                ground[flat[i]] = z32
    centre_x, centre_y = (sx / n_kept, sy / n_kept) if n_kept else (base[0], base[1])
    return keep, flat, inside, cx_of, cy_of, centre_x, centre_y, n_bad, n_self


@njit(**_JIT)
def _hit_returns(pts, keep, flat, inside, cx_of, cy_of, base, ground, logodds, stamp, scan_id, rx_of, ry_of, layers,
                 centre_x, centre_y, P):
    """The local ground, layer and obstacle flag of each kept return; its hit into the map (once a
    cell per scan). Returns the ground height per return, whether it extends its ray into its own
    cell (a ground hit), the nearest obstacle per bearing and the obstacle count."""
    n, n_t, K = P.map_cells, P.n_bearings, len(layers) - 1
    l_hit, l_min, l_max = np.float32(P.l_hit), np.float32(P.l_min), np.float32(P.l_max)
    m = len(pts)
    gz = np.empty(m)
    extend = np.zeros(m, np.bool_)
    near = np.full(n_t, np.inf)
    n_obs = 0
    for i in range(m):
        if not keep[i]:
            continue
        low = np.inf
        if inside[i]:
            for di in range(3):
                row = rx_of[cx_of[i] + di] * n
                for dj in range(3):
                    v = ground[row + ry_of[cy_of[i] + dj]]
                    if v < low:
                        low = v
        if not np.isfinite(low):
            low = base[2]
        g = min(max(low, base[2] - P.ground_window), base[2] + P.ground_rise)
        gz[i] = g
        h = pts[i, 2] - g
        extend[i] = h <= P.obstacle_min
        k = -1
        while k < K and h > layers[k + 1]:
            k += 1
        if 0 <= k < K and inside[i]:
            n_obs += 1
            f = flat[i]
            if stamp[k, f] != scan_id:
                stamp[k, f] = scan_id
                logodds[k, f] = min(max(logodds[k, f] + l_hit, l_min), l_max)
            b = bearing_bin(pts[i, 0] - centre_x, pts[i, 1] - centre_y, n_t)
            near[b] = min(near[b], math.sqrt((pts[i, 0] - centre_x) ** 2 + (pts[i, 1] - centre_y) ** 2))
    return gz, extend, near, n_obs


@njit(**_JIT)
def _lay_rays(pts, org, keep, gz, extend, nr_d, nr_o, base, near, centre_x, centre_y, layers, boxes, diff, P):
    """Ray clearing: every kept return's ray, and every no-return beam that may clear (not rising
    out of the band above the footprint, not into the body) up to ``clear_m`` or the nearest
    obstacle on its bearing, into the difference array ``diff`` along range on the polar raster.
    Returns ``reach`` (n_t,), the farthest bin marked per bearing."""
    res, n_t, n_r, steep = P.res, P.n_bearings, P.n_ranges, P.steep
    c, s = math.cos(base[5]), math.sin(base[5])
    reach = np.zeros(n_t, np.int64)
    for i in range(len(pts)):
        if keep[i]:
            _lay_ray(org[i, 0], org[i, 1], org[i, 2], pts[i, 0], pts[i, 1], pts[i, 2], gz[i], extend[i],
                     layers, P.polar_m, n_t, n_r, diff, reach)
    pitch_min = -steep / math.sqrt(1.0 + steep * steep)
    for j in range(len(nr_d)):
        dx, dy, dz, ox, oy, oz = nr_d[j, 0], nr_d[j, 1], nr_d[j, 2], nr_o[j, 0], nr_o[j, 1], nr_o[j, 2]
        if not (np.isfinite(dx) and np.isfinite(dy) and np.isfinite(dz)
                and np.isfinite(ox) and np.isfinite(oy) and np.isfinite(oz)):
            continue
        if dz > 0 and (base[2] + P.obstacle_max - oz) / dz * math.sqrt(dx * dx + dy * dy) < P.half_w:
            continue  # rises out of the band above the robot's own footprint
        if dz < pitch_min:
            rx, ry = ox - base[0], oy - base[1]
            o0, o1, o2 = c * rx + s * ry, -s * rx + c * ry, oz - base[2]
            d0, d1 = c * dx + s * dy, -s * dx + c * dy
            if (ray_box(o0, o1, o2, d0, d1, dz, boxes, 0, 0.01) < np.inf
                    or ray_box(o0, o1, o2, d0, d1, dz, boxes, 1, 0.01) < np.inf):
                continue  # points into the robot's own body
        clear_m = P.clear_m
        ex, ey, ez = ox + dx * clear_m, oy + dy * clear_m, oz + dz * clear_m
        r_e = math.sqrt((ex - centre_x) ** 2 + (ey - centre_y) ** 2)
        b = bearing_bin(ex - centre_x, ey - centre_y, n_t)
        scale = min(1.0, max(near[b] - res, 0.0) / max(r_e, 1e-9))
        _lay_ray(ox, oy, oz, ox + (ex - ox) * scale, oy + (ey - oy) * scale, oz + (ez - oz) * scale, base[2],
                 False, layers, P.polar_m, n_t, n_r, diff, reach)
    return reach


@njit(**_JIT)
def _free_bits(diff, reach, K):
    """The difference array summed along range into per-layer bits (bit k: layer k seen free),
    valid up to ``reach``; ``diff`` is zeroed on the way (all zero between calls)."""
    n_t, n_r1 = diff.shape[0], diff.shape[1]
    free = np.empty((n_t, n_r1), np.uint8)
    run = np.zeros(K, np.int64)
    for t in range(n_t):
        run[:] = 0
        for r in range(reach[t] + 1):
            bits = 0
            for k in range(K):
                run[k] += diff[t, r, k]
                diff[t, r, k] = 0
                if run[k] > 0:
                    bits |= 1 << k
            free[t, r] = bits
    return free


@njit(**_JIT)
def _miss_window(free, reach, base, logodds, stamp, scan_id, origin, rx_of, ry_of, centre_x, centre_y, K, P):
    """Misses on the window's cells in the clearing disc (and under the robot's footprint, when
    ``footprint_free``) in the layers seen free, where this scan did not hit them."""
    res, n, n_t, n_r, R, polar_m = P.res, P.map_cells, P.n_bearings, P.n_ranges, P.radius_cells, P.polar_m
    half_l, half_w = P.half_l, P.half_w
    l_miss, l_min, l_max = np.float32(P.l_miss), np.float32(P.l_min), np.float32(P.l_max)
    c, s = math.cos(base[5]), math.sin(base[5])
    ccx, ccy = int(math.floor(centre_x / res)), int(math.floor(centre_y / res))
    r_clear, foot_r2 = n_r * polar_m, half_l * half_l + half_w * half_w
    for a in range(-R, R + 1):
        wx = ccx + a
        u = wx - origin[0]
        if not 0 <= u < n:
            continue
        span = r_clear * r_clear - ((wx + 0.5) * res - centre_x) ** 2  # the clearing disc's chord
        B = min(R, int(math.sqrt(span) / res) + 2) if span > 0 else 0
        for bb in range(-B, B + 1):
            wy = ccy + bb
            v = wy - origin[1]
            if not 0 <= v < n:
                continue
            qx, qy = (wx + 0.5) * res, (wy + 0.5) * res
            fx, fy = qx - base[0], qy - base[1]
            foot = (P.footprint_free and fx * fx + fy * fy < foot_r2
                    and abs(c * fx + s * fy) < half_l and abs(-s * fx + c * fy) < half_w)
            pr = int(math.sqrt((qx - centre_x) ** 2 + (qy - centre_y) ** 2) / polar_m)
            if pr >= n_r and not foot:
                continue
            bits = 0
            if pr < n_r:
                pt = bearing_bin(qx - centre_x, qy - centre_y, n_t)
                if pr <= reach[pt]:
                    bits = free[pt, pr]
            if foot:
                bits = (1 << K) - 1
            if bits == 0:
                continue
            f = rx_of[u + 1] * n + ry_of[v + 1]
            for k in range(K):
                if bits >> k & 1 and stamp[k, f] != scan_id:
                    logodds[k, f] = min(max(logodds[k, f] + l_miss, l_min), l_max)


@njit(inline="always", **_JIT)
def _lay_ray(ox, oy, oz, ex, ey, ez, gz, extend, layers, polar_m, n_t, n_r, diff, reach):
    """Mark the ray o → e on the polar raster, laid from the raster's centre along its own bearing:
    per layer (heights above ``gz``), +1 at the first range bin it covers, -1 past the last.
    ``extend`` (a ground hit) also covers its end in the lowest layer; ``reach`` (n_t,) keeps the
    farthest bin marked per bearing."""
    vx, vy = ex - ox, ey - oy
    bins = math.sqrt(vx * vx + vy * vy) / polar_m  # the ray's length in range bins
    t = bearing_bin(vx, vy, n_t)
    z_o, dz = oz - gz, ez - oz
    inv_dz = 1.0 / dz if dz != 0.0 else 0.0
    for k in range(len(layers) - 1):
        lo, hi = layers[k], layers[k + 1]
        if dz == 0.0:
            s0, s1 = (0.0, 1.0) if lo < z_o <= hi else (1.0, 0.0)
        else:
            a, b = (lo - z_o) * inv_dz, (hi - z_o) * inv_dz
            s0, s1 = (a, b) if dz > 0 else (b, a)
            s0, s1 = min(max(s0, 0.0), 1.0), min(max(s1, 0.0), 1.0)
        if k == 0 and extend:
            s1 = 1.0
        r0 = min(int(s0 * bins), n_r)
        r1 = min(int(s1 * bins) + 1, n_r)
        if s1 > s0 and r1 > r0:
            diff[t, r0, k] += 1
            diff[t, r1, k] -= 1
            reach[t] = max(reach[t], r1)


@njit(**_JIT)
def crop_states(logodds, origin, n, res, l_occ, poses, cell_x, cell_y, free, occupied, unknown, out):
    """Three-state robot-centric crops straight from the ring buffer: ``poses`` (N, 3) → ``out``
    (N, 80, 80) uint8. A crop cell reads the map cell containing its centre; occupied if any layer's
    log-odds exceeds ``l_occ``, free if the lowest layer's is below 0, unknown otherwise or outside."""
    K = logodds.shape[0]
    rx_of, ry_of = _ring_rows(origin[0], n), _ring_rows(origin[1], n)
    for p in range(len(poses)):
        c, s = math.cos(poses[p, 2]), math.sin(poses[p, 2])
        for r in range(len(cell_x)):
            ax, ay = poses[p, 0] + c * cell_x[r], poses[p, 1] + s * cell_x[r]
            for q in range(len(cell_y)):
                u = int(math.floor((ax - s * cell_y[q]) / res)) - origin[0]
                w = int(math.floor((ay + c * cell_y[q]) / res)) - origin[1]
                v = unknown
                if 0 <= u < n and 0 <= w < n:
                    f = rx_of[u + 1] * n + ry_of[w + 1]
                    if logodds[0, f] < 0:
                        v = free
                    for k in range(K):
                        if logodds[k, f] > l_occ:
                            v = occupied
                out[p, r, q] = v
    return out

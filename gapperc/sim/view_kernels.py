"""The inner loops of ``gt+view`` (:mod:`.view_source`), compiled with numba: a grid walk over
the raster's cells (Amanatides & Woo), the slab test against the box faces, a scan's fusion into
the map and the map's robot-centric read.

Rasters are flat, row ``i`` (x) of ``ny`` cells; positions and ranges are in cells of the raster,
measured from its origin, unless a name says m.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = dict(cache=True, nogil=True, error_model="numpy")


@njit(**_JIT)
def _walk(flat, nx, ny, gx, gy, dx, dy, t_max, fill_occ, cells, ts):
    """Walk the ray (gx, gy) + t (dx, dy) cell by cell until it enters an occupied cell (outside
    the raster: ``fill_occ``) or ``t_max``. Returns where it entered that cell (inf if none) and how
    many free cells of the raster it entered before then, whose flat indices and entry t it writes
    to ``cells`` and ``ts``. An empty ``flat``: no cell is occupied."""
    ix, iy = int(math.floor(gx)), int(math.floor(gy))
    sx = 1 if dx > 0.0 else -1
    sy = 1 if dy > 0.0 else -1
    tdx = abs(1.0 / dx) if dx != 0.0 else np.inf
    tdy = abs(1.0 / dy) if dy != 0.0 else np.inf
    tx = ((ix + 1 - gx) if dx > 0.0 else (gx - ix)) * tdx if dx != 0.0 else np.inf
    ty = ((iy + 1 - gy) if dy > 0.0 else (gy - iy)) * tdy if dy != 0.0 else np.inf
    t, n = 0.0, 0
    while t < t_max:
        if 0 <= ix < nx and 0 <= iy < ny:
            k = ix * ny + iy
            if len(flat) and flat[k] != 0:
                return t, n
            cells[n], ts[n] = k, t
            n += 1
        elif fill_occ:
            return t, n
        if tx < ty:
            t, tx, ix = tx, tx + tdx, ix + sx
        else:
            t, ty, iy = ty, ty + tdy, iy + sy
    return np.inf, n


@njit(**_JIT)
def rectangle_hits(ox, oy, d, centres, axes, half):
    """Range in m from (ox, oy) along unit directions ``d`` (A, 2) to the first face of the
    rectangles (``centres`` (B, 2), ``axes`` (B, 2, 2) rows the box's x and y, ``half`` (B, 2)):
    inf where a ray meets none, 0 from inside; and the cosine of incidence on that face (1: none)."""
    t_out = np.full(len(d), np.inf)
    cos_out = np.ones(len(d))
    for b in range(len(centres)):
        rx, ry = ox - centres[b, 0], oy - centres[b, 1]
        o0 = axes[b, 0, 0] * rx + axes[b, 0, 1] * ry
        o1 = axes[b, 1, 0] * rx + axes[b, 1, 1] * ry
        for a in range(len(d)):
            d0 = axes[b, 0, 0] * d[a, 0] + axes[b, 0, 1] * d[a, 1]
            d1 = axes[b, 1, 0] * d[a, 0] + axes[b, 1, 1] * d[a, 1]
            near, far, face = -np.inf, np.inf, 0
            for ax, (o, dd, h) in enumerate(((o0, d0, half[b, 0]), (o1, d1, half[b, 1]))):
                if dd == 0.0:
                    if o < -h or o > h:
                        near, far = np.inf, -np.inf
                    continue
                t1, t2 = (-h - o) / dd, (h - o) / dd
                lo, hi = min(t1, t2), max(t1, t2)
                if lo > near:
                    near, face = lo, ax
                far = min(far, hi)
            t = max(near, 0.0)
            if far >= t and t < t_out[a]:
                t_out[a] = t
                cos_out[a] = abs(d0 if face == 0 else d1)
    return t_out, cos_out


@njit(**_JIT)
def fuse_scan(flat, nx, ny, ox, oy, res, fill_occ, px, py, yaw, believed, d, max_range, margin, centres, axes,
              half, noise, u_drop, u_graze, drop_rate, drop_grazing, sweep, foot, band, floor, mark, touched,
              l_miss, l_hit, l_min, l_max):
    """Cast one 2-D scan from the pose (px, py, yaw) (m, rad) along ``d`` (A, 2) over the raster
    ``flat`` (origin ``ox, oy``, cell ``res`` m) and fuse it into a map on the raster's lattice,
    ``band`` (n,) log-odds and ``floor`` (n,) seen, as seen from the pose the robot believes it
    has, ``believed`` (3,) (odometry's error moves the scan in the map). Returns each ray's range
    (A,), m.

    A ray ends where it enters the first occupied cell (outside the raster: ``fill_occ``), or on a
    rectangle's face inside that cell (``max_range`` where none), plus ``noise`` (A,) m; its return
    is kept where ``u_drop`` (A,) >= ``drop_rate`` and, on a face at incidence cosine c, where
    ``u_graze`` (A,) < 1 - exp(-c / drop_grazing). Band: each cell a kept return ends in gets
    ``l_hit``, each free cell a ray enters up to ``margin`` / 2 before its end ``l_miss``, once a
    scan and a hit winning, clamped to [l_min, l_max]. Floor: each robot-frame cell of ``sweep``
    (S, 4: x, y, range, azimuth; m, rad in the robot frame) nearer than its azimuth's ray's end
    less ``margin`` is seen, and so is each point of ``foot`` (P, 2). ``mark`` (n,) uint8 zeros and
    ``touched`` (n,) are scratch (``mark`` left zero)."""
    a_n = len(d)
    exact, cos = rectangle_hits(px, py, d, centres, axes, half)
    gx, gy = (px - ox) / res, (py - oy) / res
    end = np.empty(a_n)
    most = 2 * int(max_range / res) + 4  # cells a walk can enter: one per x and per y boundary
    cells, ts, walked = np.empty((a_n, most), np.intp), np.empty((a_n, most)), np.empty(a_n, np.intp)
    keep = np.zeros(a_n, np.bool_)
    n_touched = 0
    for a in range(a_n):
        enter, walked[a] = _walk(flat, nx, ny, gx, gy, d[a, 0], d[a, 1], max_range / res, fill_occ, cells[a], ts[a])
        if not np.isfinite(enter):
            end[a] = max_range
            kept = False
        else:
            enter *= res
            on_face = exact[a] <= enter + res * math.sqrt(2.0)
            r = max(exact[a], enter) if on_face else enter
            end[a] = max(r + noise[a], 0.0)
            kept = u_drop[a] >= drop_rate
            if kept and on_face and drop_grazing > 0.0:
                kept = u_graze[a] < 1.0 - math.exp(-cos[a] / drop_grazing)
        keep[a] = kept
    bx, by, byaw = believed[0], believed[1], believed[2]
    exact_pose = bx == px and by == py and byaw == yaw
    empty = np.zeros(0, flat.dtype)
    if not exact_pose:  # the rays as the believed pose lays them on the map
        c, s = math.cos(byaw - yaw), math.sin(byaw - yaw)
        turned = np.empty_like(d)
        for a in range(a_n):
            turned[a, 0], turned[a, 1] = c * d[a, 0] - s * d[a, 1], s * d[a, 0] + c * d[a, 1]
        d = turned
        gx, gy = (bx - ox) / res, (by - oy) / res
    for a in range(a_n):
        if keep[a]:
            reach = end[a] + 1e-5  # a face on a cell's edge hits the cell behind it
            i = int(math.floor(gx + reach * d[a, 0] / res))
            j = int(math.floor(gy + reach * d[a, 1] / res))
            if 0 <= i < nx and 0 <= j < ny:
                k = i * ny + j
                if mark[k] == 0:
                    touched[n_touched] = k
                    n_touched += 1
                mark[k] = 2
    for a in range(a_n):  # the misses, after every hit is marked: a hit wins
        limit = (end[a] - margin / 2) / res
        if not exact_pose:  # along the believed ray, to its end whatever the map holds there
            _, walked[a] = _walk(empty, nx, ny, gx, gy, d[a, 0], d[a, 1], limit, False, cells[a], ts[a])
        for q in range(walked[a]):
            k = cells[a, q]
            if ts[a, q] < limit and mark[k] == 0:
                mark[k] = 1
                touched[n_touched] = k
                n_touched += 1
    for n in range(n_touched):
        k = touched[n]
        band[k] = min(max(band[k] + (l_hit if mark[k] == 2 else l_miss), l_min), l_max)
        mark[k] = 0
    c, s = math.cos(byaw), math.sin(byaw)
    per_rad = a_n / (2.0 * math.pi)
    for q in range(len(sweep)):
        b = int(math.floor((sweep[q, 3] + yaw) * per_rad + 0.5)) % a_n  # the ray the sensor cast that way
        if sweep[q, 2] < end[b] - margin:
            _see(gx + (c * sweep[q, 0] - s * sweep[q, 1]) / res, gy + (s * sweep[q, 0] + c * sweep[q, 1]) / res,
                 nx, ny, floor)
    for q in range(len(foot)):
        _see(gx + (c * foot[q, 0] - s * foot[q, 1]) / res, gy + (s * foot[q, 0] + c * foot[q, 1]) / res, nx, ny, floor)
    return end


@njit(inline="always", **_JIT)
def _see(x, y, nx, ny, floor):
    """Mark the floor cell at raster position (x, y), in cells, seen."""
    i, j = int(math.floor(x)), int(math.floor(y))
    if 0 <= i < nx and 0 <= j < ny:
        floor[i * ny + j] = True


@njit(**_JIT)
def crop_map(band, floor, nx, ny, ox, oy, res, px, py, yaw, cell_x, cell_y, free, occupied, unknown, out):
    """The robot-centric grid of the map (``band``, ``floor`` (n,) on a raster of ``nx`` × ``ny``
    cells of ``res`` m from ``ox, oy``) at the pose (px, py, yaw) → ``out`` (80, 80) uint8: a grid
    cell reads the map cell holding its centre (at ``cell_x``, ``cell_y`` (80,) m in the robot
    frame): occupied where the band's log-odds is above 0, free where the floor was seen, unknown
    otherwise and outside."""
    c, s = math.cos(yaw), math.sin(yaw)
    for r in range(len(cell_x)):
        ax, ay = px + c * cell_x[r] - ox, py + s * cell_x[r] - oy
        for q in range(len(cell_y)):
            i = int(math.floor((ax - s * cell_y[q]) / res))
            j = int(math.floor((ay + c * cell_y[q]) / res))
            v = unknown
            if 0 <= i < nx and 0 <= j < ny:
                k = i * ny + j
                if band[k] > 0:
                    v = occupied
                elif floor[k]:
                    v = free
            out[r, q] = v
    return out

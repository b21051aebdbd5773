"""Compiled (numba) per-beam geometry of the spinning mount, shared by the lidar simulation and the
perception's de-skew: velodyne vectors into ``map`` along a trajectory, rays against the robot's
body boxes, and the clouds of a scan. Lengths in m, angles in rad, times in s.

map ← velodyne at time t is R_wb(t) · Rz(gimbal(t)) · tilt about the sensor at ``mount`` in
base_link, with R_wb = Rz(yaw) Ry(pitch) Rx(roll) of the trajectory's pose interpolated linearly
between knots (clamped at the ends) and gimbal(t) = ``phase + rate t``. On a planar pose (roll and
pitch exactly 0) this is Rz(yaw + gimbal) · tilt.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

_JIT = dict(cache=True, nogil=True, error_model="numpy")
NO_OFFSET = np.empty(0)
"""``off_z`` for vectors without a per-beam origin offset."""


class Mount(NamedTuple):
    """The spinning mount as the kernels take it (built by ``SensorConfig.kernel_params``): ``tilt``
    (3, 3) lidar_mount ← velodyne, the gimbal angle at t = 0 ``phase`` (rad) and its ``rate``
    (rad/s), the gimbal's position ``xyz`` (3,) in base_link, m."""

    tilt: np.ndarray
    phase: float
    rate: float
    xyz: np.ndarray


class Knots(NamedTuple):
    """A trajectory as the kernels take it (``Trajectory.knots``): ``times`` (K,) s, increasing, and
    ``poses`` (K, 6) x, y, z, roll, pitch, yaw, m and rad."""

    times: np.ndarray
    poses: np.ndarray


@njit(inline="always", **_JIT)
def _pose_at(ti, seg, tt, poses):
    """(segment, x, y, z, roll, pitch, yaw) of the trajectory at time ``ti``, linear between knots
    ``tt``, clamped at the ends. ``seg`` = (j, 1 / (tt[j + 1] - tt[j])) is the previous segment, kept
    while ``ti`` stays in it (:data:`NO_SEGMENT` to start): the reciprocal spares a division per
    firing, the costliest step here."""
    j, inv = seg
    last = len(tt) - 1
    if j < 0 or not (tt[j] <= ti < tt[min(j + 1, last)]):
        j = min(max(np.searchsorted(tt, ti, side="right") - 1, 0), max(last - 1, 0))
        inv = 1.0 / (tt[j + 1] - tt[j]) if last > 0 else 0.0
    if last == 0 or ti <= tt[0]:
        k, w = 0, 0.0
    elif ti >= tt[last]:
        k, w = last, 0.0
    else:
        k, w = j, (ti - tt[j]) * inv
    q = min(k + 1, last)
    return ((j, inv), poses[k, 0] + w * (poses[q, 0] - poses[k, 0]), poses[k, 1] + w * (poses[q, 1] - poses[k, 1]),
            poses[k, 2] + w * (poses[q, 2] - poses[k, 2]), poses[k, 3] + w * (poses[q, 3] - poses[k, 3]),
            poses[k, 4] + w * (poses[q, 4] - poses[k, 4]), poses[k, 5] + w * (poses[q, 5] - poses[k, 5]))


NO_SEGMENT = (-1, 0.0)
"""The state of :func:`_pose_at` before the first firing."""


@njit(inline="always", **_JIT)
def _sincos(angle, ref):
    """(cos, sin) of ``angle`` and the new reference. Angles come in firing order and creep, so
    each stepped angle keeps a reference ``ref`` = (angle, cos, sin) taken exactly with libm and
    steps from it by the angle-sum formula while the step stays under 0.01 rad (a 5th-order
    series, error below 1e-15, without divisions): several times cheaper than libm per beam."""
    dp = angle - ref[0]
    if abs(dp) > 0.01:
        ref, dp = (angle, math.cos(angle), math.sin(angle)), 0.0
    d2 = dp * dp
    cd, sd = 1.0 - d2 * (0.5 - d2 * (1.0 / 24.0)), dp * (1.0 - d2 * (1.0 / 6.0 - d2 * (1.0 / 120.0)))
    return ref[1] * cd - ref[2] * sd, ref[2] * cd + ref[1] * sd, ref


FRESH = (0.0, 1.0, 0.0)
"""A reference for :func:`_sincos`: angle 0."""


@njit(inline="always", **_JIT)
def _map_from_mount(ti, seg, tt, poses, phase, rate, mount, refs):
    """The frame of lidar_mount in map at time ``ti``: (segment, R (9 entries, row-major), origin
    (3), refs); ``refs`` are the :func:`_sincos` references of (yaw + gimbal, roll, pitch, yaw,
    gimbal)."""
    seg, px, py, pz, roll, pitch, yaw = _pose_at(ti, seg, tt, poses)
    r_psi, r_roll, r_pitch, r_yaw, r_gimbal = refs
    gimbal = phase + rate * ti
    if roll == 0.0 and pitch == 0.0:
        c, s, r_psi = _sincos(yaw + gimbal, r_psi)
        if mount[0] == 0.0 and mount[1] == 0.0:
            ox, oy = px, py
        else:
            cy, sy, r_yaw = _sincos(yaw, r_yaw)
            ox, oy = px + cy * mount[0] - sy * mount[1], py + sy * mount[0] + cy * mount[1]
        return (seg, c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0, ox, oy, pz + mount[2],
                (r_psi, r_roll, r_pitch, r_yaw, r_gimbal))
    cr, sr, r_roll = _sincos(roll, r_roll)
    cp, sp, r_pitch = _sincos(pitch, r_pitch)
    cy, sy, r_yaw = _sincos(yaw, r_yaw)
    cg, sg, r_gimbal = _sincos(gimbal, r_gimbal)
    b00, b01, b02 = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    b10, b11, b12 = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    b20, b21, b22 = -sp, cp * sr, cp * cr
    return (seg, b00 * cg + b01 * sg, b01 * cg - b00 * sg, b02, b10 * cg + b11 * sg, b11 * cg - b10 * sg, b12,
            b20 * cg + b21 * sg, b21 * cg - b20 * sg, b22,
            px + b00 * mount[0] + b01 * mount[1] + b02 * mount[2],
            py + b10 * mount[0] + b11 * mount[1] + b12 * mount[2],
            pz + b20 * mount[0] + b21 * mount[1] + b22 * mount[2],
            (r_psi, r_roll, r_pitch, r_yaw, r_gimbal))


@njit(**_JIT)
def frames(x, y, z, off_z, time, stamp, knots, mnt, to_points, vec, org):
    """Velodyne vectors (x, y, z) (n,), fired at ``stamp + time`` (n,), into ``map`` along the
    trajectory ``knots`` (:class:`Knots`) on the mount ``mnt`` (:class:`Mount`; see the module
    docstring).

    Fills and returns ``vec`` (n, 3), the rotated vectors, and ``org`` (n, 3), the origins: the sensor
    plus, when ``off_z`` is (n,), each laser's offset along velodyne z (any float arrays, views of a
    ray buffer included). With ``to_points`` the origin is added to the vectors (returns become
    points).
    """
    tt, poses, tilt, phase, rate, mount = knots.times, knots.poses, mnt.tilt, mnt.phase, mnt.rate, mnt.xyz
    n = len(time)
    seg, refs = NO_SEGMENT, (FRESH, FRESH, FRESH, FRESH, FRESH)
    tzx, tzy, tzz = tilt[0, 2], tilt[1, 2], tilt[2, 2]
    offset = len(off_z) == n
    for i in range(n):
        seg, r00, r01, r02, r10, r11, r12, r20, r21, r22, ox, oy, oz, refs = _map_from_mount(
            stamp + float(time[i]), seg, tt, poses, phase, rate, mount, refs)
        vx, vy, vz = float(x[i]), float(y[i]), float(z[i])
        mx = tilt[0, 0] * vx + tilt[0, 1] * vy + tilt[0, 2] * vz
        my = tilt[1, 0] * vx + tilt[1, 1] * vy + tilt[1, 2] * vz
        mz = tilt[2, 0] * vx + tilt[2, 1] * vy + tilt[2, 2] * vz
        if offset:
            h = off_z[i]
            ox += h * (r00 * tzx + r01 * tzy + r02 * tzz)
            oy += h * (r10 * tzx + r11 * tzy + r12 * tzz)
            oz += h * (r20 * tzx + r21 * tzy + r22 * tzz)
        org[i, 0], org[i, 1], org[i, 2] = ox, oy, oz
        vx, vy, vz = r00 * mx + r01 * my + r02 * mz, r10 * mx + r11 * my + r12 * mz, r20 * mx + r21 * my + r22 * mz
        if to_points:
            vx, vy, vz = vx + ox, vy + oy, vz + oz
        vec[i, 0], vec[i, 1], vec[i, 2] = vx, vy, vz
    return vec, org


@njit(inline="always", **_JIT)
def ray_box(o0, o1, o2, d0, d1, d2, boxes, b, grow):
    """Distance along the ray o + t d (t > 0) to box ``b`` of ``boxes`` (B, 2, 3) (lo, hi) grown
    by ``grow``, ``inf`` if missed (slab test; a ray from above through the top face, the common
    case, is settled first)."""
    lo0, lo1, lo2 = boxes[b, 0, 0] - grow, boxes[b, 0, 1] - grow, boxes[b, 0, 2] - grow
    hi0, hi1, hi2 = boxes[b, 1, 0] + grow, boxes[b, 1, 1] + grow, boxes[b, 1, 2] + grow
    if o2 > hi2 and d2 < 0.0:
        u = (hi2 - o2) / d2
        if lo0 <= o0 + u * d0 <= hi0 and lo1 <= o1 + u * d1 <= hi1:
            return u
    tmin, tmax = 0.0, np.inf
    for o, d, lo, hi in ((o0, d0, lo0, hi0), (o1, d1, lo1, hi1), (o2, d2, lo2, hi2)):
        if d == 0.0:
            if o < lo or o > hi:
                return np.inf
            continue
        t1, t2 = (lo - o) / d, (hi - o) / d
        tmin, tmax = max(tmin, min(t1, t2)), min(tmax, max(t1, t2))
    return tmin if tmax >= tmin and tmin > 0 else np.inf


@njit(**_JIT)
def boxes_min_slope2(boxes, mount, h):
    """Square of the gentlest descent (drop per horizontal metre) that can reach any of ``boxes``
    from a laser within ``h`` of ``mount``: the drop to a box's top over its farthest corner's reach
    (0 where the mount is not above every box)."""
    best = np.inf
    for b in range(len(boxes)):
        drop = mount[2] - h - boxes[b, 1, 2]
        if drop <= 0.0:
            return 0.0
        rx = max(abs(boxes[b, 0, 0] - mount[0]), abs(boxes[b, 1, 0] - mount[0])) + h
        ry = max(abs(boxes[b, 0, 1] - mount[1]), abs(boxes[b, 1, 1] - mount[1])) + h
        best = min(best, drop * drop / (rx * rx + ry * ry))
    return best


@njit(inline="always", **_JIT)
def _body_hit(mx, my, mz, h, c, s, tilt, mount, boxes, slope2):
    """Range to the nearest of ``boxes`` along a firing with mount-frame direction (mx, my, mz) and
    laser offset ``h`` when the gimbal angle has cosine and sine (c, s); base_link. A firing that
    descends too gently to get below the boxes' tops within their reach of the mount (``slope2``
    from :func:`boxes_min_slope2`, a bound for any gimbal angle) misses them without a slab test."""
    if mz * mz < slope2 * (mx * mx + my * my):
        return np.inf
    o0 = mount[0] + h * (c * tilt[0, 2] - s * tilt[1, 2])
    o1, o2 = mount[1] + h * (s * tilt[0, 2] + c * tilt[1, 2]), mount[2] + h * tilt[2, 2]
    d0, d1 = c * mx - s * my, s * mx + c * my
    best = np.inf
    for b in range(len(boxes)):
        best = min(best, ray_box(o0, o1, o2, d0, d1, mz, boxes, b, 0.0))
    return best


@njit(**_JIT)
def fire(dm, ov_z, rel, stamp, knots, mnt, boxes, rays, t_body):
    """The rays of a revolution's firings along a trajectory (:class:`Knots`) on the mount ``mnt`` (:class:`Mount`),
    and their range to the robot's body, in one pass: directions ``dm`` (B, 3) in lidar_mount, laser offsets
    ``ov_z`` (B,), fired at ``stamp + rel`` (B,). Fills ``rays`` (B, 6) float32 (origin, direction in map; as
    :func:`frames`) and ``t_body`` (B,) float32, the range to the nearest of ``boxes`` (B, 2, 3) in base_link,
    ``inf`` where missed (pass an empty array to skip the body). A flat trajectory (no roll or pitch at any knot)
    with the mount on the z axis takes a loop of one sine and cosine per firing, with the same bytes as the general
    one."""
    tt, poses, tilt, phase, rate, mount = knots.times, knots.poses, mnt.tilt, mnt.phase, mnt.rate, mnt.xyz
    seg, refs, r_body, r_psi = NO_SEGMENT, (FRESH, FRESH, FRESH, FRESH, FRESH), FRESH, FRESH
    tzx, tzy, tzz = tilt[0, 2], tilt[1, 2], tilt[2, 2]
    occlude = len(t_body) == len(rel)
    slope2 = boxes_min_slope2(boxes, mount, np.abs(ov_z).max() if len(ov_z) else 0.0)
    flat = mount[0] == 0.0 and mount[1] == 0.0 and not np.any(poses[:, 3:5])
    for i in range(len(rel)):
        ti = stamp + rel[i]
        gimbal = phase + rate * ti
        if flat:
            seg, ox, oy, oz, _, _, yaw = _pose_at(ti, seg, tt, poses)
            c, s, r_psi = _sincos(yaw + gimbal, r_psi)
            r00, r01, r02, r10, r11, r12, r20, r21, r22, oz = c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0, oz + mount[2]
        else:
            seg, r00, r01, r02, r10, r11, r12, r20, r21, r22, ox, oy, oz, refs = _map_from_mount(
                ti, seg, tt, poses, phase, rate, mount, refs)
        mx, my, mz, h = dm[i, 0], dm[i, 1], dm[i, 2], ov_z[i]
        rays[i, 0] = ox + h * (r00 * tzx + r01 * tzy + r02 * tzz)
        rays[i, 1] = oy + h * (r10 * tzx + r11 * tzy + r12 * tzz)
        rays[i, 2] = oz + h * (r20 * tzx + r21 * tzy + r22 * tzz)
        rays[i, 3] = r00 * mx + r01 * my + r02 * mz
        rays[i, 4] = r10 * mx + r11 * my + r12 * mz
        rays[i, 5] = r20 * mx + r21 * my + r22 * mz
        if occlude:
            t_body[i] = np.inf
            if mz < 0.0:
                gc, gs, r_body = _sincos(gimbal, r_body)
                t_body[i] = _body_hit(mx, my, mz, h, gc, gs, tilt, mount, boxes, slope2)


@njit(**_JIT)
def split_at_body(rays, t_body, cast, idx, bounds):
    """The rays to cast for a revolution's rays (B, 6), into ``cast`` (B, 6) with their beam indices in
    ``idx`` (B,): first every ray that misses the robot's body (``t_body`` (B,) ``inf``), then,
    for each ray that reaches it, a probe from the body back to the ray's origin, its direction
    scaled so that t = 1 is the origin (the world is in front of the body where the probe hits before
    that). Fills ``bounds`` (2, 3) with the box (lo, hi) that holds every probe. Returns the number of
    rays that miss the body."""
    bounds[0], bounds[1] = np.inf, -np.inf
    n_w = 0
    for i in range(len(t_body)):
        if t_body[i] == np.inf:
            for k in range(6):
                cast[n_w, k] = rays[i, k]
            idx[n_w] = i
            n_w += 1
    n = n_w
    for i in range(len(t_body)):
        t = t_body[i]
        if t < np.inf:
            for k in range(3):
                cast[n, k], cast[n, 3 + k] = rays[i, k] + rays[i, 3 + k] * t, -rays[i, 3 + k] * t
                for e in (rays[i, k], cast[n, k]):
                    bounds[0, k], bounds[1, k] = min(bounds[0, k], e), max(bounds[1, k], e)
            idx[n] = i
            n += 1
    return n_w


@njit(**_JIT)
def body_hits(t_body, body_prim, reflectivity):
    """What each beam hits when only the robot's body is there: range (B,) float32 (``t_body``,
    ``inf`` where missed), primitive (B,) int64 (``body_prim``; -1 nothing), incidence cosine (B,)
    (the body faces the beam) and reflectivity (B,)."""
    n = len(t_body)
    t_hit, prim = np.full(n, np.inf, np.float32), np.full(n, -1, np.int64)
    cos_inc, refl = np.zeros(n, np.float32), np.zeros(n, np.float32)
    for i in range(n):
        if t_body[i] < np.inf:
            t_hit[i], prim[i], cos_inc[i], refl[i] = t_body[i], body_prim, 1.0, reflectivity[body_prim]
    return t_hit, prim, cos_inc, refl


@njit(**_JIT)
def merge_hits(idx, t_cast, prim_cast, nrm_cast, dw, reflectivity, t_hit, prim, cos_inc, refl):
    """Merge open3d's answer for the rays of the beams ``idx`` (n,) (``t_hit``, ``primitive_ids`` and
    ``primitive_normals`` as it gives them) into the hits of :func:`body_hits`, in place: a world
    surface wins where it is no farther than the body. The incidence cosine is |n · d| with ``dw``
    (B, 3) the beams' directions."""
    for k in range(len(idx)):
        t = t_cast[k]
        i = idx[k]
        if t < np.inf and t <= t_hit[i]:
            p = np.int64(prim_cast[k])
            t_hit[i], prim[i], refl[i] = t, p, reflectivity[p]
            cos_inc[i] = abs(nrm_cast[k, 0] * dw[i, 0] + nrm_cast[k, 1] * dw[i, 1] + nrm_cast[k, 2] * dw[i, 2])


@njit(**_JIT)
def central_returns(t_hit, refl, cos_inc, r_max):
    """The returns of beams seen by their central ray alone: beam indices (n,), ranges (n,) float64 and
    intensities (n,) (reflectivity × incidence cosine) of the hits within ``r_max``."""
    n = 0
    for i in range(len(t_hit)):
        n += t_hit[i] <= r_max
    idx, rng, inten = np.empty(n, np.int64), np.empty(n), np.empty(n, np.float32)
    k = 0
    for i in range(len(t_hit)):
        if t_hit[i] <= r_max:
            idx[k], rng[k], inten[k] = i, t_hit[i], refl[i] * cos_inc[i]
            k += 1
    return idx, rng, inten


@njit(**_JIT)
def fill_clouds(beam_idx, rng, inten, dv, ov_z, ring, rel, rays, pts, world, no):
    """Scan clouds from the returns (``beam_idx`` (n,), ranges ``rng`` (n,), intensities 0-1 ``inten``
    (n,)) of the firings (unit directions ``dv`` (B, 3) in velodyne, laser origin offsets ``ov_z``,
    ``ring`` and time ``rel`` since the revolution's start, ``rays`` (B, 6) in map): fills ``pts``
    (n,) POINT_DTYPE in velodyne, ``world`` (n, 3) in map, and ``no`` with the firings that gave no
    return (unit direction, ring, time, intensity 0), which must be as long as their number."""
    returned = np.zeros(len(rel), np.bool_)
    for i in range(len(beam_idx)):
        b, r = beam_idx[i], rng[i]
        returned[b] = True
        p = pts[i]
        p.x, p.y, p.z = dv[b, 0] * r, dv[b, 1] * r, dv[b, 2] * r + ov_z[b]
        p.intensity = min(max(inten[i] * 255.0, 0.0), 255.0)
        p.ring, p.time = ring[b], rel[b]
        r32 = np.float32(r)
        for k in range(3):
            world[i, k] = rays[b, k] + rays[b, 3 + k] * r32
    j = 0
    for b in range(len(rel)):
        if not returned[b]:
            q = no[j]
            q.x, q.y, q.z, q.intensity, q.ring, q.time = dv[b, 0], dv[b, 1], dv[b, 2], 0.0, ring[b], rel[b]
            j += 1

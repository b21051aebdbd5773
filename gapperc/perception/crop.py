"""Robot-centric crops of a world-aligned raster: the one function every grid source shares.

Grid contract (:mod:`gapperc.grid`, docs/design.md). A crop cell takes the value of the
raster cell that contains its centre (nearest neighbour, no blending), so a crop of an exact
raster is exact at the crop cell centres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gapperc.grid import CELL_X, CELL_Y, GRID_SIZE

_REACH = np.hypot(CELL_X[0], CELL_Y[0])


@dataclass(frozen=True, eq=False)
class Raster:
    """A world-aligned 2D raster. ``values[i, j]`` covers x in [x0 + i*res, x0 + (i+1)*res),
    y in [y0 + j*res, y0 + (j+1)*res). ``fill`` is the value read outside it."""

    values: np.ndarray
    origin: tuple[float, float]
    res: float
    fill: int = 1

    def padded(self, pad: int) -> "Raster":
        v = np.pad(self.values, pad, constant_values=self.fill)
        return Raster(v, (self.origin[0] - pad * self.res, self.origin[1] - pad * self.res), self.res, self.fill)

    def _padded_cache(self, pad: int) -> "Raster":
        """:meth:`padded`, kept on the raster: a raster's values must not change after a crop."""
        cache = self.__dict__.setdefault("_pads", {})
        if pad not in cache:
            cache[pad] = self.padded(pad)
        return cache[pad]


def crop(raster: Raster, poses: np.ndarray, *, chunk: int = 32) -> np.ndarray:
    """Sample robot-centric grids at ``poses`` (N, 3) of (x, y, yaw) → (N, 80, 80) of raster values.

    Cells outside the raster read ``raster.fill``. Vectorised over poses: the world position of cell
    (r, c) is separable, p + x_r u + y_c v, so each raster index is a broadcast sum of an (N, 80, 1)
    and an (N, 1, 80) term; ``chunk`` poses at a time keep the temporaries in cache.
    """
    return crop_many([raster], poses, chunk=chunk)


def crop_many(rasters: list[Raster], poses: np.ndarray, which: np.ndarray | None = None, *,
              chunk: int = 32) -> np.ndarray:
    """:func:`crop` of ``rasters[which[i]]`` at ``poses[i]`` (N, 3) → (N, 80, 80), all poses in one
    vectorised pass whatever raster each reads (``which`` (N,) int, default all 0): a vector env's
    members, each in its own world, cropped at once. The same values as one :func:`crop` per raster."""
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses must be finite")
    which = np.zeros(len(poses), np.intp) if which is None else np.asarray(which, np.intp).reshape(-1)
    if len(which) != len(poses) or (len(which) and not 0 <= which.min() <= which.max() < len(rasters)):
        raise ValueError(f"which must give one of the {len(rasters)} rasters for each of the {len(poses)} poses")
    if len({r.values.dtype for r in rasters}) > 1:
        raise ValueError("rasters cropped together must share a dtype")
    padded = [r._padded_cache(int(np.ceil(_REACH / r.res + 1)) + 8) for r in rasters]
    flat = [np.ascontiguousarray(p.values).reshape(-1) for p in padded]
    meta = np.array([(*p.values.shape, *p.origin, p.res) for p in padded], np.float64)
    nx, ny, ox, oy, res = meta[which].T
    reach = _REACH / res + 1
    cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    px = (poses[:, 0] - ox) / res
    py = (poses[:, 1] - oy) / res
    rc = res[:, None]
    ax = (px[:, None] + cos[:, None] * CELL_X / rc).astype(np.float32)[:, :, None]
    bx = (-sin[:, None] * CELL_Y / rc).astype(np.float32)[:, None, :]
    ay = (py[:, None] + sin[:, None] * CELL_X / rc).astype(np.float32)[:, :, None]
    by = (cos[:, None] * CELL_Y / rc).astype(np.float32)[:, None, :]
    inside = (px > reach) & (px < nx - reach) & (py > reach) & (py < ny - reach)
    hi_x, hi_y = (nx - 1).astype(np.float32)[:, None, None], (ny - 1).astype(np.float32)[:, None, None]
    stride = ny.astype(np.int32)[:, None, None]
    out = np.empty((len(poses), GRID_SIZE, GRID_SIZE), flat[0].dtype)
    chunk = max(1, min(chunk, len(poses)))
    gx = np.empty((chunk, GRID_SIZE, GRID_SIZE), np.float32)
    gy, ix, iy = np.empty_like(gx), np.empty(gx.shape, np.int32), np.empty(gx.shape, np.int32)
    for s in range(0, len(poses), chunk):
        e = min(s + chunk, len(poses))
        k = e - s
        np.add(ax[s:e], bx[s:e], out=gx[:k])
        np.add(ay[s:e], by[s:e], out=gy[:k])
        if not inside[s:e].all():
            np.clip(gx[:k], 0, hi_x[s:e], out=gx[:k])
            np.clip(gy[:k], 0, hi_y[s:e], out=gy[:k])
        ix[:k] = gx[:k]  # truncation is floor: every index is >= 0 in the padded raster
        iy[:k] = gy[:k]
        ix[:k] *= stride[s:e]
        ix[:k] += iy[:k]
        if len(rasters) == 1:
            np.take(flat[0], ix[:k], out=out[s:e])
            continue
        for r in np.unique(which[s:e]):
            sel = np.flatnonzero(which[s:e] == r)
            out[s + sel] = np.take(flat[r], ix[sel])
    return out


def cell_centres(pose: np.ndarray) -> np.ndarray:
    """World (x, y) of every cell centre of the grid at ``pose`` (3,), shape (80, 80, 2)."""
    x, y, yaw = pose
    bx, by = np.meshgrid(CELL_X, CELL_Y, indexing="ij")
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([x + c * bx - s * by, y + s * bx + c * by], axis=-1)

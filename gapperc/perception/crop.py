"""Robot-centric crops of a world-aligned raster: the one function every grid source shares.

Grid contract (:mod:`gapperc.grid`, docs/design.md). A crop cell takes the value of the
raster cell that contains its centre (nearest neighbour, no blending), so a crop of an exact
raster is exact at the crop cell centres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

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


def crop(raster: Raster, poses: np.ndarray) -> np.ndarray:
    """Sample robot-centric grids at ``poses`` (N, 3) of (x, y, yaw) → (N, 80, 80) of raster values.

    Cells outside the raster read ``raster.fill``. The world position of cell (r, c) is separable,
    p + x_r u + y_c v, so each raster index is the sum of a row term and a column term per pose.
    """
    return crop_many([raster], poses)


def crop_many(rasters: list[Raster], poses: np.ndarray, which: np.ndarray | None = None) -> np.ndarray:
    """:func:`crop` of ``rasters[which[i]]`` at ``poses[i]`` (N, 3) → (N, 80, 80), all poses in one
    pass whatever raster each reads (``which`` (N,) int, default all 0): a vector env's members,
    each in its own world, cropped at once. The same values as one :func:`crop` per raster."""
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses must be finite")
    which = np.zeros(len(poses), np.intp) if which is None else np.asarray(which, np.intp).reshape(-1)
    if len(which) != len(poses) or (len(which) and not 0 <= which.min() <= which.max() < len(rasters)):
        raise ValueError(f"which must give one of the {len(rasters)} rasters for each of the {len(poses)} poses")
    if len({r.values.dtype for r in rasters}) > 1:
        raise ValueError("rasters cropped together must share a dtype")
    out = np.empty((len(poses), GRID_SIZE, GRID_SIZE), rasters[0].values.dtype)
    cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    for r, raster in enumerate(rasters):
        sel = np.flatnonzero(which == r)
        if not len(sel):
            continue
        p = raster._padded_cache(int(np.ceil(_REACH / raster.res + 1)) + 8)
        v = np.ascontiguousarray(p.values)
        _gather(v.reshape(-1), v.shape[0], v.shape[1], (poses[:, 0] - p.origin[0]) / p.res,
                (poses[:, 1] - p.origin[1]) / p.res, cos, sin, p.res, sel, CELL_X, CELL_Y, out)
    return out


@njit(cache=True, nogil=True)
def _gather(flat, nx, ny, px, py, cos, sin, res, sel, cx, cy, out):
    """out[i] for the poses ``sel``: raster cell (px, py) + (cos x_r - sin y_c, sin x_r + cos y_c) / res,
    clamped to the padded raster, in float32 (indices in raster cells, px, py (N,) float64)."""
    n = cx.shape[0]
    ax, ay = np.empty(n, np.float32), np.empty(n, np.float32)
    bx, by = np.empty(n, np.float32), np.empty(n, np.float32)
    hi_x, hi_y, zero = np.float32(nx - 1), np.float32(ny - 1), np.float32(0.0)
    for k in range(sel.shape[0]):
        i = sel[k]
        for a in range(n):
            ax[a] = np.float32(px[i] + cos[i] * cx[a] / res)
            ay[a] = np.float32(py[i] + sin[i] * cx[a] / res)
        for b in range(cy.shape[0]):
            bx[b] = np.float32(-sin[i] * cy[b] / res)
            by[b] = np.float32(cos[i] * cy[b] / res)
        for a in range(n):
            for b in range(cy.shape[0]):
                gx = min(max(ax[a] + bx[b], zero), hi_x)
                gy = min(max(ay[a] + by[b], zero), hi_y)
                out[i, a, b] = flat[np.int64(np.int32(gx)) * ny + np.int64(np.int32(gy))]


def cell_centres(pose: np.ndarray) -> np.ndarray:
    """World (x, y) of every cell centre of the grid at ``pose`` (3,), shape (80, 80, 2)."""
    x, y, yaw = pose
    bx, by = np.meshgrid(CELL_X, CELL_Y, indexing="ij")
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([x + c * bx - s * by, y + s * bx + c * by], axis=-1)

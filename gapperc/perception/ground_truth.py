"""Exact ground-truth occupancy from the world mesh, as the paper trains: obstacles inserted
into a global grid, then robot-centric crops sampled at the true pose.

Rule for partly covered cells: a cell of the global 0.1 m grid is occupied when the interior of
its square meets the obstacle footprint (any positive-area overlap, or a surface passing through
it); a footprint that only touches the cell's border does not count. The footprint is the union
of the mesh's horizontal cross-sections in the obstacle band ``(z_min, z_max)``: ground + 0.10 m
(lower things, like a 3 cm threshold, are driven over) to the robot's top (0.95 m; higher
things, like a lintel, pass overhead). Cells outside the world's floor bounds are occupied.
Crops then follow :func:`gapperc.perception.crop.crop`: a crop cell is the global cell under its
centre.
"""
from __future__ import annotations

import functools

import numpy as np
import shapely
import trimesh

from gapperc import robot
from gapperc.grid import GRID_RES
from gapperc.perception.crop import Raster, crop, crop_many
from gapperc.world.world import World

Z_MIN_M = 0.10
Z_MAX_M = robot.TOP_M


def slice_heights(mesh: trimesh.Trimesh, z_min: float, z_max: float, max_slices: int = 64) -> np.ndarray:
    """Heights at which to cut the mesh: midpoints between consecutive vertex heights in the band,
    which is exact for walls, boxes and other vertical prisms; uniform every 2.5 cm otherwise."""
    z = np.unique(np.round(mesh.vertices[:, 2], 9))
    levels = np.unique(np.concatenate([[z_min, z_max], z[(z > z_min) & (z < z_max)]]))
    if len(levels) - 1 > max_slices:
        levels = np.linspace(z_min, z_max, int(np.ceil((z_max - z_min) / 0.025)) + 1)
    return (levels[:-1] + levels[1:]) / 2


def footprint(mesh: trimesh.Trimesh, z_min: float = Z_MIN_M, z_max: float = Z_MAX_M):
    """The obstacle footprint as one shapely geometry in world (x, y).

    Each connected component is cut separately and its closed loops combined even-odd, so a
    hollow solid keeps its holes while overlapping solids still add up; the cut segments are added
    as lines, so open (non-watertight) surfaces count too.
    """
    geoms = []
    heights = slice_heights(mesh, z_min, z_max)
    for part in mesh.split(only_watertight=False):
        lo, hi = part.bounds[:, 2]
        for z in heights[(heights > lo) & (heights < hi)]:
            sec = part.section(plane_origin=[0, 0, z], plane_normal=[0, 0, 1])
            if sec is None:
                continue
            loops = [shapely.Polygon(d[:, :2]) for d in sec.discrete if len(d) >= 4 and np.allclose(d[0], d[-1])]
            loops = [p if p.is_valid else shapely.make_valid(p) for p in loops]
            if loops:
                acc = loops[0]
                for p in loops[1:]:
                    acc = shapely.symmetric_difference(acc, p)
                geoms.append(acc)
            geoms.extend(shapely.linestrings(d[:, :2]) for d in sec.discrete if len(d) >= 2)
    return shapely.union_all(geoms) if geoms else shapely.GeometryCollection()


def rasterize(world: World, *, res: float = GRID_RES, z_min: float = Z_MIN_M, z_max: float = Z_MAX_M) -> Raster:
    """The world's global occupancy raster (uint8, 1 = occupied) over its floor bounds."""
    (x0, y0), (x1, y1) = world.meta.bounds
    nx, ny = int(round((x1 - x0) / res)), int(round((y1 - y0) / res))
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    cells = shapely.box(x0 + ix * res, y0 + iy * res, x0 + (ix + 1) * res, y0 + (iy + 1) * res)
    geom = footprint(world.mesh, z_min, z_max)
    shapely.prepare(geom)
    hit = shapely.intersects(geom, cells)
    hit[hit] &= ~shapely.touches(geom, cells[hit])
    return Raster(hit.astype(np.uint8), (x0, y0), res, fill=1)


@functools.lru_cache(maxsize=256)
def world_raster(world: World) -> Raster:
    """Cached :func:`rasterize` of a world with the default band and resolution."""
    return rasterize(world)


def ground_truth_grids(world: World, poses: np.ndarray) -> np.ndarray:
    """Ground-truth grids at true poses (N, 3) → (N, 80, 80) uint8, 0 = free, 1 = occupied/outside."""
    return crop(world_raster(world), poses)


def ground_truth_grids_many(worlds: list[World], poses: np.ndarray) -> np.ndarray:
    """Ground-truth grids of ``worlds[i]`` at ``poses[i]`` (N, 3) → (N, 80, 80) uint8, in one crop
    (:func:`crop_many`): the same grids as :func:`ground_truth_grids` world by world."""
    unique = list({id(w): w for w in worlds}.values())
    index = {id(w): i for i, w in enumerate(unique)}
    return crop_many([world_raster(w) for w in unique], poses, [index[id(w)] for w in worlds])

"""Measure a world's opening from its mesh alone, by casting rays across it (open3d, a runtime
dependency: the world stage needs no dev-only ray backend)."""
from __future__ import annotations

import numpy as np

from gapperc.world.world import World


def raycasting_scene(world: World, *, without: tuple[str, ...] = ()):
    """An open3d ``RaycastingScene`` of the world's triangles (float32 vertices, one geometry, id 0):
    the one scene every ray against a world is cast in (the lidar, the width measure, the twin).
    ``without``: part kinds left out (the width measure leaves out the leaves, which swing)."""
    import open3d as o3d

    faces = np.asarray(world.mesh.faces)
    if without:
        kinds = np.array([p.kind for p in world.parts] + [""])
        faces = faces[~np.isin(kinds[world.face_part], without)]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(world.mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
    return scene


SHUT_LEAF_DEPTH_M = 0.02
"""How far past the wall's exit face the opening is measured too: a leaf bolted shut (part of the
wall) stands there, in its 4 cm of thickness; nothing else of a generated world does."""


def opening_rays(world: World, *, n_depth: int = 11, heights=(0.15, 0.4, 0.7, 1.0, 1.3)):
    """Ray origins on the gap's axis across the wall's thickness and :data:`SHUT_LEAF_DEPTH_M` past its
    exit face, (n, 3), and the tangent (3,)."""
    m = world.meta
    c, n, t = np.asarray(m.gap_centre), np.asarray(m.normal), m.wall_thickness
    depth = np.linspace(-t / 2 + 1e-4, t / 2 + SHUT_LEAF_DEPTH_M, n_depth)
    d, h = np.meshgrid(depth, heights, indexing="ij")
    origins = c + d.reshape(-1, 1) * n + h.reshape(-1, 1) * np.array([0, 0, 1.0])
    return origins, m.tangent


def measure_width(world: World, **kw) -> float:
    """Clear width of the opening, m: what a body driven straight along the gap's axis must fit
    between, the nearest surface on the left plus the nearest on the right, over heights and depths
    through the wall (and a shut leaf's thickness past it; a frame at the entrance face and a door
    stop behind narrow it at different depths), of the parts that stay put (a hinged leaf swings
    open). ``inf`` if open."""
    import open3d as o3d

    origins, tangent = opening_rays(world, **kw)
    o = np.concatenate([origins, origins])
    d = np.concatenate([np.tile(tangent, (len(origins), 1)), np.tile(-tangent, (len(origins), 1))])
    scene = raycasting_scene(world, without=("leaf",))
    rays = o3d.core.Tensor(np.hstack([o, d]).astype(np.float32))
    dist = scene.cast_rays(rays)["t_hit"].numpy().astype(np.float64)  # inf where a ray misses
    k = len(origins)
    return float(np.min(dist[:k]) + np.min(dist[k:]))

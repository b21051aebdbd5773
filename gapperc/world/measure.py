"""Measure a world's opening from its mesh alone, by casting rays across it (open3d, a runtime
dependency: the world stage needs no dev-only ray backend)."""
from __future__ import annotations

import numpy as np

from gapperc.world.world import World


def raycasting_scene(world: World):
    """An open3d ``RaycastingScene`` of the world's triangles (float32 vertices, one geometry, id 0):
    the one scene every ray against a world is cast in (the lidar, the width measure, the twin)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(world.mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(world.mesh.faces, np.uint32)))
    return scene


def opening_rays(world: World, *, n_depth: int = 9, heights=(0.15, 0.4, 0.7, 1.0, 1.3)):
    """Ray origins on the gap's axis across the wall's thickness, (n, 3), and the tangent (3,)."""
    m = world.meta
    c, n, t = np.asarray(m.gap_centre), np.asarray(m.normal), m.wall_thickness
    depth = np.linspace(-t / 2 + 1e-4, t / 2 - 1e-4, n_depth)
    d, h = np.meshgrid(depth, heights, indexing="ij")
    origins = c + d.reshape(-1, 1) * n + h.reshape(-1, 1) * np.array([0, 0, 1.0])
    return origins, m.tangent


def measure_width(world: World, **kw) -> float:
    """Narrowest clear width of the opening, m: over heights and depths through the wall, the
    distance from the left side to the right side along the wall's tangent. ``inf`` if open."""
    import open3d as o3d

    origins, tangent = opening_rays(world, **kw)
    o = np.concatenate([origins, origins])
    d = np.concatenate([np.tile(tangent, (len(origins), 1)), np.tile(-tangent, (len(origins), 1))])
    scene = raycasting_scene(world)
    rays = o3d.core.Tensor(np.hstack([o, d]).astype(np.float32))
    dist = scene.cast_rays(rays)["t_hit"].numpy().astype(np.float64)  # inf where a ray misses
    k = len(origins)
    return float(np.min(dist[:k] + dist[k:]))

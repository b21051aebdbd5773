"""The world object every stage shares: a triangle mesh, its parts and the doorway metadata."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh

NO_DOORWAY = "none"
"""The door type of a world without a doorway (a scene, such as a recording's twin)."""
DOOR_TYPES = ("plain", "single", "double", "frame", "threshold")
"""Door types the generator knows. ``frame``: jambs protrude into the opening; ``threshold``: a
floor bump across it; ``single``/``double``: hinged leaves open at an angle."""


PART_KINDS = ("floor", "wall", "jamb", "lintel", "leaf", "threshold", "clutter", "mesh")
"""What a :class:`Part` can be."""


@dataclass(frozen=True)
class Part:
    """One named piece of the world: a box (generated worlds) or an arbitrary mesh (user worlds).

    ``kind`` is one of :data:`PART_KINDS`. ``size`` is the
    box's full extents (3,) in m, ``None`` for a mesh part. ``transform`` (4, 4) places the box
    centre (for a leaf: see ``hinge``). ``hinge`` is, for leaves, ``(point (3,), axis (3,),
    angle_rad)``: the leaf's closed pose rotated by ``angle_rad`` about the axis through the point.
    ``faces`` is the ``(start, count)`` of its triangles in the world mesh. ``reflectivity`` in
    [0, 1] feeds the lidar's intensity model.
    """

    name: str
    kind: str
    size: tuple[float, float, float] | None
    transform: tuple[tuple[float, ...], ...]
    faces: tuple[int, int]
    reflectivity: float = 0.5
    hinge: tuple[tuple[float, float, float], tuple[float, float, float], float] | None = None


@dataclass(frozen=True)
class DoorwayMeta:
    """What a world says about its gap. Positions in the ``map`` frame, m.

    ``gap_centre`` (3,) is the centre of the opening at floor height on the wall's mid-plane;
    ``normal`` (3,) the unit direction of travel; ``width`` the narrowest clear width of the
    opening; ``markers`` (4, 3) m1..m4; ``bounds`` ((xmin, ymin), (xmax, ymax)) of the floor.
    """

    gap_centre: tuple[float, float, float]
    normal: tuple[float, float, float]
    width: float
    markers: tuple[tuple[float, float, float], ...]
    door_type: str
    seed: int | None
    passable: bool
    wall_thickness: float
    bounds: tuple[tuple[float, float], tuple[float, float]]
    params: dict = field(default_factory=dict)

    @property
    def approach(self) -> np.ndarray:
        """Unit direction (3,) the robot comes from, m1 → m2: the normal, unless a corridor leads
        to the door at an angle (or the markers do not say)."""
        d = (np.asarray(self.markers[1], float) - np.asarray(self.markers[0], float)) * [1, 1, 0]
        n = np.linalg.norm(d)
        return d / n if n > 1e-9 else np.asarray(self.normal, float)

    @property
    def tangent(self) -> np.ndarray:
        """Unit vector along the wall, (3,): the normal rotated +90° about z."""
        n = np.asarray(self.normal, float)
        return np.array([-n[1], n[0], 0.0])


def scene_meta(mesh: trimesh.Trimesh, *, params: dict | None = None, seed: int | None = None,
               wall_thickness: float = 0.2) -> DoorwayMeta:
    """The meta of a world without a doorway (a scene, such as a recording's twin): width inf,
    door type :data:`NO_DOORWAY`, every marker at the floor's centre, bounds the mesh's."""
    lo, hi = mesh.bounds
    centre = tuple(((lo + hi) / 2 * [1, 1, 0]).tolist())
    return DoorwayMeta(gap_centre=centre, normal=(1.0, 0.0, 0.0), width=float("inf"), markers=(centre,) * 4,
                       door_type=NO_DOORWAY, seed=seed, passable=False, wall_thickness=float(wall_thickness),
                       bounds=((float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1]))), params=dict(params or {}))


@dataclass(frozen=True, eq=False)
class World:
    """A doorway world: ``mesh`` (all triangles), ``parts`` (its pieces) and ``meta``."""

    name: str
    mesh: trimesh.Trimesh
    parts: tuple[Part, ...]
    meta: DoorwayMeta

    @property
    def face_part(self) -> np.ndarray:
        """(F,) int index into ``parts`` for every triangle."""
        out = np.full(len(self.mesh.faces), -1, np.int32)
        for i, p in enumerate(self.parts):
            out[p.faces[0] : p.faces[0] + p.faces[1]] = i
        return out

    @property
    def face_reflectivity(self) -> np.ndarray:
        """(F,) float32 reflectivity of every triangle, from its part."""
        refl = np.array([p.reflectivity for p in self.parts] + [0.5], np.float32)
        return refl[self.face_part]

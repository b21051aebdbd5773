"""Procedural doorway worlds: a room, one wall across the way with a gap, optional doors and clutter.

Layout (``map`` frame): the dividing wall's mid-plane is x = 0 with the direction of travel +x;
the opening is centred at y = ``gap_offset``. The floor spans ``room_x`` by ``room_y`` with a
perimeter wall. Every piece is a box, so the physics can use the same boxes the lidar raycasts.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
import trimesh

from gapperc import robot
from gapperc.config import check_fields
from gapperc.errors import ConfigError
from gapperc.world.world import DOOR_TYPES, DoorwayMeta, Part, World


@dataclass(frozen=True)
class DoorwayConfig:
    """Every default of the generator, in one place. Ranges are ``(min, max)``, uniform."""

    width: tuple[float, float] = (0.80, 0.85)
    """Clear width of the opening, m (the paper's range). Below 0.78 m the world is impassable."""
    door_types: tuple[str, ...] = DOOR_TYPES
    """Door types drawn from, uniformly."""
    wall_thickness: tuple[float, float] = (0.10, 0.20)
    wall_height: float = 2.5
    door_height: float = 2.0
    """Top of the opening; a lintel fills the wall above it."""
    gap_offset: tuple[float, float] = (-0.5, 0.5)
    """Lateral position of the opening's centre, m."""
    leaf_angle_deg: tuple[float, float] = (90.0, 150.0)
    """Opening angle of hinged leaves from closed; >= 90° keeps the opening clear."""
    leaf_thickness: float = 0.04
    frame_protrusion: tuple[float, float] = (0.02, 0.05)
    """How far the jambs of a ``frame`` door stick into the opening, m."""
    frame_depth: float = 0.05
    """Depth of the protruding frame along the travel direction, m (at the entrance face)."""
    threshold_height: tuple[float, float] = (0.01, 0.03)
    threshold_depth: float = 0.10
    clutter: tuple[int, int] = (0, 3)
    """Number of clutter boxes, kept at least ``clutter_clearance`` m to the side of the path."""
    clutter_size: tuple[float, float] = (0.3, 0.8)
    clutter_clearance: float = 2.0
    room_x: tuple[float, float] = (-10.0, 8.0)
    room_y: tuple[float, float] = (-6.0, 6.0)
    side_obstacle_p: float = 0.0
    """Chance of a side wall's return or a piece of furniture against the entrance face beside the
    opening (buildings; 0 in the paper's worlds)."""
    side_gap: tuple[float, float] = (0.05, 0.30)
    """Clear distance from the opening's edge to that obstacle, m."""
    side_depth: tuple[float, float] = (0.3, 0.9)
    """How far it reaches out from the wall, m."""
    architrave_p: float = 0.0
    """Chance of architraves (trims standing proud of the entrance face round the opening) and door
    stops (strips inside it, behind where the leaf closes)."""
    architrave: tuple[float, float] = (0.015, 0.03)
    """How far the trims stand proud of the face, m (each 7 cm wide)."""
    door_stop: tuple[float, float] = (0.01, 0.02)
    """How far the stops stand into the opening, m; the clear width between them is ``width``."""
    one_leaf_shut_p: float = 0.0
    """Chance that a double door has one leaf shut: the opening is twice ``width`` and the gap is
    its open half."""
    corridor_p: float = 0.0
    """Chance that a corridor leads to the door (buildings); such a world has no side obstacle and
    no leaf shut (the corridor's walls stand where they would)."""
    corridor_angle_deg: tuple[float, float] = (0.0, 90.0)
    """Angle between the corridor's axis and the gap's normal: 0 straight at the door, 90 a door in
    the corridor's side wall."""
    corridor_width: tuple[float, float] = (1.8, 2.4)
    """Clear width between the corridor's walls, m (turning on the spot, the robot sweeps a circle 1.60 m across)."""
    corridor_length: float = 7.0
    """How far the corridor runs back from the door's wall, m (past the selection start, 4.5 m)."""
    marker_offset: float = robot.LENGTH_M / 2
    """m2 (m3) lies this far before (after) the wall's entrance (exit) face, on the gap's axis."""
    marker_spacing: float = 1.5
    """m1 lies this far before m2, m4 this far after m3 (docs/paper.md)."""

    def __post_init__(self) -> None:
        check_fields(self)
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v):
                if v[0] > v[1]:
                    raise ConfigError(f"{f.name}: min {v[0]} > max {v[1]}")
        if self.width[0] <= 0:
            raise ConfigError(f"width must be > 0, got {self.width[0]}")
        if self.clutter[0] < 0 or self.clutter[1] > 50:
            raise ConfigError(f"clutter must be a count in 0-50, got {self.clutter}")
        if min(self.clutter_size[0], self.leaf_thickness, self.frame_depth, self.threshold_depth) <= 0:
            raise ConfigError("clutter_size, leaf_thickness, frame_depth and threshold_depth must be > 0")
        unknown = set(self.door_types) - set(DOOR_TYPES)
        if unknown or not self.door_types:
            raise ConfigError(f"door_types: unknown {sorted(unknown)}; known: {', '.join(DOOR_TYPES)}")
        if self.wall_thickness[0] <= 0 or self.door_height > self.wall_height:
            raise ConfigError("wall_thickness must be > 0 and door_height <= wall_height")
        if not (self.room_x[0] < -3 and self.room_x[1] > 3 and self.room_y[0] < -1 and self.room_y[1] > 1):
            raise ConfigError("room must extend at least 3 m either side of the wall and 1 m sideways")
        if self.width[1] + 2 * self.frame_protrusion[1] >= (self.room_y[1] - self.room_y[0]) - 1.0:
            raise ConfigError("the opening does not fit in the room")
        if not (0.0 <= self.corridor_angle_deg[0] and self.corridor_angle_deg[1] <= 90.0):
            raise ConfigError(f"corridor_angle_deg must lie in 0-90, got {self.corridor_angle_deg}")
        if self.corridor_width[0] < robot.WIDTH_M + 0.1 or self.corridor_length < 2.0:
            raise ConfigError(f"corridor_width must be >= {robot.WIDTH_M + 0.1:.2f} m and corridor_length >= 2 m")

    def replace(self, **kw) -> "DoorwayConfig":
        return DoorwayConfig(**{**asdict(self), **kw})


def _box(name, kind, lo, hi, reflectivity=0.5):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return name, kind, hi - lo, trimesh.transformations.translation_matrix((lo + hi) / 2), reflectivity, None


def _leaf(name, hinge, length, thickness, height, closed_dir, angle, z0):
    """A leaf hinged at ``hinge`` (x, y): closed it runs along ``closed_dir`` (±y) from the hinge with
    its thickness towards +x; it opens by ``angle`` about +z towards the exit side (+x)."""
    centre_closed = np.array([hinge[0] + thickness / 2, hinge[1] + closed_dir * length / 2, z0 + height / 2])
    size = np.array([thickness, length, height])
    # swinging from closed_dir towards +x: a positive rotation for the left leaf (closed_dir = -1)
    sign = 1.0 if closed_dir < 0 else -1.0
    rot = trimesh.transformations.rotation_matrix(sign * angle, [0, 0, 1], [hinge[0], hinge[1], 0])
    tf = rot @ trimesh.transformations.translation_matrix(centre_closed)
    return name, "leaf", size, tf, 0.6, ((hinge[0], hinge[1], z0), (0.0, 0.0, 1.0), float(sign * angle))


def _building_features(c: DoorwayConfig, seed: int, dtype: str) -> dict:
    """What a building adds to this doorway, drawn from a stream of its own so that worlds without
    any of it keep every draw they had: ``door_stop`` and ``architrave`` (m), ``shut_leaf`` (left
    or right: a double door's leaf bolted shut), ``side_obstacle`` (its side, gap, depth, width,
    height and kind)."""
    if not (c.side_obstacle_p or c.architrave_p or c.one_leaf_shut_p):
        return {}
    f = np.random.default_rng([seed, 8])
    out: dict = {}
    if f.random() < c.architrave_p:
        out.update(door_stop=float(f.uniform(*c.door_stop)), architrave=float(f.uniform(*c.architrave)))
    if dtype == "double" and f.random() < c.one_leaf_shut_p:
        out["shut_leaf"] = "left" if f.random() < 0.5 else "right"
    if f.random() < c.side_obstacle_p:
        wall = bool(f.random() < 0.5)
        out["side_obstacle"] = dict(side="left" if f.random() < 0.5 else "right", gap=float(f.uniform(*c.side_gap)),
                                    depth=float(f.uniform(*c.side_depth)), width=float(f.uniform(0.4, 1.0)),
                                    height=c.wall_height if wall else float(f.uniform(0.7, 1.2)),
                                    kind="wall" if wall else "clutter")
    return out


def _corridor(c: DoorwayConfig, seed: int) -> dict | None:
    """The corridor leading to this doorway, from a stream of its own: ``angle`` (rad, from the
    gap's normal), ``width`` (m, clear), ``side`` (+1: it comes from -y, -1: from +y) and ``gap``
    (m of wall face between the opening's edge and the corridor's near wall); None without one."""
    if not c.corridor_p:
        return None
    f = np.random.default_rng([seed, 9])
    if f.random() >= c.corridor_p:
        return None
    return dict(angle=float(np.deg2rad(f.uniform(*c.corridor_angle_deg))), width=float(f.uniform(*c.corridor_width)),
                side=1 if f.random() < 0.5 else -1, gap=float(f.uniform(*c.side_gap)))


CORRIDOR_WALL = 0.08
"""Thickness of a corridor's walls, m."""


def corridor_frame(corridor: dict, t: float, y_in: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The corridor's travel direction ``d`` (2,), the unit normal ``q`` (2,) from its axis towards
    its near wall (the one ending beside the opening), and the point (2,) where that wall's
    corridor-side face meets the entrance face (x = -t/2) at y = ``y_in``."""
    a, s = corridor["angle"], corridor["side"]
    return (np.array([np.cos(a), s * np.sin(a)]), np.array([np.sin(a), -s * np.cos(a)]),
            np.array([-t / 2, y_in]))


def _corridor_boxes(corridor: dict, t: float, H: float, hole: float, g: float, yc: float, length: float) -> list:
    """The corridor's two walls, rotated boxes of :data:`CORRIDOR_WALL`. Each ends where its
    corridor-side face meets the entrance face: the near wall ``g`` beside the opening (its back
    corner sinks into the wall's thickness), the far one ``width`` across (or, for a corridor
    nearly along the wall, 1.5 m past the opening, where the corridor goes on)."""
    a, s, wc = corridor["angle"], corridor["side"], corridor["width"]
    d, q, f_in = corridor_frame(corridor, t, yc - s * (hole / 2 + g))
    yaw = float(np.arctan2(d[1], d[0]))
    far_end = wc * np.tan(a) if a < np.pi / 2 - 1e-6 else np.inf
    past = (1.5 + hole + g - wc * np.cos(a)) / max(np.sin(a), 1e-9)
    # each wall's corridor-side face (across the corridor, m), its end (along it, m), and the side its thickness lies on
    ends = {"corridor_near": (0.0, 0.0, 1.0), "corridor_far": (-wc, min(far_end, max(past, 0.0)), -1.0)}
    boxes = []
    for name, (z, u1, outward) in ends.items():
        z_mid = z + outward * CORRIDOR_WALL / 2
        u_mid = (u1 - length) / 2
        centre = f_in + q * z_mid + d * u_mid
        tf = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])
        tf[:3, 3] = [centre[0], centre[1], H / 2]
        boxes.append((name, "wall", np.array([u1 + length, CORRIDOR_WALL, H]), tf, 0.5, None))
    return boxes


ARCHITRAVE_WIDTH = 0.07
"""Width of an architrave's trim on the wall's face, m."""


def _building_boxes(b: dict, t: float, yl: float, yr: float, hd: float) -> list:
    """The boxes of :func:`_building_features`' draws, for a wall of thickness ``t`` with its hole
    between ``yr`` and ``yl`` up to ``hd``."""
    boxes = []
    if "door_stop" in b:
        s, a, w = b["door_stop"], b["architrave"], ARCHITRAVE_WIDTH
        boxes += [_box("stop_left", "jamb", (t / 2 - 0.03, yl - s, 0), (t / 2, yl, hd), 0.7),
                  _box("stop_right", "jamb", (t / 2 - 0.03, yr, 0), (t / 2, yr + s, hd), 0.7),
                  _box("architrave_left", "jamb", (-t / 2 - a, yl, 0), (-t / 2, yl + w, hd + w), 0.7),
                  _box("architrave_right", "jamb", (-t / 2 - a, yr - w, 0), (-t / 2, yr, hd + w), 0.7),
                  _box("architrave_top", "jamb", (-t / 2 - a, yr, hd), (-t / 2, yl, hd + w), 0.7)]
    if "side_obstacle" in b:
        o = b["side_obstacle"]
        inner = (ARCHITRAVE_WIDTH if "architrave" in b else 0.0) + o["gap"]  # from the opening's edge
        y0, y1 = ((yl + inner, yl + inner + o["width"]) if o["side"] == "left" else
                  (yr - inner - o["width"], yr - inner))
        boxes.append(_box("side_obstacle", o["kind"], (-t / 2 - o["depth"], y0, 0), (-t / 2, y1, o["height"]), 0.8))
    return boxes


def make_doorway(config: DoorwayConfig = DoorwayConfig(), *, seed: int, door_type: str | None = None,
                 name: str | None = None) -> World:
    """Generate one doorway world, a pure function of ``config`` and ``seed``.

    ``door_type`` forces a type instead of drawing one from ``config.door_types``.
    """
    rng = np.random.default_rng(seed)
    c = config
    dtype = door_type if door_type is not None else c.door_types[rng.integers(len(c.door_types))]
    if dtype not in DOOR_TYPES:
        raise ConfigError(f"unknown door type {dtype!r}; known: {', '.join(DOOR_TYPES)}")
    width = float(rng.uniform(*c.width))
    t = float(rng.uniform(*c.wall_thickness))
    yc = float(rng.uniform(*c.gap_offset))
    prot = float(rng.uniform(*c.frame_protrusion)) if dtype == "frame" else 0.0
    b = _building_features(c, seed, dtype)
    corridor = _corridor(c, seed)
    if corridor is not None:  # its walls stand where these would
        b.pop("side_obstacle", None)
        b.pop("shut_leaf", None)
    stop = b.get("door_stop", 0.0)
    hole = (2 * width if "shut_leaf" in b else width) + 2 * max(prot, stop)  # frame and stop: two depths
    (x0, x1), (y0, y1) = c.room_x, c.room_y
    H, hd, wt = c.wall_height, c.door_height, 0.15
    yl, yr = yc + hole / 2, yc - hole / 2  # left (+y) and right (-y) edges of the wall's hole
    params: dict = {"hole_width": hole}

    boxes = [
        _box("floor", "floor", (x0, y0, -0.05), (x1, y1, 0.0), 0.3),
        _box("wall_north", "wall", (x0, y1, 0), (x1, y1 + wt, H)),
        _box("wall_south", "wall", (x0, y0 - wt, 0), (x1, y0, H)),
        _box("wall_back", "wall", (x0 - wt, y0 - wt, 0), (x0, y1 + wt, H)),
        _box("wall_front", "wall", (x1, y0 - wt, 0), (x1 + wt, y1 + wt, H)),
        _box("jamb_left", "jamb", (-t / 2, yl, 0), (t / 2, y1, H)),
        _box("jamb_right", "jamb", (-t / 2, y0, 0), (t / 2, yr, H)),
        _box("lintel", "lintel", (-t / 2, yr, hd), (t / 2, yl, H)),
    ]
    if dtype == "frame":
        params["protrusion"] = prot
        boxes += [
            _box("frame_left", "jamb", (-t / 2, yl - prot, 0), (-t / 2 + c.frame_depth, yl, hd), 0.7),
            _box("frame_right", "jamb", (-t / 2, yr, 0), (-t / 2 + c.frame_depth, yr + prot, hd), 0.7),
        ]
    elif dtype == "threshold":
        h = float(rng.uniform(*c.threshold_height))
        params["threshold_height"] = h
        boxes.append(_box("threshold", "threshold", (-c.threshold_depth / 2, yr, 0), (c.threshold_depth / 2, yl, h),
                          0.4))
    elif dtype in ("single", "double"):
        lt = c.leaf_thickness
        if dtype == "single":
            a = float(np.deg2rad(rng.uniform(*c.leaf_angle_deg)))
            left = bool(rng.integers(2))
            hinge_y, closed_dir = (yl, -1) if left else (yr, +1)
            boxes.append(_leaf("leaf", (t / 2, hinge_y), hole, lt, hd - 0.01, closed_dir, a, 0.01))
            params.update(leaf_angle=a, hinge_side="left" if left else "right")
        else:
            a1, a2 = (float(np.deg2rad(rng.uniform(*c.leaf_angle_deg))) for _ in range(2))
            shut = b.get("shut_leaf")
            if shut == "left":  # bolted shut across its half of the opening: part of the wall
                boxes.append(_box("leaf_left", "wall", (t / 2, yl - hole / 2, 0.01), (t / 2 + lt, yl, hd), 0.6))
            else:
                boxes.append(_leaf("leaf_left", (t / 2, yl), hole / 2, lt, hd - 0.01, -1, a1, 0.01))
            if shut == "right":
                boxes.append(_box("leaf_right", "wall", (t / 2, yr, 0.01), (t / 2 + lt, yr + hole / 2, hd), 0.6))
            else:
                boxes.append(_leaf("leaf_right", (t / 2, yr), hole / 2, lt, hd - 0.01, +1, a2, 0.01))
            params.update(leaf_angles=[0.0 if shut == "left" else a1, 0.0 if shut == "right" else a2])

    boxes += _building_boxes(b, t, yl, yr, hd)
    if "shut_leaf" in b:  # the gap: the open half, between the shut leaf's edge and the far stop
        yc += (-1 if b["shut_leaf"] == "left" else 1) * (hole / 4 - stop / 2)
    params.update(b)
    if corridor is not None:
        boxes += _corridor_boxes(corridor, t, H, hole, (ARCHITRAVE_WIDTH if "architrave" in b else 0.0)
                                 + corridor["gap"], yc, c.corridor_length)
        params["corridor"] = corridor
    n_clutter = int(rng.integers(c.clutter[0], c.clutter[1] + 1))
    placed = 0
    for _ in range(50 * n_clutter):
        if placed == n_clutter:
            break
        sx, sy = rng.uniform(*c.clutter_size, size=2)
        sz = rng.uniform(0.3, 1.2)
        cx = rng.uniform(x0 + sx / 2 + 0.1, x1 - sx / 2 - 0.1)
        cy = rng.uniform(y0 + sy / 2 + 0.1, y1 - sy / 2 - 0.1)
        if abs(cy - yc) - sy / 2 < c.clutter_clearance or abs(cx) - sx / 2 < max(t, 0.5):
            continue
        if corridor is not None and cx < 0:  # the corridor is the whole approach
            continue
        boxes.append(_box(f"clutter_{placed}", "clutter", (cx - sx / 2, cy - sy / 2, 0), (cx + sx / 2, cy + sy / 2, sz),
                          0.8))
        placed += 1

    centre = np.array([0.0, yc, 0.0])
    normal = np.array([1.0, 0.0, 0.0])
    approach = normal if corridor is None else np.array([*corridor_frame(corridor, t, 0.0)[0], 0.0])
    m2 = centre - normal * (t / 2 + c.marker_offset)
    m3 = centre + normal * (t / 2 + c.marker_offset)
    markers = np.stack([m2 - approach * c.marker_spacing, m2, m3, m3 + normal * c.marker_spacing])
    meta = DoorwayMeta(
        gap_centre=tuple(centre), normal=tuple(normal), width=width,
        markers=tuple(map(tuple, markers)), door_type=dtype, seed=int(seed),
        passable=width > robot.WIDTH_M, wall_thickness=t, bounds=((x0, y0), (x1, y1)), params=params,
    )
    return assemble(name or f"doorway_{seed}", boxes, meta)


def assemble(name: str, boxes, meta: DoorwayMeta) -> World:
    """Concatenate box parts into one mesh; vertices are rounded to float32 so files round-trip."""
    meshes, parts, start = [], [], 0
    for pname, kind, size, tf, refl, hinge in boxes:
        m = trimesh.creation.box(extents=size, transform=tf)
        meshes.append(m)
        parts.append(Part(pname, kind, tuple(map(float, size)), tuple(map(tuple, np.asarray(tf, float))),
                          (start, len(m.faces)), refl, hinge))
        start += len(m.faces)
    mesh = trimesh.util.concatenate(meshes)
    mesh = trimesh.Trimesh(mesh.vertices.astype(np.float32).astype(np.float64), mesh.faces, process=False)
    return World(name, mesh, tuple(parts), meta)


def swing_leaves(world: World, deltas) -> World:
    """The same world with each leaf (in part order) turned by ``deltas`` (rad) about its hinge, as
    the physics moves them; everything else keeps its triangles."""
    deltas = list(np.atleast_1d(np.asarray(deltas, float)))
    boxes, k = [], 0
    for p in world.parts:
        tf = np.asarray(p.transform, float)
        hinge = p.hinge
        if p.kind == "leaf":
            hp, axis, angle = hinge
            rot = trimesh.transformations.rotation_matrix(deltas[k], axis, hp)
            tf = rot @ tf
            hinge = (hp, axis, angle + deltas[k])
            k += 1
        boxes.append((p.name, p.kind, np.asarray(p.size), tf, p.reflectivity, hinge))
    return assemble(world.name, boxes, world.meta)

"""World files: one mesh (PLY) and one JSON sidecar per world; a world set is a folder of them.

Any mesh trimesh loads (GLB, OBJ, PLY, STL) with a sidecar naming the gap is a world, so later
stages never need the generator. Minimal user sidecar::

    {"mesh": "lab.obj", "gap": {"centre": [x, y, z], "normal": [nx, ny, 0], "width": 0.82}}

Optional keys: ``wall_thickness``, ``markers`` (4x3), ``bounds``, ``door_type``, ``parts``.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
import trimesh

from gapperc import robot
from gapperc.errors import WorldError
from gapperc.files import MARK, OutputError, atomic_output, claim_output, note_input, safe_name, write_text
from gapperc.limits import MAX_COORD_M
from gapperc.world.measure import measure_width
from gapperc.world.world import NO_DOORWAY, DoorwayMeta, Part, World, scene_meta

SIDECAR_VERSION = 1
WIDTH_TOLERANCE_M = 0.01
"""How far the recorded gap width may be from the width measured by raycasting the mesh."""
PART_TOLERANCE_M = 0.01
"""How far a box part's faces may lie from the faces of the box the sidecar gives it, and the
sidecar's ``bounds`` outside the mesh's extent: the physics builds its geoms from the parts, so a
part that is not where its triangles are would let the robot drive through a wall."""


def mesh_digest(mesh: trimesh.Trimesh) -> str:
    """sha256 of the float32 vertices and int32 faces: the identity of a mesh's triangles."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, np.float32).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, np.int32).tobytes())
    return h.hexdigest()


def world_to_json(world: World, mesh_file: str) -> dict:
    m = world.meta
    return {
        "version": SIDECAR_VERSION,
        "name": world.name,
        "mesh": mesh_file,
        "mesh_sha256": mesh_digest(world.mesh),
        "faces": int(len(world.mesh.faces)),
        "gap": None if m.door_type == NO_DOORWAY else {"centre": list(m.gap_centre), "normal": list(m.normal),
                                                       "width": m.width},
        "markers": [list(p) for p in m.markers],
        "door_type": m.door_type,
        "seed": m.seed,
        "passable": m.passable,
        "wall_thickness": m.wall_thickness,
        "bounds": [list(b) for b in m.bounds],
        "params": m.params,
        "parts": [asdict(p) for p in world.parts],
    }


def save_world(world: World, folder: str | os.PathLike) -> Path:
    """Write ``NAME.ply`` and ``NAME.json`` into ``folder``; returns the sidecar's path."""
    folder = Path(folder)
    mesh_file = f"{world.name}.ply"
    data = world.mesh.export(file_type="ply", encoding="binary")
    (folder / mesh_file).write_bytes(data)
    side = folder / f"{world.name}.json"
    side.write_text(json.dumps(world_to_json(world, mesh_file), indent=1, sort_keys=True))
    return side


def _vec(d, key, n, path):
    try:
        v = np.asarray(d[key], float)
    except (KeyError, TypeError, ValueError) as err:
        raise WorldError(f"{path}: sidecar lacks a valid {key!r}") from err
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise WorldError(f"{path}: {key!r} must be {n} finite numbers, got {d[key]!r}")
    return v


def world_files(path: str | os.PathLike) -> list[Path]:
    """The files a world at ``path`` (sidecar, mesh or world-set folder) is read from: what an
    output must never overwrite. Best effort on a sidecar that does not parse (loading reports it)."""
    path = Path(path)
    if path.is_dir():
        return [path]
    side = path if path.suffix == ".json" else path.with_suffix(".json")
    files = [path, side]
    try:
        mesh = json.loads(side.read_text()).get("mesh")
        if isinstance(mesh, str):
            files.append(side.parent / mesh)
    except (OSError, UnicodeDecodeError, ValueError, AttributeError):
        pass
    return files


def load_world(path: str | os.PathLike) -> World:
    """Load a world from its sidecar (``.json``) or its mesh (the sidecar beside it, same stem).

    Raises :class:`WorldError` when the mesh does not load or the sidecar disagrees with it.
    """
    path = Path(path)
    side = path if path.suffix == ".json" else path.with_suffix(".json")
    note_input(*world_files(path))
    if not path.exists():
        raise WorldError(f"{path}: no such file")
    if not side.is_file():
        raise WorldError(f"{path}: no sidecar {side.name} beside it (a world is a mesh plus a JSON sidecar)")
    try:
        doc = json.loads(side.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise WorldError(f"{side}: not a readable JSON sidecar ({err})") from err
    if not isinstance(doc, dict) or "mesh" not in doc or "gap" not in doc:
        raise WorldError(f"{side}: sidecar needs 'mesh' and 'gap' keys")
    _check_types(doc, side)
    mesh_path = side.parent / doc["mesh"]
    if not _within_folder(mesh_path, side.parent):
        raise WorldError(f"{side}: mesh {doc['mesh']!r} lies outside the sidecar's folder; a world's mesh is "
                         "named relative to its sidecar, beside it or below")
    try:
        mesh = trimesh.load(mesh_path, force="mesh", process=False)
    except Exception as err:  # trimesh raises many types for a bad file
        raise WorldError(f"{mesh_path}: mesh does not load ({type(err).__name__}: {err})") from err
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise WorldError(f"{mesh_path}: mesh does not load (no triangles)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise WorldError(f"{mesh_path}: mesh has non-finite vertex coordinates")
    if np.abs(mesh.vertices).max() > MAX_COORD_M:
        raise WorldError(f"{mesh_path}: mesh has vertices more than {MAX_COORD_M:.0e} m from the origin")
    if "faces" in doc and doc["faces"] != len(mesh.faces):
        raise WorldError(f"{side}: sidecar says {doc['faces']} faces, mesh has {len(mesh.faces)}")
    if "mesh_sha256" in doc and doc["mesh_sha256"] != mesh_digest(mesh):
        raise WorldError(f"{side}: mesh {mesh_path.name} is not the mesh this sidecar describes (sha256 differs)")

    gap = doc["gap"]
    if gap is None:
        return _scene(doc, side, mesh)
    if not isinstance(gap, dict):
        raise WorldError(f"{side}: sidecar key 'gap' must be an object, or null for a scene without a doorway")
    centre = _vec(gap, "centre", 3, side)
    normal = _vec(gap, "normal", 3, side)
    normal[2] = 0.0
    if np.linalg.norm(normal) < 1e-9:
        raise WorldError(f"{side}: gap normal must be horizontal and non-zero")
    normal /= np.linalg.norm(normal)
    width = gap.get("width", 0)
    if isinstance(width, bool) or not isinstance(width, (int, float)) or not np.isfinite(width) or width <= 0:
        raise WorldError(f"{side}: gap width must be > 0, got {gap.get('width')!r}")
    width = float(width)
    lo, hi = mesh.bounds
    try:
        bounds = np.asarray(doc.get("bounds", [lo[:2], hi[:2]]), float).reshape(2, 2)
    except (TypeError, ValueError) as err:
        raise WorldError(f"{side}: bounds must be 2x2 numbers") from err
    if not (np.all(np.isfinite(bounds)) and np.all(bounds[0] < bounds[1])):
        raise WorldError(f"{side}: bounds must be [[xmin, ymin], [xmax, ymax]] with min < max, got {bounds.tolist()}")
    if np.any(bounds[0] < lo[:2] - PART_TOLERANCE_M) or np.any(bounds[1] > hi[:2] + PART_TOLERANCE_M):
        raise WorldError(f"{side}: bounds {bounds.tolist()} reach outside the mesh "
                         f"({np.round(lo[:2], 3).tolist()} to {np.round(hi[:2], 3).tolist()})")
    if not (np.all(centre[:2] >= lo[:2]) and np.all(centre[:2] <= hi[:2])):
        raise WorldError(f"{side}: gap centre {centre.tolist()} lies outside the mesh")
    t = float(doc.get("wall_thickness", 0.2))
    if "markers" in doc:
        try:
            markers = np.asarray(doc["markers"], float)
        except (TypeError, ValueError) as err:
            raise WorldError(f"{side}: markers must be 4x3 finite numbers") from err
        if markers.shape != (4, 3) or not np.all(np.isfinite(markers)):
            raise WorldError(f"{side}: markers must be 4x3 finite numbers")
    else:
        m2 = centre - normal * (t / 2 + robot.LENGTH_M / 2)
        m3 = centre + normal * (t / 2 + robot.LENGTH_M / 2)
        markers = np.stack([m2 - 1.5 * normal, m2, m3, m3 + 1.5 * normal])
    meta = DoorwayMeta(
        gap_centre=tuple(centre), normal=tuple(normal), width=width, markers=tuple(map(tuple, markers)),
        door_type=str(doc.get("door_type", "unknown")), seed=doc.get("seed"),
        passable=bool(doc.get("passable", width > robot.WIDTH_M)), wall_thickness=t,
        bounds=tuple(map(tuple, bounds)), params=dict(doc.get("params", {})),
    )
    world = World(str(doc.get("name", side.stem)), mesh, _parts(doc, side, mesh), meta)
    measured = measure_width(world)
    if not abs(measured - width) <= WIDTH_TOLERANCE_M:
        raise WorldError(f"{side}: sidecar says the gap is {width:.3f} m wide, the mesh measures {measured:.3f} m")
    return world


def _scene(doc: dict, side: Path, mesh: trimesh.Trimesh) -> World:
    """A world without a doorway (``"gap": null``), such as a recording's twin."""
    meta = scene_meta(mesh, params=doc.get("params", {}), seed=doc.get("seed"),
                      wall_thickness=doc.get("wall_thickness", 0.2))
    return World(str(doc.get("name", side.stem)), mesh, _parts(doc, side, mesh), meta)


_SIDECAR_TYPES = {"mesh": str, "name": str, "door_type": str, "passable": bool, "params": dict,
                  "parts": list, "markers": list, "bounds": list, "wall_thickness": (int, float), "faces": int,
                  "mesh_sha256": str}


def _check_types(doc: dict, side: Path) -> None:
    """Refuse sidecar values of the wrong JSON type, and names that are not plain file names
    (a world's name becomes a file name: ``render-grid SET --out DIR`` writes ``DIR/NAME.png``)."""
    for key, kind in _SIDECAR_TYPES.items():
        if key in doc and (not isinstance(doc[key], kind) or (kind is not bool and isinstance(doc[key], bool))):
            raise WorldError(f"{side}: sidecar key {key!r} has the wrong type ({type(doc[key]).__name__})")
    try:
        safe_name(doc.get("name", side.stem), "world name")
    except OutputError as err:
        raise WorldError(f"{side}: {err}") from err
    wt = doc.get("wall_thickness", 0.2)
    if not (np.isfinite(wt) and 0 < wt < 10):
        raise WorldError(f"{side}: wall_thickness must be in (0, 10) m, got {wt!r}")


def _within_folder(path: Path, folder: Path) -> bool:
    inner, outer = Path(os.path.realpath(path)), Path(os.path.realpath(folder))
    return inner == outer or outer in inner.parents


def _parts(doc: dict, side: Path, mesh: trimesh.Trimesh) -> tuple[Part, ...]:
    if "parts" in doc:
        parts = tuple(_part(p, side) for p in doc["parts"])
        for p in parts:
            _check_part(p, mesh, side)
        return parts
    return (Part("mesh", "mesh", None, tuple(map(tuple, np.eye(4))), (0, len(mesh.faces))),)


def _check_part(p: Part, mesh: trimesh.Trimesh, side: Path) -> None:
    """Refuse a part whose faces are not the mesh's, or (a box) whose box is not where its faces
    are: every vertex of its faces, in the box's frame, on the box within PART_TOLERANCE_M, and the
    faces reaching the box's extent on every axis."""
    start, count = p.faces
    if not (isinstance(start, int) and isinstance(count, int) and 0 <= start and 0 < count
            and start + count <= len(mesh.faces)):
        raise WorldError(f"{side}: part {p.name!r} names faces {start}..{start + count} of a mesh of "
                         f"{len(mesh.faces)}")
    if p.size is None:
        return
    tf, size = np.asarray(p.transform, float), np.asarray(p.size, float)
    if tf.shape != (4, 4) or size.shape != (3,) or not (np.all(np.isfinite(tf)) and np.all(np.isfinite(size))) \
            or np.any(size <= 0) or not np.allclose(tf[:3, :3] @ tf[:3, :3].T, np.eye(3), atol=1e-6):
        raise WorldError(f"{side}: part {p.name!r} needs a positive finite size (3) and a rigid transform (4x4)")
    v = mesh.vertices[np.unique(mesh.faces[start:start + count])]
    local = (v - tf[:3, 3]) @ tf[:3, :3]
    off = np.abs(np.abs(local).max(0) - size / 2).max()
    if off > PART_TOLERANCE_M:
        raise WorldError(f"{side}: part {p.name!r} is not where its faces are (its box is {off:.3g} m from them); "
                         "the physics would collide with the box, not with the mesh")


def _part(p: dict, side: Path) -> Part:
    try:
        hinge = p.get("hinge")
        if hinge is not None:
            hinge = (tuple(hinge[0]), tuple(hinge[1]), float(hinge[2]))
        return Part(p["name"], p["kind"], tuple(p["size"]) if p.get("size") else None,
                    tuple(map(tuple, p["transform"])), tuple(p["faces"]), float(p.get("reflectivity", 0.5)), hinge)
    except (KeyError, TypeError, IndexError, ValueError) as err:
        raise WorldError(f"{side}: malformed part entry {p!r}") from err


def save_world_set(worlds: list[World], out: str | os.PathLike, *, info: dict, overwrite: bool = False) -> Path:
    """Write a world set folder atomically (a temporary sibling renamed at the end). An existing
    folder is replaced only with ``overwrite`` and only if gapperc wrote it."""
    out = Path(out)
    if (out / "set.json").is_file() and not (out / MARK).exists() and overwrite:
        write_text(out / MARK, "")  # a world set of an earlier version: set.json says gapperc wrote it
    claim_output(out, overwrite=overwrite, folder=True, what="world set")
    with atomic_output(out, folder=True) as tmp:
        for w in worlds:
            save_world(w, tmp)
        index = {**info, "worlds": [w.name for w in worlds]}
        (tmp / "set.json").write_text(json.dumps(index, indent=1, sort_keys=True))
    return out


def load_world_set(folder: str | os.PathLike) -> list[World]:
    """Load every world listed in ``folder/set.json``, in order."""
    folder = Path(folder)
    note_input(folder)
    index = folder / "set.json"
    if not index.is_file():
        raise WorldError(f"{folder}: not a world set (no set.json)")
    try:
        names = json.loads(index.read_text())["worlds"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as err:
        raise WorldError(f"{index}: unreadable world-set index") from err
    if not isinstance(names, list):
        raise WorldError(f"{index}: 'worlds' must be a list of world names")
    try:
        names = [safe_name(n, "world name") for n in names]
    except OutputError as err:
        raise WorldError(f"{index}: {err}") from err
    return [load_world(folder / f"{n}.json") for n in names]


def load_worlds(path: str | os.PathLike) -> list[World]:
    """A world set folder, a sidecar or a mesh path: whatever ``path`` is, its worlds."""
    path = Path(path)
    if path.is_dir():
        return load_world_set(path)
    if not path.exists():
        raise WorldError(f"{path}: no such file or folder")
    return [load_world(path)]

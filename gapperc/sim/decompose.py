"""A free-form mesh into convex pieces for MuJoCo (which collides a mesh geom as its convex hull),
by CoACD (collision-aware approximate convex decomposition), cached by the mesh's hash.

A doorway mesh is concave where it matters: its convex hull fills the opening. CoACD splits it into
pieces that each stay within ``threshold`` (a fraction of the mesh's size) of the surface.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh

from gapperc.errors import ConfigError


@dataclass(frozen=True)
class DecompositionConfig:
    """CoACD's settings (its documentation explains each)."""

    threshold: float = 0.02
    """Concavity threshold, as a fraction of the mesh's bounding box diagonal: smaller, tighter pieces."""
    resolution: int = 2000
    """Surface samples per piece when measuring concavity."""
    preprocess_resolution: int = 50
    """Voxels across the mesh when CoACD first makes a non-manifold mesh watertight."""
    max_convex_hull: int = -1
    """At most this many pieces (-1: as many as the threshold needs)."""
    seed: int = 0

    def __post_init__(self):
        if not 0 < self.threshold <= 1:
            raise ConfigError(f"decomposition threshold must be in (0, 1], got {self.threshold}")


def cache_dir() -> Path:
    """Where pieces are kept between runs: ``$GAPPERC_CACHE/convex``, else ``$XDG_CACHE_HOME/gapperc/convex``,
    else ``~/.cache/gapperc/convex``."""
    root = os.environ.get("GAPPERC_CACHE") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / \
        "gapperc"
    return Path(root) / "convex"


def mesh_key(mesh: trimesh.Trimesh, config: DecompositionConfig) -> str:
    """SHA-256 of the mesh's vertices and faces (float64, int64) and the settings."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, np.int64).tobytes())
    h.update(repr(sorted(asdict(config).items())).encode())
    return h.hexdigest()


_MEMO: dict[str, list[trimesh.Trimesh]] = {}


def convex_pieces(mesh: trimesh.Trimesh, config: DecompositionConfig = DecompositionConfig(),
                  cache: Path | None = None) -> list[trimesh.Trimesh]:
    """The convex pieces of ``mesh`` (each a convex hull), from this process's memo, the cache folder
    (default :func:`cache_dir`; a cache that cannot be written is skipped), or CoACD."""
    key = mesh_key(mesh, config)
    if key in _MEMO:
        return _MEMO[key]
    path = (cache or cache_dir()) / f"{key[:32]}.npz"
    pieces = _read(path)
    if pieces is None:
        pieces = _decompose(mesh, config)
        _write(path, pieces)
    _MEMO[key] = pieces
    return pieces


def _decompose(mesh: trimesh.Trimesh, config: DecompositionConfig) -> list[trimesh.Trimesh]:
    """CoACD in a child process (a mesh it cannot handle may crash it): a watertight mesh as it
    is (exact pieces), else, or when that fails, remeshed first (``preprocess_resolution``; the
    pieces then stand up to about a voxel proud of the surface)."""
    import subprocess
    import sys
    import tempfile

    modes = ("off", "on") if mesh.is_watertight else ("on",)
    with tempfile.TemporaryDirectory(prefix="gapperc-coacd-") as tmp:
        src, dst = Path(tmp) / "mesh.npz", Path(tmp) / "pieces.npz"
        np.savez(src, v=np.asarray(mesh.vertices, float), f=np.asarray(mesh.faces, np.int64))
        for mode in modes:
            args = [str(src), str(dst), mode, repr(sorted(asdict(config).items()))]
            r = subprocess.run([sys.executable, "-m", "gapperc.sim.decompose", *args], capture_output=True, text=True)
            pieces = _read(dst) if r.returncode == 0 else None
            if pieces:
                return pieces
    raise ConfigError(f"CoACD could not split this mesh into convex pieces ({len(mesh.faces)} triangles): "
                      f"{(r.stderr.strip().splitlines() or ['exit status ' + str(r.returncode)])[-1]}")


def _run_coacd(src: str, dst: str, mode: str, settings: str) -> None:
    """The child's side of :func:`_decompose`."""
    import ast

    import coacd

    c = dict(ast.literal_eval(settings))
    with np.load(src) as z:
        v, f = z["v"], z["f"]
    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(v, f), threshold=c["threshold"], resolution=c["resolution"],
                            preprocess_mode=mode, preprocess_resolution=c["preprocess_resolution"],
                            max_convex_hull=c["max_convex_hull"], seed=c["seed"])
    hulls = [trimesh.Trimesh(pv, pf, process=False).convex_hull for pv, pf in parts]
    hulls = sorted((h for h in hulls if h.volume > 1e-9), key=lambda h: tuple(np.round(h.bounds[0], 6)))
    _write(Path(dst), hulls)


def _read(path: Path) -> list[trimesh.Trimesh] | None:
    try:
        with np.load(path) as z:
            n = int(z["n"])
            return [trimesh.Trimesh(z[f"v{i}"], z[f"f{i}"], process=False) for i in range(n)]
    except (OSError, KeyError, ValueError):
        return None


def _write(path: Path, pieces: list[trimesh.Trimesh]) -> None:
    import io

    from gapperc.files import write_bytes

    arrays = {"n": np.array(len(pieces))}
    for i, p in enumerate(pieces):
        arrays[f"v{i}"], arrays[f"f{i}"] = np.asarray(p.vertices, np.float64), np.asarray(p.faces, np.int32)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_bytes(path, buf.getvalue())  # whole or absent
    except OSError:
        pass  # a read-only home: decompose again next time


if __name__ == "__main__":
    import sys

    _run_coacd(*sys.argv[1:5])

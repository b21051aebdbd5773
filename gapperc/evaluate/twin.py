"""A recording's digital twin: the scene rebuilt as a gapperc world from its accumulated returns.

Each revolution is a range image (ring x azimuth bin); neighbouring pixels on one surface are
joined by triangles (an organised-cloud mesh, which bridges the gaps between rings on walls and
floors), and every pixel gets a small square about its point (lone returns, the mesh's rim). A static recording's
revolutions are merged pixel by pixel first. Every face carries the reflectivity its points'
intensity implies. The world is in ``map`` of the recording
(its ``base_link`` for a static one) and its sidecar says how it was recorded, so
:mod:`gapperc.evaluate.sim_to_real` can fire the same sensor from the same place.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh

from gapperc.bags.to_grid import BagData, read_bag
from gapperc.bags.types import BagError
from gapperc.perception.deskew import deskew
from gapperc.sensors.models import LidarModel
from gapperc.world.world import Part, World, scene_meta

REFLECTIVITY_LEVELS = 32
"""Faces are grouped into parts by reflectivity quantised to this many levels."""
MERGE_M = 0.05
"""A static recording's returns within this of a pixel's median range make its vertex, m."""


@dataclass(frozen=True)
class TwinConfig:
    """How a twin is rebuilt. Every default in one place."""

    edge_ratio: float = 0.08
    """Neighbouring pixels whose ranges differ by more than this share (plus 2 cm) lie on different
    surfaces: no triangle joins them (a depth edge)."""
    min_points: int = 2000
    """A recording with fewer returns cannot be rebuilt."""
    static_chamfer_m: float = 0.15
    """Revolutions of a recording without poses farther apart than this mean it moved."""
    max_revolutions: int = 40
    """At most this many revolutions, spread evenly over the recording, rebuild the twin (the
    others are never decoded): memory stays bounded whatever the recording's length."""


@dataclass(frozen=True, eq=False)
class Revolutions:
    """Returns of several revolutions in ``map``, pixel-indexed: per revolution the flat pixel (n,)
    (ring x azimuth bin, see :func:`pixels`), the range from the sensor origin (n,) m, the intensity
    (n,), the point (n, 3) and the sensor origin at its firing (n, 3)."""

    n_lasers: int
    n_bins: int
    pix: list[np.ndarray]
    rng: list[np.ndarray]
    intensity: list[np.ndarray]
    xyz: list[np.ndarray]
    org: list[np.ndarray]

    @classmethod
    def of_scans(cls, scans, trajectory, sensor) -> "Revolutions":
        """Scans placed in ``map`` along ``trajectory`` (de-skewed); non-finite returns left out."""
        out = {k: [] for k in ("pix", "rng", "intensity", "xyz", "org")}
        n_bins = 0
        for s in scans:
            x, o, _, _ = deskew(s, trajectory, sensor)
            ok = np.isfinite(x).all(1)
            ring, b, n_bins = pixels(s.points[ok], sensor.lidar, sensor.rpm)
            out["pix"].append(ring * n_bins + b)
            out["rng"].append(np.linalg.norm(x[ok] - o[ok], axis=1))
            out["intensity"].append(s.points["intensity"][ok].astype(np.float64))
            out["xyz"].append(x[ok])
            out["org"].append(o[ok])
        return cls(sensor.lidar.lasers, n_bins, **out)

    def nearest(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Revolution k's nearest return per pixel: their indices (m,), one per pixel that returned,
        in pixel order, and the count of returns of every pixel (L * B,)."""
        pix = self.pix[k]
        order = np.lexsort((self.rng[k], pix))
        first = order[np.concatenate([[True], np.diff(pix[order]) != 0])] if len(pix) else order
        return first, np.bincount(pix, minlength=self.n_lasers * self.n_bins)

    def first(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Revolution k's range image (L * B,) of nearest returns (NaN: none) and its count of returns per pixel."""
        idx, count = self.nearest(k)
        img = np.full(self.n_lasers * self.n_bins, np.nan)
        img[self.pix[k][idx]] = self.rng[k][idx]
        return img, count

    def second_return_fraction(self) -> np.ndarray:
        """(revolutions,) share of the pixels that returned with more than one return."""
        counts = [self.nearest(k)[1] for k in range(len(self.pix))]
        return np.array([(c > 1).sum() / max((c > 0).sum(), 1) for c in counts])


@dataclass(frozen=True, eq=False)
class Recording:
    """A recording's returns in ``map`` (``revs``), with the bag's data they came from."""

    data: BagData
    revs: Revolutions

    @property
    def static(self) -> bool:
        return self.data.summary.pose_source == "none"


def load_recording(paths, *, config: TwinConfig = TwinConfig(), lidar_topic=None, pose_topic=None,
                   lidar_model=None) -> Recording:
    """Read a bag's revolutions and place them in ``map``. A recording without poses must be static:
    one whose revolutions do not overlay is refused."""
    data = read_bag(paths, lidar_topic=lidar_topic, pose_topic=pose_topic, max_scans=config.max_revolutions,
                    lidar_model=lidar_model)
    if not data.summary.lidar_model:
        raise BagError(f"{data.summary.lidar_topic}: unknown lidar model (no packets, and the clouds' rings match "
                       "no model of gapperc's sensor table)")
    rec = Recording(data, Revolutions.of_scans(data.scans, data.trajectory, data.sensor))
    pts = rec.revs.xyz
    total = sum(map(len, pts))
    if total < config.min_points:
        raise BagError(f"{data.summary.lidar_topic}: {total} returns, too few to rebuild a scene "
                       f"(need {config.min_points})")
    if rec.static and len(pts) >= 2:
        d = chamfer(pts[0], pts[-1])
        if d > config.static_chamfer_m:
            raise BagError(f"the recording moves (its first and last revolutions lie {d:.2f} m apart) but has no "
                           "poses; give a bag with /odom or /tf")
    return rec


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric chamfer distance of clouds (n, 3) and (m, 3): the mean of both directions' mean
    nearest-neighbour distance, m."""
    from scipy.spatial import cKDTree

    da, _ = cKDTree(b).query(a, workers=-1)
    db, _ = cKDTree(a).query(b, workers=-1)
    return float((da.mean() + db.mean()) / 2)


def pixels(points: np.ndarray, model: LidarModel, rpm: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Range-image pixel of each return (n,) POINT_DTYPE of one revolution, in the sensor frame:
    ring (n,) and azimuth bin (n,) one firing cycle wide, and the bins a turn. The laser's azimuth
    offset is taken out, and each ring's bins are centred on its firings (their phase, the circular
    mean; lasers fire at different instants of a cycle): a firing on a bin's edge would fall either
    side with the slightest jitter."""
    n_bins = int(round(360.0 / model.azimuth_step_deg(rpm)))
    laser = model.laser_of_ring[points["ring"].astype(np.int64) % model.lasers]
    az = np.arctan2(points["y"], points["x"]).astype(np.float64) - np.deg2rad(model.azimuth_offset_deg[laser])
    u = (az % (2 * np.pi)) / (2 * np.pi) * n_bins
    ring = points["ring"].astype(np.int64) % model.lasers
    z = np.exp(2j * np.pi * u)
    mean = np.bincount(ring, z.real, model.lasers) + 1j * np.bincount(ring, z.imag, model.lasers)
    phase = np.angle(mean) / (2 * np.pi)
    b = np.floor(u - phase[ring] + 0.5).astype(np.int64) % n_bins
    return ring, b, n_bins


def _squares(centres: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles per rectangle: vertices (4k, 3) and faces (2k, 3) of rectangles centred at
    ``centres`` (k, 3) with half-sides ``u``, ``v`` (k, 3)."""
    verts = np.stack([centres - u - v, centres + u - v, centres + u + v, centres - u + v], 1).reshape(-1, 3)
    base = 4 * np.arange(len(centres))[:, None]
    faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]], 1).reshape(-1, 3)
    return verts, faces


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (k, 3) spanning the plane normal to unit ``n`` (k, 3)."""
    ref = np.where(np.abs(n[:, 2:3]) < 0.9, [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    u = np.cross(n, ref)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(n, u)


def _reflectivity(intensity: np.ndarray, cos_inc: np.ndarray) -> np.ndarray:
    """Surface reflectivity in [0, 1] that the simulator's intensity model (255 reflectivity
    cos(incidence)) needs to give these intensities."""
    return np.clip(intensity / 255.0 / np.maximum(cos_inc, 0.3), 0.01, 1.0)


def reconstruct(rec: Recording, config: TwinConfig = TwinConfig()) -> World:
    """The twin world of a recording: each revolution's range image (ring x azimuth bin, nearest
    return) meshed between neighbouring pixels on one surface, a static recording's revolutions
    first merged pixel by pixel (the median range, the mean of the points near it); every pixel
    also a small square about its point."""
    revs = rec.revs
    images = []
    for k in range(len(revs.pix)):
        i = revs.nearest(k)[0]
        images.append((revs.pix[k][i], revs.xyz[k][i], revs.org[k][i], revs.rng[k][i], revs.intensity[k][i]))
    if rec.static:
        images = [_merged(images)]
    pieces = [_mesh_image(*image, (revs.n_lasers, revs.n_bins), config) for image in images]
    return _world(pieces, rec, config)


def _merged(images):
    """One image from a static recording's revolutions: per pixel the median range, and the mean
    point, origin and intensity of the returns within ``MERGE_M`` of it."""
    pix, x, o, r, inten = (np.concatenate(a) for a in zip(*images))
    order = np.lexsort((r, pix))
    pix, x, o, r, inten = pix[order], x[order], o[order], r[order], inten[order]
    start = np.flatnonzero(np.concatenate([[True], np.diff(pix) != 0]))
    count = np.diff(np.append(start, len(pix)))
    med = r[start + (count - 1) // 2]
    grp = np.repeat(np.arange(len(start)), count)
    near = np.abs(r - med[grp]) < MERGE_M
    w = np.bincount(grp, near, len(start))
    mean = [np.stack([np.bincount(grp, near * a[:, j], len(start)) for j in range(a.shape[1])], 1) / w[:, None]
            for a in (x, o, inten[:, None])]
    return pix[start], mean[0], mean[1], med, mean[2][:, 0]


def _mesh_image(pix, x, o, r, inten, shape, config: TwinConfig):
    """Triangles between neighbouring pixels (rings adjacent in elevation, bins adjacent in azimuth,
    the turn closed) whose ranges differ by less than ``edge_ratio`` of the nearer, and a square
    about every pixel's point."""
    n_rings, n_bins = shape
    vid = np.full(n_rings * n_bins, -1, np.int64)
    vid[pix] = np.arange(len(pix))
    rng_img = np.full(n_rings * n_bins, np.nan)
    rng_img[pix] = r
    ring, b = np.divmod(np.arange(n_rings * n_bins), n_bins)
    ok = ring < n_rings - 1
    p00 = np.flatnonzero(ok)
    p01 = p00 - b[p00] + (b[p00] + 1) % n_bins
    p10, p11 = p00 + n_bins, p01 + n_bins
    tris = []
    for a, c, d in ((p00, p10, p11), (p00, p11, p01)):
        ra, rc, rd = rng_img[a], rng_img[c], rng_img[d]
        with np.errstate(invalid="ignore"):
            lo, hi = np.fmin(np.fmin(ra, rc), rd), np.fmax(np.fmax(ra, rc), rd)
            good = (vid[a] >= 0) & (vid[c] >= 0) & (vid[d] >= 0) & (hi - lo < config.edge_ratio * lo + 0.02)
        tris.append(np.column_stack([vid[a][good], vid[c][good], vid[d][good]]))
    faces = np.concatenate(tris)
    # every pixel also gets a square about its point, so that a beam anywhere in its bin meets the
    # surface (the triangles end at the outermost points): along the surface where triangles
    # use it, else facing the sensor
    tri = x[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal = np.zeros_like(x)
    for j in range(3):
        np.add.at(normal, faces[:, j], fn)
    ray = x - o
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.where(length > 1e-12, normal / np.maximum(length, 1e-12), ray)
    u, v = _basis(normal)
    half = (np.pi / n_bins * 1.5 * r)[:, None]
    sq_v, sq_f = _squares(x, u * half, v * half)
    verts = np.concatenate([x, sq_v])
    faces = np.concatenate([faces, sq_f + len(x)])
    # each face's reflectivity: its corners' intensity, seen at the face's incidence
    tri = verts[faces]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    corner_i = np.concatenate([inten, np.repeat(inten, 4)])
    centre_ray = tri.mean(1) - np.concatenate([o, np.repeat(o, 4, axis=0)])[faces[:, 0]]
    centre_ray /= np.linalg.norm(centre_ray, axis=1, keepdims=True)
    refl = _reflectivity(corner_i[faces].mean(1), np.abs((nrm * centre_ray).sum(1)))
    return verts, faces, refl


def _world(pieces, rec: Recording, config: TwinConfig) -> World:
    verts, faces, refl, offset = [], [], [], 0
    for v, f, r in pieces:
        verts.append(v)
        faces.append(f + offset)
        refl.append(r)
        offset += len(v)
    v, f, r = np.concatenate(verts), np.concatenate(faces), np.concatenate(refl)
    level = np.minimum((r * REFLECTIVITY_LEVELS).astype(np.int64), REFLECTIVITY_LEVELS - 1)
    order = np.argsort(level, kind="stable")
    f, level = f[order], level[order]
    mesh = trimesh.Trimesh(v, f, process=False)
    parts, start = [], 0
    for lv in np.unique(level).tolist():
        count = int((level == lv).sum())
        parts.append(Part(f"reflectivity_{lv:02d}", "mesh", None, tuple(map(tuple, np.eye(4))), (start, count),
                          float((lv + 0.5) / REFLECTIVITY_LEVELS)))
        start += count
    s, d = rec.data.sensor, rec.data.summary
    meta = scene_meta(mesh, params={"twin": {"lidar_topic": d.lidar_topic, "lidar_model": d.lidar_model,
                                             "return_mode": d.return_mode, "static": rec.static,
                                             "sensor": asdict(s), "config": asdict(config),
                                             "revolutions": len(rec.revs.pix),
                                             "returns": int(sum(map(len, rec.revs.pix)))}})
    return World("twin", mesh, tuple(parts), meta)


def twin(paths, out: str | os.PathLike, *, config: TwinConfig = TwinConfig(), lidar_topic=None, pose_topic=None,
         lidar_model=None, overwrite: bool = False) -> tuple[World, Path]:
    """``gapperc twin``: rebuild a recording's scene and write it as a world folder (``twin.ply`` and
    ``twin.json``), whole or not at all. Returns the world and its sidecar's path."""
    from gapperc.files import atomic_output, claim_output
    from gapperc.world.io import save_world

    paths = [Path(p) for p in paths]
    out = Path(out)
    claim_output(out, inputs=paths, overwrite=overwrite, folder=True, what="--out")
    world = reconstruct(load_recording(paths, config=config, lidar_topic=lidar_topic, pose_topic=pose_topic,
                                       lidar_model=lidar_model), config)
    with atomic_output(out, folder=True) as folder:
        save_world(world, folder)
    return world, out / "twin.json"


def twin_summary(world: World) -> str:
    t = world.meta.params["twin"]
    return json.dumps({"faces": len(world.mesh.faces), "lidar_model": t["lidar_model"],
                       "return_mode": t["return_mode"], "revolutions": t["revolutions"], "returns": t["returns"]})

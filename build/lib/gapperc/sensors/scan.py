"""One puck revolution of lidar data, in the ROS Velodyne driver's XYZIRT layout, and its files."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gapperc.files import atomic_output
from gapperc.limits import MAX_SCAN_S

POINT_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2"),
                        ("time", "<f4")])
"""XYZIRT, as ``velodyne_pointcloud`` publishes. ``time`` is seconds from the revolution start."""


@dataclass(frozen=True, eq=False)
class Scan:
    """A revolution starting at ``stamp`` (s).

    ``points`` (n,) POINT_DTYPE: returns in the ``velodyne`` frame at each point's own firing time
    (so motion-skewed, as a real driver gives them). ``no_return`` (m,) POINT_DTYPE: beams that gave
    nothing, with x, y, z their unit direction in the velodyne frame and intensity 0 (a flag, never
    a range). ``world`` (n, 3) float32: the same returns placed with the true pose at their firing
    time (the undistorted ground-truth cloud in ``map``).
    """

    stamp: float
    points: np.ndarray
    no_return: np.ndarray
    world: np.ndarray

    def __len__(self) -> int:
        return len(self.points)

    @property
    def end(self) -> float:
        """Time of the revolution's last firing (return or not), s: grids are cropped then. Firing
        times that are not :func:`timed` do not count."""
        last = 0.0
        for t in (self.points["time"], self.no_return["time"]):
            if len(t):
                t = t if timed(t).all() else t[timed(t)]
                last = max(last, float(t.max()) if len(t) else 0.0)
        return self.stamp + last

    @property
    def xyz(self) -> np.ndarray:
        return np.column_stack([self.points["x"], self.points["y"], self.points["z"]])


def timed(time: np.ndarray) -> np.ndarray:
    """(n,) bool: firing times (s from the scan's stamp) that are finite and within ±MAX_SCAN_S."""
    return np.abs(time) <= MAX_SCAN_S


def save_scans_npz(scans: list[Scan], path: str | os.PathLike, **extra: np.ndarray) -> None:
    """All scans in one ``.npz``: concatenated arrays plus per-scan offsets (written atomically)."""
    path = Path(path)
    pts = np.concatenate([s.points for s in scans]) if scans else np.empty(0, POINT_DTYPE)
    nr = np.concatenate([s.no_return for s in scans]) if scans else np.empty(0, POINT_DTYPE)
    world = np.concatenate([s.world for s in scans]) if scans else np.empty((0, 3), np.float32)
    with atomic_output(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, points=pts, no_return=nr, world=world,
                            stamps=np.array([s.stamp for s in scans]),
                            point_offsets=np.cumsum([0] + [len(s.points) for s in scans]),
                            no_return_offsets=np.cumsum([0] + [len(s.no_return) for s in scans]), **extra)


def load_scans_npz(path: str | os.PathLike) -> tuple[list[Scan], dict[str, np.ndarray]]:
    """Scans written by :func:`save_scans_npz` and the extra arrays stored with them."""
    with np.load(path) as f:
        d = {k: f[k] for k in f.files}
    po, no = d.pop("point_offsets"), d.pop("no_return_offsets")
    pts, nr, world, stamps = d.pop("points"), d.pop("no_return"), d.pop("world"), d.pop("stamps")
    scans = [Scan(float(stamps[i]), pts[po[i]:po[i + 1]], nr[no[i]:no[i + 1]], world[po[i]:po[i + 1]])
             for i in range(len(stamps))]
    return scans, d


def write_cloud(points_xyz: np.ndarray, intensity: np.ndarray, path: str | os.PathLike) -> None:
    """A cloud as PCD or PLY through open3d (intensity as grey colour)."""
    import open3d as o3d

    pc = o3d.t.geometry.PointCloud()
    pc.point.positions = o3d.core.Tensor(np.ascontiguousarray(points_xyz, np.float32))
    pc.point.intensity = o3d.core.Tensor(np.ascontiguousarray(intensity, np.float32).reshape(-1, 1))
    if not o3d.t.io.write_point_cloud(str(path), pc):
        raise OSError(f"open3d could not write {path}")

"""``raycast-world`` as a library call: simulate a drive, write the clouds."""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gapperc.errors import SensorError
from gapperc.sensors.lidar import LidarSimulator
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.noise import NoiseConfig, OdometryNoise, believed_trajectory
from gapperc.sensors.scan import Scan, save_scans_npz, write_cloud
from gapperc.sensors.trajectory import Trajectory
from gapperc.world.world import World

FORMATS = ("npz", "npz-per-rev", "pcd", "ply", "bag")


def default_trajectory(world: World, speed: float = 0.5) -> Trajectory:
    """A straight drive along the gap's axis from 1.5 m before m1 to m4."""
    m = np.asarray(world.meta.markers)
    n = np.asarray(world.meta.normal)
    start, end = m[0] - 1.5 * n, m[3]
    dist = float(np.linalg.norm(end - start))
    return Trajectory.straight(start[:2], float(np.arctan2(n[1], n[0])), speed, dist / speed)


@dataclass(frozen=True, eq=False)
class RaycastResult:
    scans: list[Scan]
    trajectory: Trajectory
    believed: Trajectory
    sensor: SensorConfig
    noise: NoiseConfig
    wall_s: float

    def summary(self) -> dict:
        n_pts = sum(len(s) for s in self.scans)
        n_nr = sum(len(s.no_return) for s in self.scans)
        return {"revolutions": len(self.scans), "points": n_pts, "no_return": n_nr,
                "no_return_rate": n_nr / max(n_pts + n_nr, 1), "wall_s": self.wall_s,
                "beams_per_s": (n_pts + n_nr) / max(self.wall_s, 1e-9)}


def raycast_world(world: World, trajectory: Trajectory | None = None, *, duration: float | None = None,
                  sensor: SensorConfig = SensorConfig(), noise: NoiseConfig = NoiseConfig(),
                  odometry: OdometryNoise = OdometryNoise(), seed: int = 0, progress=None) -> RaycastResult:
    """Simulate the lidar along ``trajectory`` (default: straight through the gap) for ``duration``
    seconds (default: the whole trajectory). The believed poses carry the odometry error."""
    traj = trajectory or default_trajectory(world)
    if duration is None:
        duration = float(traj.times[-1] - traj.times[0]) or sensor.revolution_s
    if not np.isfinite(duration) or duration <= 0:
        raise SensorError(f"duration must be > 0 s, got {duration}")
    sim = LidarSimulator(world, sensor, noise, seed=seed)
    t = time.perf_counter()
    scans = sim.simulate(traj, duration, t_start=float(traj.times[0]), progress=progress)
    wall = time.perf_counter() - t
    believed = believed_trajectory(traj, odometry, np.random.default_rng([seed, 1]))
    return RaycastResult(scans, traj, believed, sensor, noise, wall)


def write_raycast(result: RaycastResult, out: str | os.PathLike, fmt: str = "npz", *, frame: str = "map") -> Path:
    """Write the clouds: ``npz`` (one file), ``npz-per-rev``, ``pcd`` or ``ply`` (a folder, one file per
    revolution, in ``frame`` map (undistorted) or sensor). Nothing partial is left on failure."""
    if fmt not in FORMATS:
        raise SensorError(f"unknown format {fmt!r}; known: {', '.join(FORMATS)}")
    if frame not in ("map", "sensor"):
        raise SensorError(f"frame must be map or sensor, got {frame!r}")
    out = Path(out)
    meta = {"sensor": asdict(result.sensor), "noise": asdict(result.noise)}
    extra = dict(trajectory_times=result.trajectory.times, trajectory_poses=result.trajectory.poses,
                 believed_times=result.believed.times, believed_poses=result.believed.poses,
                 meta_json=np.array(json.dumps(meta)))
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "npz":
        save_scans_npz(result.scans, out, **extra)
        return out
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        for i, s in enumerate(result.scans):
            if fmt == "npz-per-rev":
                save_scans_npz([s], tmp / f"scan_{i:05d}.npz", **extra)
            else:
                xyz = s.world if frame == "map" else s.xyz
                write_cloud(xyz, s.points["intensity"], tmp / f"scan_{i:05d}.{fmt}")
        if out.exists():
            shutil.rmtree(out) if out.is_dir() else out.unlink()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out

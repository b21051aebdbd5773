"""``raycast-world`` as a library call: simulate a drive, write the clouds."""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from gapperc import robot
from gapperc.choices import CloudFormat, CloudFrame, values
from gapperc.errors import SensorError
from gapperc.files import atomic_output, claim_output
from gapperc.sensors.lidar import LidarSimulator
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.noise import NoiseConfig, OdometryNoise, believed_trajectory
from gapperc.sensors.scan import POINT_DTYPE, Scan, save_scans_npz, write_cloud
from gapperc.sensors.trajectory import Trajectory
from gapperc.world.world import World

FORMATS = values(CloudFormat)
FRAMES = values(CloudFrame)
MEMORY_SHARE = 0.8
"""The share of the machine's available memory a simulation may fill with clouds."""


def clouds_bytes(duration: float, sensor: SensorConfig) -> int:
    """Memory the clouds of ``duration`` seconds take (every beam a return, both in dual mode)."""
    beams = duration / sensor.lidar.cycle_s * sensor.lidar.lasers
    per_beam = (POINT_DTYPE.itemsize + 12) * (2 if sensor.return_mode == "dual" else 1)
    return int(beams * per_beam)


def _available_bytes() -> int:
    try:
        with open("/proc/meminfo") as f:
            info = dict(line.split(":", 1) for line in f)
        return int(info["MemAvailable"].split()[0]) * 1024
    except (OSError, KeyError, ValueError):
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def default_trajectory(world: World, speed: float = 0.5) -> Trajectory:
    """A straight drive along the gap's axis from the start pose (1.5 m before m1) to m4."""
    start = robot.start_pose(world.meta.markers, world.meta.approach)
    end = np.asarray(world.meta.markers)[3]
    dist = float(np.linalg.norm(end[:2] - start[:2]))
    return Trajectory.straight(start[:2], float(start[2]), speed, dist / speed)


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
    need, have = clouds_bytes(duration, sensor), _available_bytes()
    if need > MEMORY_SHARE * have:
        raise SensorError(f"{duration:g} s of lidar needs about {need / 1e9:.3g} GB of clouds in memory, and this "
                          f"machine has {have / 1e9:.3g} GB available; simulate a shorter --duration")
    sim = LidarSimulator(world, sensor, noise, seed=seed)
    t = time.perf_counter()
    scans = sim.simulate(traj, duration, t_start=float(traj.times[0]), progress=progress)
    wall = time.perf_counter() - t
    believed = believed_trajectory(traj, odometry, np.random.default_rng([seed, 1]))
    return RaycastResult(scans, traj, believed, sensor, noise, wall)


def write_raycast(result: RaycastResult, out: str | os.PathLike, fmt: str = "npz", *, frame: str = "map",
                  overwrite: bool = False) -> Path:
    """Write the clouds: ``npz`` (one file), ``npz-per-rev``, ``pcd`` or ``ply`` (a folder, one file per
    revolution, in ``frame`` map (undistorted) or sensor). An existing output is replaced only with
    ``overwrite`` (a folder only if gapperc wrote it); nothing partial is left on failure."""
    if fmt not in FORMATS or fmt == "bag":
        raise SensorError(f"unknown format {fmt!r}; known: {', '.join(f for f in FORMATS if f != 'bag')}")
    if frame not in FRAMES:
        raise SensorError(f"frame must be map or sensor, got {frame!r}")
    out = claim_output(out, overwrite=overwrite, folder=fmt != "npz", what="clouds")
    meta = {"sensor": asdict(result.sensor), "noise": asdict(result.noise)}
    extra = dict(trajectory_times=result.trajectory.times, trajectory_poses=result.trajectory.poses,
                 believed_times=result.believed.times, believed_poses=result.believed.poses,
                 meta_json=np.array(json.dumps(meta)))
    if fmt == "npz":
        save_scans_npz(result.scans, out, **extra)
        return out
    with atomic_output(out, folder=True) as tmp:
        for i, s in enumerate(result.scans):
            if fmt == "npz-per-rev":
                save_scans_npz([s], tmp / f"scan_{i:05d}.npz", **extra)
            else:
                xyz = s.world if frame == "map" else s.xyz
                write_cloud(xyz, s.points["intensity"], tmp / f"scan_{i:05d}.{fmt}")
    return out

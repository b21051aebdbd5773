"""``raycast-world``: the simulated Velodyne driving through a world."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from gapperc.choices import CloudFormat, CloudFrame, LidarPreset, Preset, Storage
from gapperc.console import bar, say
from gapperc.errors import ConfigError
from gapperc.sensors.mount import SensorConfig


@dataclass(frozen=True, kw_only=True)
class RaycastWorld:
    world: Path = field(metadata={"argument": True})
    """World sidecar or mesh (with its sidecar beside it)."""
    out: Path
    """Output .npz file (--format npz) or folder (other formats)."""
    trajectory: Optional[Path] = None
    """Timed poses: CSV t,x,y,yaw (or t,x,y,z,roll,pitch,yaw) or .npz [default: straight through the gap at
    0.5 m/s]."""
    duration: Optional[float] = None
    """Seconds to simulate [default: the whole trajectory]."""
    noise: LidarPreset = LidarPreset.default
    """Lidar noise preset."""
    odometry: Preset = Preset.none
    """Odometry error preset of the believed poses."""
    sensor: SensorConfig = field(default_factory=SensorConfig, metadata={
        "only": ("model", "rpm", "return_mode", "tilt_deg", "gimbal_rev_s", "range_max"),
        "flags": {"model": "--sensor-model"}})
    mount_height: Optional[float] = None
    """Gimbal height above base_link, m [default: SensorConfig.mount_xyz's]."""
    fmt: CloudFormat = field(default=CloudFormat.npz, metadata={"flag": "--format"})
    """npz (one file), npz-per-rev, pcd or ply (one file per revolution), or bag (PointCloud2 and poses; see
    --storage)."""
    storage: Storage = Storage.mcap
    """Bag storage for --format bag."""
    packets: bool = False
    """With --format bag: the sensor's raw data packets (VelodyneScan on /velodyne_packets) instead of
    PointCloud2."""
    frame: CloudFrame = CloudFrame.map
    """Frame of PCD/PLY clouds: map (undistorted) or sensor."""
    seed: int = field(default=0, metadata={"min": 0})
    """Seed of every random draw."""
    overwrite: bool = False
    """Replace an existing output file, or a folder gapperc wrote (never a bag)."""

    def __post_init__(self):
        if self.duration is not None and not self.duration > 0:
            raise ConfigError(f"--duration must be > 0, got {self.duration}")
        if self.packets and self.fmt != CloudFormat.bag:
            raise ConfigError("--packets writes a bag: give --format bag")


def raycast_world(a: RaycastWorld) -> None:
    """Simulate the tilted spinning Velodyne (VLP-16 unless --sensor-model) driving through a world; write its
    clouds."""
    from gapperc.bags.episode_io import write_raycast_bag
    from gapperc.files import claim_output
    from gapperc.sensors import Trajectory, odometry_preset, preset
    from gapperc.sensors.run import raycast_world as run
    from gapperc.sensors.run import write_raycast
    from gapperc.world import load_world, world_files

    inputs = world_files(a.world) + ([a.trajectory] if a.trajectory else [])
    if a.fmt != CloudFormat.bag:
        claim_output(a.out, inputs=inputs, overwrite=a.overwrite, folder=a.fmt != CloudFormat.npz)
    odo, noise = odometry_preset(a.odometry.value), preset(a.noise.value)
    w = load_world(a.world)
    sensor = a.sensor if a.mount_height is None else dataclasses.replace(a.sensor, mount_xyz=(
        *a.sensor.mount_xyz[:2], a.mount_height))
    traj = Trajectory.load(a.trajectory) if a.trajectory else None
    with bar(desc="revolutions", unit="rev") as b:
        res = run(w, traj, duration=a.duration, sensor=sensor, noise=noise, odometry=odo, seed=a.seed,
                  progress=b.update)
    if a.fmt == CloudFormat.bag:
        path = write_raycast_bag(res, a.out, storage=a.storage.value, packets=a.packets)
    else:
        path = write_raycast(res, a.out, a.fmt.value, frame=a.frame.value, overwrite=a.overwrite)
    s = res.summary()
    say(f"{s['revolutions']} revolutions, {s['points']:,} points, no-return rate {s['no_return_rate']:.1%}, "
        f"{s['wall_s']:.2f} s ({s['beams_per_s'] / 1e6:.2f} M beams/s) -> {path}")

"""``record`` and ``bag-to-grid``: episodes as ROS bags, and any recorded bag back into grids."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from gapperc.choices import Distro, LidarPreset, PoseSource, Preset, Storage
from gapperc.console import bar, say
from gapperc.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class Record:
    world: Path = field(metadata={"argument": True})
    """World sidecar or mesh."""
    out: Path
    """Output bag (a folder for ROS 2, a .bag file for ROS 1); never overwritten."""
    storage: Storage = Storage.mcap
    """Bag storage: mcap or sqlite3 (ROS 2), or ros1."""
    distro: Distro = Distro.humble
    """ROS 2 distribution of the type store."""
    seconds: float = 15.0
    """Episode length after 0.5 s of standing still, s."""
    noise: LidarPreset = LidarPreset.default
    """Lidar noise preset."""
    odometry: Preset = Preset.none
    """Odometry error preset of /odom."""
    seed: int = field(default=0, metadata={"min": 0})
    """Seed of every random draw."""

    def __post_init__(self):
        if not self.seconds > 0:
            raise ConfigError(f"--seconds must be > 0, got {self.seconds}")


def record(a: Record) -> None:
    """Roll out one episode of the selection env with τ = its label (the scripted gap behaviour at the gap,
    go-to-goal elsewhere), lidar and perception; write it as a bag."""
    from gapperc.bags.record import record_episode
    from gapperc.world import load_world

    w = load_world(a.world)
    with bar(total=int(round(a.seconds / 0.1)) + 5, desc="steps", unit="step") as b:
        r = record_episode(w, a.out, storage=a.storage.value, distro=a.distro.value, seconds=a.seconds,
                           noise=a.noise.value, odometry=a.odometry.value, seed=a.seed, progress=b.update)
    say(f"{r.steps} steps, reached {r.reached} -> {r.path}")


@dataclass(frozen=True, kw_only=True)
class LidarSource:
    """Where a recording's lidar is."""

    lidar_topic: Optional[str] = None
    """Lidar topic [default: the first PointCloud2 or VelodyneScan]."""
    pose_topic: Optional[str] = None
    """Odometry (or /tf) topic of the poses [default: found in the bag]."""
    lidar_model: Optional[str] = None
    """The lidar model where the recording cannot tell it: VLP-32A or VLP-32B (one product id), an HDL-64E's
    variant, a cloud's model [default: from the packets, or the clouds' rings]."""


@dataclass(frozen=True, kw_only=True)
class BagToGrid(LidarSource):
    bags: list[Path] = field(metadata={"argument": True})
    """Bags: ROS 2 folders (sqlite3 or mcap), bare .mcap files or ROS 1 .bag."""
    out: Path
    """Output grid shard (.npz); a preview STEM.png beside it."""
    pose_source: PoseSource = PoseSource.auto
    """Where the poses come from (none: a static sensor)."""
    sensor_height: Optional[float] = None
    """Height above the ground of a static sensor [default: fitted to the ground plane] or of the gimbal
    [default: SensorConfig.mount_xyz's], m."""
    clouds_out: Optional[Path] = None
    """Also write each revolution as PCD (sensor frame) here."""
    bag_out: Optional[Path] = None
    """Also write a copy of the bag with /grid/bag_to_grid added."""
    storage: Storage = Storage.mcap
    """Storage of --bag-out."""
    preview: bool = True
    """Write the PNG strip."""
    overwrite: bool = False
    """Replace existing grids, preview and --clouds-out (never a bag)."""


def bag_to_grid(a: BagToGrid) -> None:
    """Turn any recorded bag, real ones included, into robot-centric grids (perception stack)."""
    from gapperc.bags.to_grid import bag_to_grid as run

    with bar(desc="scans", unit="scan") as b:
        r = run(a.bags, a.out, lidar_topic=a.lidar_topic, pose_topic=a.pose_topic, pose_source=a.pose_source.value,
                sensor_height=a.sensor_height, clouds_out=a.clouds_out, bag_out=a.bag_out, storage=a.storage.value,
                preview=a.preview, overwrite=a.overwrite, progress=b.update, lidar_model=a.lidar_model)
    s = r.summary
    say(f"read {s.messages} messages from {s.lidar_topic} ({s.lidar_model or 'unknown lidar model'}; poses: "
        f"{s.pose_source}), fused {s.scans} scans")
    for line in s.assumed:
        say(f"assumed: {line}", err=True)
    for line in s.lines():
        say(f"warning: {line}", err=True)
    say(f"wrote {a.out} ({len(r.times)} grids)")
    if a.clouds_out is not None:
        say(f"wrote {a.clouds_out}/ ({s.scans} PCD clouds)")
    for p in r.written:
        if p != a.out and (a.clouds_out is None or Path(a.clouds_out) not in p.parents):
            say(f"wrote {p}")

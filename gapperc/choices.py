"""The named choices a user makes (formats, storages, presets, sources), as enums: the one list
of each, shared by the stages that act on them and by the command line, which shows them in
``--help`` and refuses anything else before any work starts. Light to import, so ``--help`` stays
instant."""
from __future__ import annotations

from enum import Enum


class BackendKind(str, Enum):
    """Where tasks (episodes, trials) run: local processes or a Ray cluster."""

    local = "local"
    ray = "ray"


class CloudFormat(str, Enum):
    """How ``raycast-world`` writes its clouds."""

    npz = "npz"
    npz_per_rev = "npz-per-rev"
    pcd = "pcd"
    ply = "ply"
    bag = "bag"


class CloudFrame(str, Enum):
    """The frame of PCD / PLY clouds: map (undistorted) or the sensor's."""

    map = "map"
    sensor = "sensor"


class Storage(str, Enum):
    """Bag storage: ROS 2 mcap or sqlite3, or a ROS 1 ``.bag``."""

    mcap = "mcap"
    sqlite3 = "sqlite3"
    ros1 = "ros1"


class Distro(str, Enum):
    """The ROS 2 distribution whose type store writes a bag."""

    humble = "humble"
    iron = "iron"
    jazzy = "jazzy"
    foxy = "foxy"


class Preset(str, Enum):
    """Noise presets, of the lidar and of the odometry."""

    none = "none"
    default = "default"
    harsh = "harsh"


class LidarPreset(str, Enum):
    """Lidar noise presets: hand-set, and fitted from a real recording."""

    none = "none"
    default = "default"
    harsh = "harsh"
    real_vlp16 = "real-vlp16"


class ReturnMode(str, Enum):
    strongest = "strongest"
    single = "single"
    last = "last"
    dual = "dual"


class PoseSource(str, Enum):
    """Where bag-to-grid takes the poses from (none: a static sensor)."""

    auto = "auto"
    odom = "odom"
    tf = "tf"
    none = "none"


class GridSource(str, Enum):
    """Where grids come from: ground truth, ground truth with lidar-like errors, the lidar stack, or
    ground truth as a 2-D lidar would have it in view (``gapperc.sim.view_source``)."""

    gt = "gt"
    gt_noise = "gt+noise"
    lidar = "lidar"
    gt_view = "gt+view"


class Physics(str, Enum):
    """The robot's physics (``gapperc.sim.physics.PHYSICS_PRESETS``)."""

    nominal = "nominal"
    worn = "worn"
    slippery = "slippery"
    heavy = "heavy"
    box_hull = "box-hull"
    legacy = "legacy"
    belt_limited = "belt-limited"
    unlimited_belts = "unlimited-belts"


class Drive(str, Enum):
    """How commands reach the tracks (``gapperc.sim.physics.DRIVE_PRESETS``)."""

    nominal = "nominal"
    laggy = "laggy"
    noisy = "noisy"


class Recovery(str, Enum):
    """The gap behaviour's watchdog (``gapperc.sim.recovery.RECOVERIES``): none, or back off when wedged."""

    none = "none"
    backoff = "backoff"


class Start(str, Enum):
    """Where episodes start (``gapperc.sim.conditions.START_PRESETS``)."""

    nominal = "nominal"
    close = "close"
    wide = "wide"
    close_wide = "close-wide"


class Suite(str, Enum):
    """Fixed matrices of conditions (``gapperc.sim.conditions.SUITES``)."""

    robust = "robust"


def values(choice: type[Enum]) -> tuple[str, ...]:
    """The values of a choice, in order."""
    return tuple(c.value for c in choice)


GRID_SOURCES = values(GridSource)
"""The grid sources, in the one order every stage uses (a ``mix`` of them takes them in turn)."""

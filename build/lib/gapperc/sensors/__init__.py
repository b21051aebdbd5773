"""Sensors: the VLP-16 on its tilted spinning mount, raycast against worlds, with noise."""
from gapperc.sensors.lidar import LidarSimulator
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.noise import (ODOMETRY_PRESETS, PRESETS, NoiseConfig, OdometryNoise, believed_trajectory, drifted,
                                   odometry_preset, preset)
from gapperc.sensors.scan import POINT_DTYPE, Scan, load_scans_npz, save_scans_npz, write_cloud
from gapperc.sensors.trajectory import Trajectory

__all__ = ["LidarSimulator", "NoiseConfig", "ODOMETRY_PRESETS", "OdometryNoise", "POINT_DTYPE", "PRESETS", "Scan",
           "SensorConfig", "Trajectory", "believed_trajectory", "drifted", "odometry_preset", "load_scans_npz",
           "preset", "save_scans_npz", "write_cloud"]

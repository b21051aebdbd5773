"""Clouds from ``raycast-world`` as a bag: PointCloud2 per revolution and its no-return beams, or
the raw packets the sensor would send (VelodyneScan); odometry, gimbal and tilt."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from gapperc.bags import convert as C
from gapperc.bags.record import TOPICS
from gapperc.bags.writer import BagWriter
from gapperc.sensors.packets import revolution_packets
from gapperc.sensors.run import RaycastResult


def write_raycast_bag(result: RaycastResult, out: str | Path, *, storage: str = "mcap", distro: str = "humble",
                      packets: bool = False) -> Path:
    """The revolutions of ``result`` with their believed (``/odom``) and true (``/ground_truth/odom``)
    poses at every revolution boundary, the gimbal angle and the static tilt. With ``packets`` each
    revolution is written as the sensor model's data packets on ``/velodyne_packets``."""
    sensor = result.sensor
    with BagWriter(out, storage=storage, distro=distro) as bag:
        ts = bag.ts
        w = lambda key, msg, t: bag.write(*TOPICS[key], msg, C.to_ns(t))  # noqa: E731
        w("tf_static", C.tf_msg(ts, [C.transform_msg(ts, "lidar_mount", "velodyne", [0, 0, 0],
                                                     [0, np.deg2rad(sensor.tilt_deg), 0], 0)]), 0.0)
        times = sorted({s.stamp for s in result.scans} | {s.end for s in result.scans})
        for t in times:
            w("odom", C.odom_msg(ts, result.believed.at(np.array([t]))[0], [0, 0], C.to_ns(t)), t)
            w("gt_odom", C.odom_msg(ts, result.trajectory.at(np.array([t]))[0], [0, 0], C.to_ns(t), frame="map"), t)
            w("joints", C.joint_msg(ts, ["gimbal"], [float(sensor.gimbal_angle(np.array([t]))[0])], C.to_ns(t)), t)
        for s in result.scans:
            if packets:
                raw, stamps = revolution_packets(sensor.lidar, s, sensor, sensor.return_mode)
                bag.write("/velodyne_packets", "velodyne_msgs/msg/VelodyneScan", C.velodyne_scan_msg(ts, raw, stamps),
                          C.to_ns(float(stamps[-1])))
                continue
            w("cloud", C.cloud_msg(ts, s.points, C.to_ns(s.stamp)), s.stamp)
            w("no_return", C.cloud_msg(ts, s.no_return, C.to_ns(s.stamp)), s.stamp)
    return bag.final

"""Scans and points fused per second, end to end from a cloud to an updated crop, next to OctoMap
(``pyoctomap``, ``OcTree(0.1).insertPointCloud``) on the same clouds in the same run.

    OMP_NUM_THREADS=1 .venv/bin/python tools/bench_fusion.py [--seconds 3] [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

from gapperc.perception import PerceptionStack
from gapperc.perception.deskew import deskew
from gapperc.sensors import LidarSimulator, SensorConfig, preset
from gapperc.sensors.run import default_trajectory
from gapperc.world import make_world_set


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--repeats", type=int, default=5, help="best of this many runs, for each side")
    args = ap.parse_args()
    import pyoctomap

    world = make_world_set("smoke")[1]
    traj = default_trajectory(world)
    sensor = SensorConfig()
    scans = LidarSimulator(world, sensor, preset("default"), seed=0).simulate(traj, args.seconds)
    n_pts = sum(len(s) for s in scans)
    n_beams = n_pts + sum(len(s.no_return) for s in scans)
    poses = [traj.pose2d(np.array([s.stamp + 0.1]))[0][None] for s in scans]

    def ours():
        st = PerceptionStack(sensor=sensor)
        for s, p in zip(scans, poses):
            st.update(s, traj)
            st.grids(p)

    ours()
    best = min(_time(ours) for _ in range(args.repeats))
    clouds = []
    for s in scans:
        pts, org, _, _ = deskew(s, traj, sensor)
        clouds.append((np.ascontiguousarray(pts), org.mean(0)))

    def octomap():
        tree = pyoctomap.OcTree(0.1)
        for pts, o in clouds:
            tree.insertPointCloud(pts, o, max_range=30.0)

    t_oct = min(_time(octomap) for _ in range(args.repeats))  # best of as many, as for gapperc
    rate, rate_oct = n_pts / best, n_pts / t_oct
    print(f"gapperc: {len(scans) / best:7.1f} scans/s {rate / 1e6:6.2f} M points/s "
          f"({n_beams / best / 1e6:.2f} M beams/s incl. no-returns)   OctoMap: {rate_oct / 1e6:6.3f} M points/s   "
          f"ratio {rate / rate_oct:.1f}x")
    print(json.dumps({"bench": "fusion", "scans_per_s": round(len(scans) / best, 1), "points_per_s": round(rate),
                      "beams_per_s": round(n_beams / best), "octomap_points_per_s": round(rate_oct),
                      "ratio_vs_octomap": round(rate / rate_oct, 2), "points_per_scan": round(n_pts / len(scans))}))


def _time(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


if __name__ == "__main__":
    main()

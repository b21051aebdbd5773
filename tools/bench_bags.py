"""Scans per second of bag-to-grid on a simulated VLP-16 bag, next to a plain read and
deserialisation of the same bag's messages with rosbags in the same run; time split into read,
decode and fuse. The fusion kernels are loaded (numba's on-disk cache) before the clock starts;
that one-off cost per process is printed separately.

Then peak memory (``peak_rss_mb``) of ``gapperc bag-to-grid`` in a process of its own on a 2-minute
recording (the VLP-16 standing in a doorway) and on a bag of a single 5-million-point cloud, next
to a process that only reads and deserialises every message of the same bag with rosbags.

    OMP_NUM_THREADS=1 .venv/bin/python tools/bench_bags.py [--seconds 5] [--minutes 2] [--no-memory]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from gapperc.bags import typestore
from gapperc.bags.episode_io import write_raycast_bag
from gapperc.bags.to_grid import read_bag
from gapperc.perception import PerceptionStack
from gapperc.sensors import preset
from gapperc.sensors.run import raycast_world
from gapperc.world import make_world_set


sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import peak_rss_mb, room_bag  # noqa: E402

PLAIN_READ = """
import sys
from rosbags.highlevel import AnyReader
from gapperc.bags import typestore
with AnyReader([__import__("pathlib").Path(sys.argv[1])], default_typestore=typestore()) as r:
    for c, _, raw in r.messages():
        r.deserialize(raw, c.msgtype)
"""


def memory(minutes: float, work: Path) -> dict:
    """Peak RSS of bag-to-grid and of a plain rosbags read, each in its own process, MB."""
    from gapperc.bags import BagWriter
    from gapperc.bags import convert as C
    from gapperc.sensors import LidarSimulator, Trajectory

    long_bag = work / "long"
    sim = LidarSimulator(make_world_set("smoke")[0], seed=0)
    with BagWriter(long_bag) as bag:
        for k in range(int(round(minutes * 60 / 10))):  # 10 s at a time: the simulator's memory stays small too
            for s in sim.simulate(Trajectory.static((-2.0, 0.0, 0.0)), 10.0, t_start=10.0 * k):
                t = C.to_ns(s.stamp)
                bag.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", C.cloud_msg(bag.ts, s.points, t), t)
    big_bag = room_bag(work / "big", 5_000_000 - 20_000, 1)
    out = {}
    for name, bag in (("2min", long_bag), ("5m_cloud", big_bag)):
        rc, peak, err = peak_rss_mb(["-m", "gapperc.cli", "bag-to-grid", str(bag), "--pose-source", "none",
                                     "--out", str(work / f"{name}.npz")])
        if rc:
            raise SystemExit(err)
        _, plain, _ = peak_rss_mb(["-c", PLAIN_READ, str(bag)])
        out[f"peak_rss_mb_{name}"] = round(peak, 1)
        out[f"plain_read_peak_rss_mb_{name}"] = round(plain, 1)
        print(f"{name}: bag-to-grid peak {peak:7.1f} MB   plain rosbags read + deserialise {plain:7.1f} MB")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--minutes", type=float, default=2.0, help="Length of the recording whose memory is measured.")
    ap.add_argument("--no-memory", dest="memory", action="store_false")
    args = ap.parse_args()
    world = make_world_set("smoke")[1]
    res = raycast_world(world, duration=args.seconds, noise=preset("default"))
    with tempfile.TemporaryDirectory() as d:
        bag = write_raycast_bag(res, Path(d) / "sim")
        ts = typestore()
        t = time.perf_counter()
        with AnyReader([bag], default_typestore=ts) as r:
            raws = [(c, raw) for c, _, raw in r.messages()]
        t_read = time.perf_counter() - t
        t = time.perf_counter()
        with AnyReader([bag], default_typestore=ts) as r:
            for c, raw in raws:
                r.deserialize(raw, c.msgtype)
        t_deser = time.perf_counter() - t
        t = time.perf_counter()
        data = read_bag([bag])
        scans, traj, sensor = data.scans, data.trajectory, data.sensor
        t_decode = time.perf_counter() - t  # read + deserialise + points by name and offset
        t = time.perf_counter()
        PerceptionStack(sensor=sensor).update(scans[0], traj)  # loads the compiled kernels, once a process
        t_warm = time.perf_counter() - t
        t = time.perf_counter()
        stack = PerceptionStack(sensor=sensor)
        for s in scans:
            stack.update(s, traj)
            stack.grids(traj.pose2d(np.array([s.end])))
        t_fuse = time.perf_counter() - t
    n = len(scans)
    total = t_decode + t_fuse
    plain = t_read + t_deser
    out = {"bench": "bags", "scans": n, "bag_to_grid_scans_per_s": round(n / total, 1),
           "x_realtime": round(n / total / 10.0, 2), "plain_read_deserialize_scans_per_s": round(n / plain, 1),
           "read_s": round(t_read, 3), "deserialize_s": round(t_deser, 3), "read_decode_s": round(t_decode, 3),
           "fuse_s": round(t_fuse, 3), "kernel_load_s": round(t_warm, 3),
           "ratio_vs_plain_read": round(plain / total, 3)}
    if args.memory:
        with tempfile.TemporaryDirectory() as d:
            out.update(memory(args.minutes, Path(d)))
    print(f"bag-to-grid {n / total:7.1f} scans/s ({n / total / 10:.1f} x real time)   plain rosbags read + deserialise "
          f"{n / plain:7.1f} scans/s   split: read+decode {t_decode:.2f} s, fuse {t_fuse:.2f} s "
          f"(+ {t_warm:.2f} s once per process to load the compiled kernels)")
    print(json.dumps(out))


if __name__ == "__main__":
    main()

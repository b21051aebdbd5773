"""Scans per second of bag-to-grid on a simulated VLP-16 bag, next to a plain read and
deserialisation of the same bag's messages with rosbags in the same run; time split into read,
decode and fuse. The fusion kernels are loaded (numba's on-disk cache) before the clock starts;
that one-off cost per process is printed separately.

    OMP_NUM_THREADS=1 .venv/bin/python tools/bench_bags.py [--seconds 5]
"""
from __future__ import annotations

import argparse
import json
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=5.0)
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
    print(f"bag-to-grid {n / total:7.1f} scans/s ({n / total / 10:.1f} x real time)   plain rosbags read + deserialise "
          f"{n / plain:7.1f} scans/s   split: read+decode {t_decode:.2f} s, fuse {t_fuse:.2f} s "
          f"(+ {t_warm:.2f} s once per process to load the compiled kernels)")
    print(json.dumps(out))


if __name__ == "__main__":
    main()

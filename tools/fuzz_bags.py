"""Damaged and extreme bags through ``gapperc bag-to-grid``, every case in this one process.

For each storage (mcap, sqlite3, ROS 1) one short recorded episode is the reference. Its damaged
copies (cut at random lengths and by a single byte, random byte flips) and copies with one message
made extreme (non-finite and huge values in every field the conversion reads) go through the
command line's entry point. Each case must end with exit status 0 or 2 and no traceback; exit 2 with
one line and no output file; exit 0 with the reference grids, or a warning that names what was
skipped. A crash (segfault) ends this process, which the caller sees as its exit status.

    .venv/bin/python tools/fuzz_bags.py --seed 0 --cases 40       # a larger sweep than the tests

Ends with one JSON line: ``{"fuzz": "bags", "cases": N, "exit_0": .., "exit_2": .., "failures": [...]}``.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

STORAGES = ("mcap", "sqlite3", "ros1")


@dataclass
class Case:
    name: str
    bag: Path


def record(work: Path, storage: str) -> Path:
    """A 1 s episode of the first smoke world as a bag of ``storage``."""
    from gapperc.bags.record import record_episode
    from gapperc.world import make_world_set

    return record_episode(make_world_set("smoke")[0], work / f"ref_{storage}", storage=storage, seconds=1.0,
                          odometry="default", seed=0).path


def data_file(bag: Path) -> Path:
    """The file holding the messages: the bag itself (ROS 1) or the one inside its folder."""
    return bag if bag.is_file() else next(p for p in bag.iterdir() if p.suffix in (".mcap", ".db3"))


def damaged(ref: Path, work: Path, rng: np.random.Generator, n: int) -> list[Case]:
    """``n`` copies of ``ref``: cut by one byte, cut at random lengths, and 1 to 300 random byte flips."""
    blob = data_file(ref).read_bytes()
    cases = []
    for i in range(n):
        dst = work / f"{ref.name}_dmg{i}{'.bag' if ref.is_file() else ''}"
        data = bytearray(blob)
        if i == 0:
            data, what = data[:-1], "cut by 1 byte"
        elif i % 2:
            cut = int(rng.integers(len(data) // 20, len(data)))
            data, what = data[:cut], f"cut at {cut} of {len(blob)} bytes"
        else:
            k = int(rng.choice([1, 3, 30, 300]))
            for j in rng.integers(0, len(data), k):
                data[j] ^= 1 << int(rng.integers(8))
            what = f"{k} byte flips"
        if ref.is_file():
            dst.write_bytes(bytes(data))
        else:
            shutil.copytree(ref, dst)
            (dst / data_file(ref).name).write_bytes(bytes(data))
        cases.append(Case(f"{ref.name}: {what}", dst))
    return cases


EXTREMES = (float("nan"), float("inf"), -float("inf"), 1e300, -1e300, 1e19)


FIELDS = ("odom.x", "odom.qw", "odom.qz", "odom.stamp", "tf_static.qx", "tf_static.y", "joint.position",
          "joint.stamp", "cloud.x", "cloud.time", "cloud.stamp", "cloud.width", "cloud.point_step", "cloud.offset",
          "cloud.datatype", "no_return.time")
"""Every message field bag-to-grid reads, as ``topic.field``."""


def extreme(work: Path, storage: str, rng: np.random.Generator, n: int) -> list[Case]:
    """``n`` short bags in which one message has one field the conversion reads set to an extreme."""
    cases = []
    for i in range(n):
        field = FIELDS[int(rng.integers(len(FIELDS)))]
        value = EXTREMES[int(rng.integers(len(EXTREMES)))]
        victim = int(rng.integers(5))
        path = write_drive(work / f"ext_{storage}_{i}", storage, field, value, victim)
        cases.append(Case(f"{storage} bag, {field} = {value} in message #{victim}", path))
    return cases


def write_drive(path: Path, storage: str, field: str | None = None, value: float = 0.0, victim: int = -1) -> Path:
    """0.5 s of lidar driving at the first smoke world's gap, as a bag with /odom, /joint_states,
    /tf_static and the clouds; message ``victim`` of ``field``'s topic gets ``value``."""
    from gapperc.bags import BagWriter
    from gapperc.bags import convert as C
    from gapperc.sensors import LidarSimulator, SensorConfig, Trajectory
    from gapperc.world import make_world_set

    sensor = SensorConfig()
    traj = Trajectory.straight((-3.0, 0.0), 0.0, 0.5, 1.0)
    scans = LidarSimulator(make_world_set("smoke")[0], sensor, seed=0).simulate(traj, 0.5)
    with BagWriter(path, storage=storage) as bag:
        ts = bag.ts
        tfs = C.tf_msg(ts, [C.transform_msg(ts, "lidar_mount", "velodyne", [0, 0, 0],
                                            [0, np.deg2rad(sensor.tilt_deg), 0], 0)])
        if field == "tf_static.qx":
            tfs.transforms[0].transform.rotation.x = value
        if field == "tf_static.y":
            tfs.transforms[0].transform.translation.y = value
        bag.write("/tf_static", "tf2_msgs/msg/TFMessage", tfs, 0)
        for k, s in enumerate(scans):
            t_ns = C.to_ns(s.stamp)
            hit = field if k == victim else None
            odom = C.odom_msg(ts, traj.at(np.array([s.stamp]))[0], [0.5, 0], t_ns)
            p, q = odom.pose.pose.position, odom.pose.pose.orientation
            if hit == "odom.x":
                p.x = value
            if hit == "odom.qw":
                q.w = value
            if hit == "odom.qz":
                q.z = value
            if hit == "odom.stamp":
                odom.header.stamp.sec = 2**31 - 1
            bag.write("/odom", "nav_msgs/msg/Odometry", odom, t_ns)
            angle = float(sensor.gimbal_angle(np.array([s.stamp]))[0])
            joint = C.joint_msg(ts, ["gimbal"], [value if hit == "joint.position" else angle], t_ns)
            if hit == "joint.stamp":
                joint.header.stamp.sec = 2**31 - 1
            bag.write("/joint_states", "sensor_msgs/msg/JointState", joint, t_ns)
            pts = s.points.copy()
            if hit in ("cloud.x", "cloud.time"):
                with np.errstate(over="ignore"):
                    pts[hit.split(".")[1]][: len(pts) // 3] = value
            cloud = C.cloud_msg(ts, pts, t_ns)
            if hit == "cloud.stamp":
                cloud.header.stamp.sec = 2**31 - 1
            if hit == "cloud.width":
                cloud.width = int(len(pts) * 4)
            if hit == "cloud.point_step":
                cloud.point_step = 0
            if hit == "cloud.offset":
                cloud.fields[0].offset = 10**6
            if hit == "cloud.datatype":
                cloud.fields[1].datatype = 99
            bag.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", cloud, t_ns)
            nr = s.no_return.copy()
            if hit == "no_return.time":
                with np.errstate(over="ignore"):
                    nr["time"][:] = value
            bag.write("/velodyne_points/no_return", "sensor_msgs/msg/PointCloud2", C.cloud_msg(ts, nr, t_ns), t_ns)
    return bag.final


def run(bag: Path, out: Path) -> tuple[int, str]:
    """``gapperc bag-to-grid BAG --out OUT`` in this process: exit status and stderr."""
    from gapperc.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = main(["bag-to-grid", str(bag), "--out", str(out), "--no-preview"])
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 1
        except BaseException as e:  # noqa: BLE001  what the check reports as a traceback
            rc, err = -1, io.StringIO(f"Traceback: {type(e).__name__}: {e}")
    return rc, err.getvalue()


def check(case: Case, out: Path, reference: np.ndarray, verbose: bool = False) -> tuple[int, str | None]:
    """Run one case; the exit status and the broken rule, if any."""
    rc, err = run(case.bag, out)
    if verbose:
        print(f"[{rc}] {case.name}: {(err.strip().splitlines() or ['(no warning)'])[0][:160]}")
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if rc not in (0, 2) or "Traceback" in err:
        return rc, f"exit {rc}: {err.strip()[-300:]}"
    if rc == 2:
        if len(lines) != 1:
            return rc, f"exit 2 with {len(lines)} lines: {err.strip()[-300:]}"
        if out.exists():
            return rc, "exit 2 left an output file"
        return rc, None
    if not out.exists():
        return rc, "exit 0 without an output file"
    with np.load(out) as f:
        states = f["states"]
    same = states.shape == reference.shape and (states == reference).all()
    if not same and not any(ln.startswith("warning:") for ln in lines):
        return rc, "exit 0 with grids that differ from the undamaged bag's and no warning"
    return rc, None


def sweep(seed: int, cases: int, work: Path, verbose: bool = False) -> dict:
    """``cases`` damaged and ``cases`` extreme bags per storage, from ``seed``."""
    rng = np.random.default_rng(seed)
    counts, failures = {0: 0, 2: 0}, []
    for storage in STORAGES:
        ref = record(work, storage)
        ref_out = work / f"ref_{storage}.npz"
        rc, err = run(ref, ref_out)
        if rc != 0:
            raise SystemExit(f"the undamaged {storage} bag fails: {err}")
        with np.load(ref_out) as f:
            reference = f["states"]
        clean_out = work / f"clean_{storage}.npz"
        rc, err = run(write_drive(work / f"clean_{storage}", storage), clean_out)
        if rc != 0:
            raise SystemExit(f"the undamaged {storage} drive fails: {err}")
        with np.load(clean_out) as f:
            clean = f["states"]
        batch = [(c, reference) for c in damaged(ref, work, rng, cases)]
        batch += [(c, clean) for c in extreme(work, storage, rng, cases)]
        for k, (case, ref_states) in enumerate(batch):
            rc, problem = check(case, work / f"out_{storage}_{k}.npz", ref_states, verbose)
            counts[rc] = counts.get(rc, 0) + 1
            if problem:
                failures.append(f"{case.name}: {problem}")
    return {"fuzz": "bags", "seed": seed, "cases": sum(counts.values()), "exit_0": counts[0], "exit_2": counts[2],
            "failures": failures}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cases", type=int, default=20, help="damaged and extreme cases per storage")
    ap.add_argument("--work", type=Path, default=None, help="folder for the bags (default: a temporary one)")
    ap.add_argument("--verbose", action="store_true", help="print each case's exit status and first stderr line")
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="gapperc-fuzz-"))
    work.mkdir(parents=True, exist_ok=True)
    res = sweep(a.seed, a.cases, work, a.verbose)
    for f in res["failures"]:
        print(f"FAIL {f}")
    print(json.dumps(res))
    if a.work is None:
        shutil.rmtree(work, ignore_errors=True)
    sys.exit(1 if res["failures"] else 0)


if __name__ == "__main__":
    main()

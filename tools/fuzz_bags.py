"""Damaged and extreme bags through ``gapperc bag-to-grid``, every case in this one process.

For each storage (mcap, sqlite3, ROS 1) one short recorded episode is the reference. Its damaged
copies (cut at random lengths and by a single byte, random byte flips) and copies with one message
made extreme (non-finite and huge values in every field the conversion reads) go through the
command line's entry point. So do the odd inputs another tool or a careless hand makes: sqlite
rows with TEXT data or a NULL timestamp, repeated rows, a folder of two storages, FIFOs, device
files and symbolic link loops, and (with the real packet recording) packet stamps that are zero,
negative or repeated and an unknown factory byte in the first packet. Each case must end with
exit status 0 or 2 and no traceback; exit 2 with one line and no output file; exit 0 with the
reference grids, or a warning that names what was skipped (the file kinds must exit 2). A crash
(segfault) ends this process, which the caller sees as its exit status.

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
REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "vlp16_packets"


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


def _sql(bag: Path, dst: Path, script: str) -> Path:
    """A copy of the sqlite3 bag ``bag`` with ``script`` run on its database."""
    import sqlite3

    shutil.copytree(bag, dst)
    con = sqlite3.connect(data_file(dst))
    con.executescript(script)
    con.commit()
    con.close()
    return dst


UNCONSTRAINED = ("create table m2 (id INTEGER PRIMARY KEY, topic_id INTEGER, timestamp INTEGER, data BLOB);"
                 "insert into m2 select id, topic_id, timestamp, data from messages; drop table messages;"
                 "alter table m2 rename to messages;")
"""The messages table as a recorder that declares no NOT NULL writes it."""


def odd_sqlite(ref: Path, work: Path, rng: np.random.Generator) -> list[Case]:
    """Rows of other types and repeated rows in copies of the sqlite3 reference."""
    lidar = "(select id from topics where name = '/velodyne_points')"
    k = int(rng.integers(1, 6))
    scripts = {
        "TEXT data in a lidar row": f"update messages set data = 'text' where id in (select id from messages "
                                    f"where topic_id = {lidar} limit 1 offset {k});",
        "a NULL timestamp": UNCONSTRAINED + f"update messages set timestamp = NULL where id in (select id from "
                                            f"messages where topic_id = {lidar} limit 1 offset {k});",
        "a NULL data": UNCONSTRAINED + f"update messages set data = NULL where id = {k};",
        "every row twice": "insert into messages (topic_id, timestamp, data) select topic_id, timestamp, data "
                           "from messages;",
        "one lidar row twice": f"insert into messages (topic_id, timestamp, data) select topic_id, timestamp, data "
                               f"from messages where topic_id = {lidar} limit 1 offset {k};",
    }
    return [Case(f"sqlite3: {what}", _sql(ref, work / f"odd_sql_{i}", script))
            for i, (what, script) in enumerate(scripts.items())]


def odd_files(refs: dict[str, Path], work: Path) -> list[Case]:
    """Bags that are not regular files, a folder of two storages, one bag named twice: each refused."""
    import os

    cases = []
    mixed = work / "odd_mixed"
    shutil.copytree(refs["sqlite3"], mixed)
    shutil.copy(data_file(refs["mcap"]), mixed)
    cases.append(Case("a folder of .mcap and .db3", mixed))
    fifo = work / "odd_fifo"
    fifo.mkdir()
    os.mkfifo(fifo / "fifo_0.db3")
    cases += [Case("a folder with a FIFO .db3", fifo), Case("a FIFO .db3", fifo / "fifo_0.db3")]
    for dev in ("/dev/zero", "/dev/urandom"):
        link = work / f"odd_{Path(dev).name}.mcap"
        link.symlink_to(dev)
        cases.append(Case(f"a .mcap linked to {dev}", link))
    loop = work / "odd_loop.mcap"
    loop.symlink_to(loop)
    cases.append(Case("a symbolic link loop", loop))
    return cases


def odd_packets(real: Path, work: Path, rng: np.random.Generator) -> list[Case]:
    """Copies of the real packet recording with one message's packet stamps zero, negative or all
    the same, or its first packet's factory byte unknown."""
    import sqlite3

    from gapperc.bags import typestore

    ts = typestore()
    kinds = ("zero stamps", "negative stamps", "repeated stamps", "an unknown factory byte")
    cases = []
    for i, kind in enumerate(kinds):
        dst = work / f"odd_packets_{i}"
        shutil.copytree(real, dst, copy_function=shutil.copyfile)
        con = sqlite3.connect(data_file(dst))
        rows = con.execute("select id, data from messages order by timestamp").fetchall()
        victim = 0 if kind == "an unknown factory byte" else int(rng.integers(len(rows)))
        rowid, blob = rows[victim]
        msg = ts.deserialize_cdr(blob, "velodyne_msgs/msg/VelodyneScan")
        for j, pk in enumerate(msg.packets):
            if kind == "zero stamps":
                pk.stamp.sec = pk.stamp.nanosec = 0
            elif kind == "negative stamps":
                pk.stamp.sec = -1 - j
            elif kind == "repeated stamps":
                pk.stamp.sec, pk.stamp.nanosec = msg.packets[0].stamp.sec, msg.packets[0].stamp.nanosec
        if kind == "an unknown factory byte":
            msg.packets[0].data = msg.packets[0].data.copy()
            msg.packets[0].data[1205] = 0x31
        con.execute("update messages set data = ? where id = ?",
                    (bytes(ts.serialize_cdr(msg, "velodyne_msgs/msg/VelodyneScan")), rowid))
        con.commit()
        con.close()
        cases.append(Case(f"real packets: {kind} in message #{victim}", dst))
    return cases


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
    if reference is None:
        return rc, "exit 0 on an input that must be refused"
    with np.load(out) as f:
        states = f["states"]
    same = states.shape == reference.shape and (states == reference).all()
    if not same and not any(ln.startswith("warning:") for ln in lines):
        return rc, "exit 0 with grids that differ from the undamaged bag's and no warning"
    return rc, None


def reference(bag: Path, out: Path) -> np.ndarray:
    rc, err = run(bag, out)
    if rc != 0:
        raise SystemExit(f"the undamaged {bag} fails: {err}")
    with np.load(out) as f:
        return f["states"]


def sweep(seed: int, cases: int, work: Path, verbose: bool = False, real: Path | None = None) -> dict:
    """``cases`` damaged and ``cases`` extreme bags per storage, from ``seed``, and the odd inputs."""
    rng = np.random.default_rng(seed)
    counts, failures = {0: 0, 2: 0}, []
    refs: dict[str, Path] = {}

    def tally(batch):
        for k, (case, ref_states) in enumerate(batch):
            rc, problem = check(case, work / f"out_{len(failures)}_{sum(counts.values())}_{k}.npz", ref_states,
                                verbose)
            counts[rc] = counts.get(rc, 0) + 1
            if problem:
                failures.append(f"{case.name}: {problem}")

    for storage in STORAGES:
        ref = refs[storage] = record(work, storage)
        ref_states = reference(ref, work / f"ref_{storage}.npz")
        clean = reference(write_drive(work / f"clean_{storage}", storage), work / f"clean_{storage}.npz")
        batch = [(c, ref_states) for c in damaged(ref, work, rng, cases)]
        batch += [(c, clean) for c in extreme(work, storage, rng, cases)]
        if storage == "sqlite3":
            batch += [(c, ref_states) for c in odd_sqlite(ref, work, rng)]
        tally(batch)
    tally([(c, None) for c in odd_files(refs, work)])
    if real is not None and real.is_dir():
        real_states = reference(real, work / "ref_real.npz")
        tally([(c, real_states) for c in odd_packets(real, work, rng)])
    return {"fuzz": "bags", "seed": seed, "cases": sum(counts.values()), "exit_0": counts[0], "exit_2": counts[2],
            "failures": failures}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cases", type=int, default=20, help="damaged and extreme cases per storage")
    ap.add_argument("--work", type=Path, default=None, help="folder for the bags (default: a temporary one)")
    ap.add_argument("--verbose", action="store_true", help="print each case's exit status and first stderr line")
    ap.add_argument("--real", type=Path, default=REAL, help="the real packet recording (default: ../shared's)")
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="gapperc-fuzz-"))
    work.mkdir(parents=True, exist_ok=True)
    res = sweep(a.seed, a.cases, work, a.verbose, real=a.real)
    for f in res["failures"]:
        print(f"FAIL {f}")
    print(json.dumps(res))
    if a.work is None:
        shutil.rmtree(work, ignore_errors=True)
    sys.exit(1 if res["failures"] else 0)


if __name__ == "__main__":
    main()

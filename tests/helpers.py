"""Small hand-made worlds whose geometry the tests know exactly, and numpy references for the
compiled kernels; the CLI run in this process."""
from __future__ import annotations

import contextlib
import hashlib
import io
import os
import subprocess
from pathlib import Path

import numpy as np
import trimesh

from gapperc import robot
from gapperc.sensors.trajectory import rpy_to_matrix
from gapperc.world.doorway import _box, assemble
from gapperc.world.world import DoorwayMeta


def embree_ranges(mesh, o, d):
    """Independent reference: range (n,) along each ray (origins ``o``, unit directions ``d``, (n, 3))
    to its first hit on ``mesh`` by trimesh + embreex, ``inf`` where it misses."""
    o, d = np.asarray(o, np.float64), np.asarray(d, np.float64)
    loc, ray, _ = trimesh.ray.ray_pyembree.RayMeshIntersector(mesh).intersects_location(o, d, multiple_hits=False)
    t = np.full(len(o), np.inf)
    t[ray] = np.linalg.norm(loc - o[ray], axis=1)
    return t


def body_mesh():
    """The robot's body and payload boxes (``robot.BODY_BOXES``) as one mesh, in base_link."""
    return trimesh.util.concatenate([trimesh.creation.box(bounds=bx) for bx in robot.BODY_BOXES])


def box_world(boxes, half: float = 8.0, reflectivity: float = 0.5):
    """An open (2 half)^2 m floor with the given ((lo), (hi)) boxes."""
    parts = [_box("floor", "floor", (-half, -half, -0.05), (half, half, 0), 0.3)]
    parts += [_box(f"b{i}", "clutter", lo, hi, reflectivity) for i, (lo, hi) in enumerate(boxes)]
    meta = DoorwayMeta((0, 0, 0), (1, 0, 0), 1.0, ((0, 0, 0),) * 4, "none", 0, True, 0.1,
                       ((-half, -half), (half, half)))
    return assemble("boxes", parts, meta)


def facing_the_wall_beside(world, before_m: float = 1.2, aside_m: float = 1.0) -> tuple[float, float, float]:
    """A pose (x, y, yaw) ``before_m`` m before the gap's entrance marker along its approach and
    ``aside_m`` m to its left, facing along the approach: driven straight, the robot meets the wall
    beside the opening."""
    m2, approach = np.asarray(world.meta.markers[1])[:2], np.asarray(world.meta.approach)[:2]
    xy = m2 - before_m * approach + aside_m * np.array([-approach[1], approach[0]])
    return (*xy, float(np.arctan2(approach[1], approach[0])))


def assert_stopped_at_face(sim, face_x: float, command: tuple[float, float]) -> None:
    """The robot, driven along +x with ``command`` at a wall whose entry face is at x = ``face_x``,
    is at the wall and not through it: for 2 s more of the same command its centre stays before the
    face, every contact above the floor lies on the face (less than 1 cm into it), it touches the
    wall, and it does not move. Its nose may be up (the belts climb a wall they push) and it may hop
    on the wall, so a step's end need not find it touching."""
    on_wall, speeds, touched = [], [], 0
    for _ in range(20):
        sim.step(*command)
        assert face_x - robot.LENGTH_M / 2 - 0.05 < sim.pose2d()[0] < face_x
        on_wall += [(float(c.pos[0]), float(c.dist)) for c in sim.data.contact[: sim.data.ncon] if c.pos[2] > 0.05]
        speeds.append(sim.robot_state()[0])
        touched += sim.touched
    assert on_wall and all(x > face_x - 0.01 and dist > -0.01 for x, dist in on_wall)
    assert abs(np.mean(speeds)) < 0.02 and touched >= 15


def sensor_frames(times, trajectory, sensor):
    """Reference (numpy, rotation matrices) for the compiled kernels: rotations (n, 3, 3) and origins
    (n, 3) of the ``velodyne`` frame in ``map`` at ``times`` (n,)."""
    r_bv, o_bv = sensor.base_from_velodyne(times)
    pose = trajectory.at(times)
    r_wb = rpy_to_matrix(pose[:, 3:])
    return r_wb @ r_bv, pose[:, :3] + np.einsum("kij,kj->ki", r_wb, o_bv)


def cli(*args, cwd=None) -> subprocess.CompletedProcess:
    """``gapperc ARGS`` through its entry point, in this process (the kill tests use real processes)."""
    from gapperc.cli import main

    out, err, here = io.StringIO(), io.StringIO(), os.getcwd()
    try:
        os.chdir(cwd or here)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main([str(a) for a in args])
    finally:
        os.chdir(here)
    return subprocess.CompletedProcess(args, rc, out.getvalue(), err.getvalue())


def refused(r: subprocess.CompletedProcess, needle: str = "") -> None:
    """Exit 2, one line on stderr, no traceback (and ``needle`` in it)."""
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert needle in lines[0], lines[0]


def digest(path: Path) -> dict:
    """Every file under ``path`` (or ``path`` itself) → sha256: what must survive a refused run."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


def packet_copy(bag: Path, out: Path, edit) -> Path:
    """A copy of a sqlite3 VelodyneScan bag (the real recording is read-only; its copy is not) with
    ``edit(k, msg)`` applied to its k-th message in time order."""
    import shutil
    import sqlite3

    from gapperc.bags import typestore

    shutil.copytree(bag, out, copy_function=shutil.copyfile)
    ts = typestore()
    con = sqlite3.connect(next(out.glob("*.db3")))
    for k, (rowid, blob) in enumerate(con.execute("select id, data from messages order by timestamp").fetchall()):
        msg = ts.deserialize_cdr(blob, "velodyne_msgs/msg/VelodyneScan")
        edit(k, msg)
        con.execute("update messages set data = ? where id = ?",
                    (bytes(ts.serialize_cdr(msg, "velodyne_msgs/msg/VelodyneScan")), rowid))
    con.commit()
    con.close()
    return out


def sqlite_drive_bag(tmp_path: Path, name: str = "b") -> Path:
    """A short drive written by gapperc's writer as a sqlite3 bag (clouds and odometry)."""
    from gapperc.bags import BagWriter
    from gapperc.bags import convert as C
    from gapperc.sensors import LidarSimulator, Trajectory
    from gapperc.world import make_world_set

    traj = Trajectory.straight((-3.0, 0.0), 0.0, 0.5, 1.0)
    scans = LidarSimulator(make_world_set("smoke")[0], seed=0).simulate(traj, 0.5)
    with BagWriter(tmp_path / name, storage="sqlite3") as bag:
        for s in scans:
            t = C.to_ns(s.stamp)
            bag.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", C.cloud_msg(bag.ts, s.points, t), t)
            bag.write("/odom", "nav_msgs/msg/Odometry", C.odom_msg(bag.ts, traj.at(np.array([s.stamp]))[0], [0.5, 0],
                                                                   t), t)
    return bag.final


def tree_bytes(folder: Path) -> dict:
    """A built dataset's arrays and manifest, file by file: what two builds of one spec must share."""
    files = sorted([*(folder / "data.zarr").rglob("*"), folder / "manifest.json"])
    return {str(p.relative_to(folder)): p.read_bytes() for p in files if p.is_file()}


def tiny_spec():
    """The spec of the shared tiny dataset (conftest's ``tiny_dataset``): 3 smoke episodes, gt and gt+noise."""
    from gapperc.dataset import DatasetSpec

    return DatasetSpec(world_set="smoke", episodes=3, grid_sources=("gt", "gt+noise"), max_steps=60, seed=5)


def spec_file(path: Path, **fields) -> Path:
    """A dataset spec TOML at ``path`` with ``fields`` in its ``[dataset]`` table."""
    import json

    path.write_text("[dataset]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in fields.items()))
    return path


def room_cloud(rng: np.random.Generator, n_floor: int, height: float = 0.85, wall_m: float = 3.0) -> np.ndarray:
    """A static scan (POINT_DTYPE, sensor frame) of a square room: ``n_floor`` returns on a floor
    ``height`` below the sensor out to 6 m, 20,000 on four walls ``wall_m`` away; rings by elevation
    as a VLP-16's, times by azimuth over a 0.1 s revolution."""
    from gapperc.sensors.scan import POINT_DTYPE

    r, a = np.sqrt(rng.uniform(0.5 ** 2, 6.0 ** 2, n_floor)), rng.uniform(0, 2 * np.pi, n_floor)
    floor = np.column_stack([r * np.cos(a), r * np.sin(a), np.full(n_floor, -height)])
    a, z = rng.uniform(0, 2 * np.pi, 20_000), rng.uniform(-height, 1.0, 20_000)
    d = wall_m / np.maximum(np.abs(np.cos(a)), np.abs(np.sin(a)))
    xyz = np.concatenate([floor, np.column_stack([d * np.cos(a), d * np.sin(a), z])])
    p = np.zeros(len(xyz), POINT_DTYPE)
    p["x"], p["y"], p["z"] = xyz.T
    el = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    p["ring"] = np.clip(np.round((el + 15) / 2), 0, 15)
    p["intensity"] = 50
    p["time"] = (np.arctan2(xyz[:, 1], xyz[:, 0]) % (2 * np.pi)) / (2 * np.pi) * 0.1
    return p


def room_bag(path: Path, n_floor: int, scans: int, seed: int = 0) -> Path:
    """``scans`` revolutions of :func:`room_cloud` at 10 Hz, written by gapperc's bag writer (mcap)."""
    from gapperc.bags import BagWriter
    from gapperc.bags import convert as C

    rng = np.random.default_rng(seed)
    with BagWriter(path) as bag:
        for i in range(scans):
            t = C.to_ns(1.0 + 0.1 * i)
            msg = C.cloud_msg(bag.ts, room_cloud(rng, n_floor), t)
            bag.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", msg, t)
    return bag.final


_HIGH_WATER = """
import atexit, runpy, sys
out = sys.argv.pop(1)

def report():
    with open("/proc/self/status") as f:
        kb = next(line for line in f if line.startswith("VmHWM")).split()[1]
    with open(out, "w") as f:
        f.write(kb)

atexit.register(report)
if sys.argv[1] == "-m":
    sys.argv = sys.argv[2:]
    runpy.run_module(sys.argv[0], run_name="__main__", alter_sys=True)
else:
    code, sys.argv = sys.argv[2], ["-c", *sys.argv[3:]]
    exec(compile(code, "<command>", "exec"), {"__name__": "__main__"})
"""


def peak_rss_mb(python_args: list[str]) -> tuple[int, float, str]:
    """Run ``python ARGS`` (``-m module ...`` or ``-c code ...``) to its end: its exit status, its
    peak resident memory (MB, ``VmHWM`` of its own image: the ``ru_maxrss`` a parent sees starts at
    the parent's size) and its stderr."""
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as d, open(Path(d) / "err", "w+b") as err:
        p = subprocess.run([sys.executable, "-c", _HIGH_WATER, str(Path(d) / "kb"), *python_args],
                           stdout=subprocess.DEVNULL, stderr=err)
        err.seek(0)
        kb = Path(d, "kb").read_text() if Path(d, "kb").exists() else "nan"
        return p.returncode, float(kb) / 1024, err.read().decode("utf-8", "replace")

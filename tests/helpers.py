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


def spec_file(path: Path, **fields) -> Path:
    """A dataset spec TOML at ``path`` with ``fields`` in its ``[dataset]`` table."""
    import json

    path.write_text("[dataset]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in fields.items()))
    return path

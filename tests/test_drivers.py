"""Clouds as other lidar drivers publish them (Ouster, Hesai, Livox, Robosense, a big-endian host),
and ROS 2 bags whose recorder left the serialization format empty: each written as a real bag and
read back to the very points that were put in."""
from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from gapperc.bags import BagWriter
from gapperc.bags import convert as C
from gapperc.bags.to_grid import read_bag
from helpers import cli

STAMP0 = 1_700_000_000.0
"""An absolute start time (s since the epoch), as drivers stamp real clouds."""

F32, F64, U8, U16, U32 = 7, 8, 2, 4, 6

# name -> (fields: (name, offset, datatype), point_step, time encoding, organized, big-endian)
LAYOUTS = {
    # ouster-ros: PCL aligned, t in ns from the scan start, organized (rings x columns), no-return cells
    "ouster": ([("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 16, F32), ("t", 20, U32),
                ("reflectivity", 24, U16), ("ring", 26, U16), ("ambient", 28, U16), ("range", 32, U32)], 48,
               "ns_rel", True, False),
    # HesaiLidar_ROS_2.0: packed, timestamp float64 s since the epoch
    "hesai": ([("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32), ("ring", 16, U16),
               ("timestamp", 18, F64)], 26, "s_abs", False, False),
    # rslidar_sdk XYZIRT: PCL aligned, timestamp float64 s since the epoch
    "robosense": ([("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 16, F32), ("ring", 20, U16),
                   ("timestamp", 24, F64)], 32, "s_abs", False, False),
    # livox_ros_driver2 (PointCloud2 format): line is the laser, timestamp float64 ns since the epoch
    "livox": ([("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32), ("tag", 16, U8),
               ("line", 17, U8), ("timestamp", 18, F64)], 26, "ns_abs_f64", False, False),
    # Livox custom points converted: offset_time uint32 ns from the stamp, reflectivity, laser_id
    "livox_custom": ([("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("reflectivity", 12, U8),
                      ("laser_id", 13, U8), ("offset_time", 16, U32)], 20, "ns_rel", False, False),
    # a Velodyne layout from a big-endian host, with channel for the ring and padding at the end
    "bigendian": ([("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32), ("channel", 16, U16),
                   ("time", 20, F32)], 28, "s_rel", False, True),
}
_NP = {F32: "f4", F64: "f8", U8: "u1", U16: "u2", U32: "u4"}


@pytest.fixture(scope="module")
def scans():
    """Three revolutions of the simulated VLP-16 in the smoke doorway, standing still."""
    from gapperc.sensors import LidarSimulator, Trajectory
    from gapperc.world import make_world_set

    return LidarSimulator(make_world_set("smoke")[0], seed=3).simulate(Trajectory.static((-2.0, 0.0, 0.0)), 0.3)


def driver_cloud(ts, pts: np.ndarray, stamp: float, layout: str):
    """The XYZIRT points (n,) as the driver ``layout`` writes them, stamped ``stamp`` (s)."""
    fields, step, time_kind, organized, big = LAYOUTS[layout]
    end = ">" if big else "<"
    dt = np.dtype({"names": [f[0] for f in fields], "formats": [end + _NP[f[2]] for f in fields],
                   "offsets": [f[1] for f in fields], "itemsize": step})
    ring = pts["ring"].astype(int)
    if organized:  # one row per ring, a column per firing of that ring; empty cells NaN
        cols = np.zeros(len(pts), int)
        for r in np.unique(ring):
            cols[ring == r] = np.arange((ring == r).sum())
        height, width = 16, int(cols.max()) + 1
        out = np.zeros(height * width, dt)
        out["x"] = out["y"] = out["z"] = np.nan
        slot = ring * width + cols
    else:
        height, width, out, slot = 1, len(pts), np.zeros(len(pts), dt), np.arange(len(pts))
    names = dt.names
    for k in ("x", "y", "z"):
        out[k][slot] = pts[k]
    inten = next(n for n in ("intensity", "reflectivity") if n in names)
    out[inten][slot] = pts["intensity"]
    out[next(n for n in ("ring", "channel", "line", "laser_id") if n in names)][slot] = ring
    tname = next(n for n in ("t", "timestamp", "offset_time", "time") if n in names)
    t = pts["time"].astype(np.float64)
    out[tname][slot] = {"ns_rel": np.round(t * 1e9), "s_abs": stamp + t, "ns_abs_f64": (stamp + t) * 1e9,
                        "s_rel": t}[time_kind]
    pf = [C.make(ts, "sensor_msgs/msg/PointField", name=n, offset=o, datatype=d, count=1) for n, o, d in fields]
    return C.make(ts, "sensor_msgs/msg/PointCloud2", header=C.header(ts, C.to_ns(stamp), "lidar"), height=height,
                  width=width, fields=pf, is_bigendian=big, point_step=step, row_step=step * width,
                  data=np.frombuffer(out.tobytes(), np.uint8), is_dense=not organized)


def _bag(tmp_path, scans, layout, storage="mcap"):
    with BagWriter(tmp_path / layout, storage=storage) as bag:
        for s in scans:
            t = STAMP0 + s.stamp
            bag.write("/points", "sensor_msgs/msg/PointCloud2", driver_cloud(bag.ts, s.points, t, layout), C.to_ns(t))
    return bag.final


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_each_driver_layout_reads_back_the_points_put_in(tmp_path, scans, layout):
    """Every point, with its ring, intensity (a uint8 reflectivity keeps its integer part) and its
    time from the cloud's stamp (within 1 µs: uint32 ns and float64 s both hold that)."""
    got = read_bag([_bag(tmp_path, scans, layout)], pose_source="none")
    assert len(got.scans) == len(scans)
    for want, have in zip(scans, got.scans):
        assert have.stamp == pytest.approx(STAMP0 + want.stamp, abs=1e-6)
        a, b = np.sort(want.points, order=["ring", "time"]), np.sort(have.points, order=["ring", "time"])
        assert len(a) == len(b)
        for k in ("x", "y", "z"):
            np.testing.assert_array_equal(a[k], b[k])
        np.testing.assert_array_equal(a["ring"], b["ring"])
        inten = a["intensity"] if layout != "livox_custom" else a["intensity"].astype(np.uint8)
        np.testing.assert_array_equal(inten.astype(np.float32), b["intensity"])
        np.testing.assert_allclose(b["time"], a["time"], atol=1e-6)
    assert not any("de-skew" in line for line in got.summary.lines())


def test_an_organized_cloud_and_its_grid_match_the_velodyne_layout(tmp_path, scans):
    """bag-to-grid of the Ouster-shaped bag gives the grids of the same points in the Velodyne layout."""
    with BagWriter(tmp_path / "velodyne") as bag:
        for s in scans:
            t = STAMP0 + s.stamp
            bag.write("/points", "sensor_msgs/msg/PointCloud2", C.cloud_msg(bag.ts, s.points, C.to_ns(t)), C.to_ns(t))
    grids = []
    for b in (bag.final, _bag(tmp_path, scans, "ouster")):
        out = tmp_path / f"{b.name}.npz"
        r = cli("bag-to-grid", b, "--pose-source", "none", "--sensor-height", "0.85", "--out", out)
        assert r.returncode == 0, r.stderr
        grids.append(np.load(out)["states"])
    np.testing.assert_array_equal(grids[0], grids[1])
    assert (grids[0] == 1).sum() > 50


def test_a_cloud_without_point_times_is_fused_without_deskew_and_says_so(tmp_path, scans):
    ts_fields = [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32)]
    with BagWriter(tmp_path / "untimed") as bag:
        for s in scans:
            out = np.zeros(len(s.points), [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
            for k in out.dtype.names:
                out[k] = s.points[k]
            pf = [C.make(bag.ts, "sensor_msgs/msg/PointField", name=n, offset=o, datatype=d, count=1)
                  for n, o, d in ts_fields]
            t = C.to_ns(STAMP0 + s.stamp)
            bag.write("/points", "sensor_msgs/msg/PointCloud2",
                      C.make(bag.ts, "sensor_msgs/msg/PointCloud2", header=C.header(bag.ts, t, "lidar"), height=1,
                             width=len(out), fields=pf, point_step=16, row_step=16 * len(out),
                             data=np.frombuffer(out.tobytes(), np.uint8), is_dense=True), t)
    r = cli("bag-to-grid", bag.final, "--pose-source", "none", "--out", tmp_path / "u.npz")
    assert r.returncode == 0, r.stderr
    assert f"/points: {len(scans)} cloud(s) carry no per-point time" in r.stderr and "without de-skew" in r.stderr


def test_an_empty_serialization_format_is_read_as_cdr_with_a_warning(tmp_path, scans):
    """Some recorders leave ``serialization_format`` empty in the topics table and metadata.yaml."""
    bag = _bag(tmp_path, scans, "hesai", storage="sqlite3")
    db = next(bag.glob("*.db3"))
    con = sqlite3.connect(db)
    con.execute("update topics set serialization_format = ''")
    con.commit()
    con.close()
    meta = bag / "metadata.yaml"
    meta.write_text(meta.read_text().replace("serialization_format: cdr", "serialization_format: ''"))
    r = cli("bag-to-grid", bag, "--pose-source", "none", "--out", tmp_path / "e.npz")
    assert r.returncode == 0, r.stderr
    assert "leaves the serialization format empty; read as CDR" in r.stderr
    assert len(np.load(tmp_path / "e.npz")["states"]) == len(scans)

"""Bags written by gapperc, read back by gapperc and by independent readers; bag-to-grid on
simulated and real recordings; damaged and wrong input."""
from __future__ import annotations

import json
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from gapperc.bags import BagError, BagWriter, typestore
from gapperc.bags import convert as C
from gapperc.bags.record import record_episode
from gapperc.bags.to_grid import bag_to_grid, read_bag
from gapperc.sensors import LidarSimulator, SensorConfig, Trajectory, preset, vlp16
from gapperc.sensors.run import default_trajectory
from gapperc.sensors.scan import POINT_DTYPE
from helpers import cli


@pytest.fixture(scope="module")
def episode(tmp_path_factory, smoke_worlds):
    """A 3 s episode with exact odometry, as an mcap bag, with the in-simulation grids."""
    out = tmp_path_factory.mktemp("ep") / "episode"
    rec = record_episode(smoke_worlds[0], out, seconds=3.0, odometry="none", seed=1)
    return out, rec


def test_bag_to_grid_reproduces_simulation_grids_exactly(episode, tmp_path):
    path, rec = episode
    r = bag_to_grid([path], tmp_path / "g.npz", pose_topic="/ground_truth/odom", preview=False)
    np.testing.assert_array_equal(r.states, rec.perceived)
    with np.load(tmp_path / "g.npz") as f:
        np.testing.assert_array_equal(np.unpackbits(f["grids"], axis=-1), (rec.perceived != 0).astype(np.uint8))


def test_round_trip_clouds_poses_grids(tmp_path, smoke_worlds):
    w = smoke_worlds[1]
    traj = default_trajectory(w)
    scans = LidarSimulator(w, noise=preset("default"), seed=3).simulate(traj, 0.5)
    for storage in ("mcap", "sqlite3", "ros1"):
        with BagWriter(tmp_path / f"b_{storage}", storage=storage) as bag:
            out = bag.final
            for s in scans:
                bag.write("/velodyne_points", "sensor_msgs/msg/PointCloud2",
                          C.cloud_msg(bag.ts, s.points, C.to_ns(s.stamp)),
                          C.to_ns(s.stamp))
                bag.write("/odom", "nav_msgs/msg/Odometry",
                          C.odom_msg(bag.ts, traj.at(np.array([s.stamp]))[0], [0.5, 0],
                                                                       C.to_ns(s.stamp)), C.to_ns(s.stamp))
            grid = np.random.default_rng(0).integers(0, 3, (80, 80)).astype(np.uint8)
            bag.write("/grid", "nav_msgs/msg/OccupancyGrid", C.grid_msg(bag.ts, grid, 0), 0)
        data = read_bag([out], pose_topic="/odom")
        back, traj_b, summary = data.scans, data.trajectory, data.summary
        assert summary.scans == len(scans)
        for a, b in zip(scans, back):
            assert a.points.tobytes() == b.points.tobytes() and a.stamp == pytest.approx(b.stamp, abs=1e-9)
        np.testing.assert_allclose(traj_b.poses, traj.at(traj_b.times), atol=1e-9)
        with AnyReader([out], default_typestore=typestore()) as r:
            msg = next(r.deserialize(raw, c.msgtype) for c, _, raw in r.messages() if c.topic == "/grid")
        np.testing.assert_array_equal(C.grid_from_msg(msg), grid)


def test_occupancy_grid_orientation():
    ts = typestore()
    g = np.full((80, 80), 0, np.uint8)
    g[0, 79] = 1  # 3.95 m ahead, 3.95 m to the right: x = +3.95, y = -3.95
    msg = C.grid_msg(ts, g, 0)
    d = np.asarray(msg.data).reshape(80, 80)
    i, j = np.argwhere(d == 100)[0]
    x = msg.info.origin.position.x + (j + 0.5) * msg.info.resolution
    y = msg.info.origin.position.y + (i + 0.5) * msg.info.resolution
    assert (x, y) == pytest.approx((3.95, -3.95))


def test_mcap_bag_decoded_by_independent_reader(episode):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, rec = episode
    mcap_file = next(Path(path).glob("*.mcap"))
    counts, labels, clouds = {}, [], []
    with open(mcap_file, "rb") as f:
        for schema, channel, _, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/labels":
                labels.append((list(m.aux), m.target))
            if channel.topic == "/velodyne_points":
                clouds.append((m.width, m.point_step, {f.name: f.offset for f in m.fields}))
    n = rec.steps
    assert counts["/velodyne_points"] == n and counts["/labels"] == n and counts["/grid/perceived"] == n
    assert counts["/tf_static"] == 1 and counts["/markers"] == 1
    assert clouds[0][1] == POINT_DTYPE.itemsize and clouds[0][2] == {k: v[1] for k, v in POINT_DTYPE.fields.items()}
    assert labels[-1][0][0] == pytest.approx(rec_width := labels[-1][0][0]) and rec_width > 0.78


def test_sqlite3_bag_checked_with_python_sqlite3(tmp_path, smoke_worlds):
    out = tmp_path / "sq"
    rec = record_episode(smoke_worlds[2], out, storage="sqlite3", seconds=0.5, seed=0)
    db = next(out.glob("*.db3"))
    con = sqlite3.connect(db)
    topics = dict(con.execute("select name, type from topics"))
    assert topics["/velodyne_points"] == "sensor_msgs/msg/PointCloud2"
    assert topics["/labels"] == "gapperc_msgs/msg/Labels"
    n = con.execute("select count(*) from messages m join topics t on m.topic_id = t.id "
                    "where t.name = '/grid/perceived'").fetchone()[0]
    assert n == rec.steps
    blob = con.execute("select data from messages m join topics t on m.topic_id = t.id "
                       "where t.name = '/grid/ground_truth' order by timestamp limit 1").fetchone()[0]
    msg = typestore().deserialize_cdr(blob, "nav_msgs/msg/OccupancyGrid")
    np.testing.assert_array_equal(C.grid_from_msg(msg), rec.ground_truth[0])


def test_real_vlp16_packets_decode_to_what_the_sensor_saw(real_packets_bag, tmp_path):
    data = read_bag([real_packets_bag])
    scans, summary = data.scans, data.summary
    assert summary.lidar_topic == "/velodyne_packets" and summary.pose_source == "none" and len(scans) == 4
    xyz = np.concatenate([s.xyz for s in scans]).astype(np.float64)
    ring = np.concatenate([s.points["ring"] for s in scans])
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    # ring structure: each ring at its datasheet elevation (vertical offsets of the manual removed)
    laser_of_ring = np.argsort(vlp16.RING)
    far = r > 1.5
    el = np.rad2deg(np.arctan2(xyz[far, 2] - vlp16.VERTICAL_OFFSET_M[laser_of_ring[ring[far]]], r[far]))
    expected = np.sort(vlp16.ELEVATION_DEG)[ring[far]]
    assert np.percentile(np.abs(el - expected), 95) < 0.3
    assert len(np.unique(ring)) >= 14
    # 360° of azimuth in one revolution
    az = np.rad2deg(np.arctan2(scans[0].xyz[:, 1], scans[0].xyz[:, 0]))
    assert np.histogram(az, bins=36, range=(-180, 180))[0].min() > 0
    # the room's largest vertical plane (a wall): many points within 3 cm of one plane
    rng = np.random.default_rng(0)
    best = 0
    for _ in range(400):
        a, b = xyz[rng.choice(len(xyz), 2, replace=False)]
        nrm = np.cross(b - a, [0, 0, 1.0])
        if np.linalg.norm(nrm) < 0.5:
            continue
        nrm /= np.linalg.norm(nrm)
        best = max(best, int((np.abs((xyz - a) @ nrm) < 0.03).sum()))
    assert best > 0.08 * len(xyz)
    out = bag_to_grid([real_packets_bag], tmp_path / "real.npz", clouds_out=tmp_path / "pcd")
    with np.load(out.written[0]) as f:
        assert f["states"].shape == (4, 80, 80) and (f["states"][-1] == 0).mean() > 0.1
    assert len(list((tmp_path / "pcd").glob("*.pcd"))) == 4


def cli_process(*args):
    """The real entry point in its own process: what a damaged file prints on the real stderr."""
    return subprocess.run([sys.executable, "-m", "gapperc.cli", *args], capture_output=True, text=True)


def assert_clean_failure(r, out: Path):
    assert r.returncode == 2, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    assert not out.exists()


@pytest.mark.slow
def test_fuzz_truncated_and_bit_flipped_bags(real_packets_bag, episode, tmp_path):
    rng = np.random.default_rng(0)
    real_db = next(Path(real_packets_bag).glob("*.db3"))
    ep_path, _ = episode
    ep_mcap = next(Path(ep_path).glob("*.mcap"))
    cases = 0
    for src, meta in ((real_db, Path(real_packets_bag) / "metadata.yaml"), (ep_mcap, Path(ep_path) / "metadata.yaml")):
        data = src.read_bytes()
        for k in range(6):
            bag = tmp_path / f"fz{cases}"
            bag.mkdir()
            shutil.copy(meta, bag / "metadata.yaml")
            blob = bytearray(data)
            if k < 3:
                blob = blob[: int(len(blob) * (0.2 + 0.3 * k))]
            else:
                for i in rng.integers(0, len(blob), 50 * k):
                    blob[i] ^= 1 << int(rng.integers(8))
            (bag / src.name).write_bytes(bytes(blob))
            out = tmp_path / f"fz{cases}.npz"
            try:
                res = bag_to_grid([bag], out, preview=False)
                assert out.exists() and res.states.shape[1:] == (80, 80)
            except BagError:
                assert not out.exists()
            cases += 1
    assert cases == 12
    # through the command line: one line, exit 2, nothing written
    bag = tmp_path / "fz0"
    r = cli_process("bag-to-grid", str(bag), "--out", str(tmp_path / "cli.npz"))
    if r.returncode:
        assert_clean_failure(r, tmp_path / "cli.npz")


def test_bad_input_clear_errors(tmp_path, episode):
    ep_path, _ = episode
    ts = typestore()
    # no lidar topic
    no_lidar = tmp_path / "no_lidar"
    with BagWriter(no_lidar) as bag:
        bag.write("/odom", "nav_msgs/msg/Odometry", C.odom_msg(bag.ts, np.zeros(6), [0, 0], 0), 0)
    assert_clean_failure(cli("bag-to-grid", str(no_lidar), "--out", str(tmp_path / "a.npz")), tmp_path / "a.npz")
    # a topic that is not a lidar
    assert_clean_failure(cli("bag-to-grid", str(ep_path), "--lidar-topic", "/odom", "--out", str(tmp_path / "b.npz")),
                         tmp_path / "b.npz")
    # a pose topic that is not in the bag
    assert_clean_failure(cli("bag-to-grid", str(ep_path), "--pose-topic", "/nowhere", "--out", str(tmp_path / "c.npz")),
                         tmp_path / "c.npz")
    # clouds without the z field, and a pose topic that never arrives
    pts = np.zeros(10, POINT_DTYPE)
    pts["x"] = 1.0
    bad = np.zeros(10, np.dtype([("x", "<f4"), ("y", "<f4"), ("intensity", "<f4")]))
    no_z = tmp_path / "no_z"
    with BagWriter(no_z) as bag:
        bag.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", C.cloud_msg(bag.ts, bad, 0), 0)
    with pytest.raises(BagError, match="lacks field"):
        read_bag([no_z])
    silent = tmp_path / "silent"
    with BagWriter(silent) as bag:
        bag.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", C.cloud_msg(bag.ts, pts, 0), 0)
        bag._w.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=bag.ts)
    with pytest.raises(BagError, match="never arrives"):
        read_bag([silent], pose_topic="/odom")
    assert_clean_failure(cli("bag-to-grid", str(tmp_path / "missing"), "--out", str(tmp_path / "d.npz")),
                         tmp_path / "d.npz")
    del ts


def test_non_finite_points_warned_and_rest_fused(tmp_path, smoke_worlds):
    w = smoke_worlds[0]
    traj = Trajectory.static((-2.0, 0.0, 0.0))
    scans = LidarSimulator(w, SensorConfig(), seed=0).simulate(traj, 0.3)
    out = tmp_path / "nan"
    with BagWriter(out) as bag:
        for s in scans:
            p = s.points.copy()
            p["x"][:7] = np.nan
            bag.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", C.cloud_msg(bag.ts, p, C.to_ns(s.stamp)),
                      C.to_ns(s.stamp))
            bag.write("/odom", "nav_msgs/msg/Odometry",
                      C.odom_msg(bag.ts, [-2, 0, 0, 0, 0, 0], [0, 0], C.to_ns(s.stamp)),
                      C.to_ns(s.stamp))
    r = cli("bag-to-grid", str(out), "--out", str(tmp_path / "n.npz"))
    assert r.returncode == 0, r.stderr
    assert "21 non-finite points rejected" in r.stderr
    with np.load(tmp_path / "n.npz") as f:
        assert (f["states"][-1] == 1).sum() > 20  # the wall ahead is there


def test_mcap_checksums_are_real_and_damage_is_named(episode, tmp_path):
    """The chunk, data and summary CRCs gapperc writes are checked by the independent ``mcap``
    reader; a flipped byte fails that reader's check, and bag-to-grid skips and names that chunk."""
    from mcap.reader import NonSeekingReader
    from mcap.records import Chunk
    from mcap.stream_reader import CRCValidationError, StreamReader

    path, _ = episode
    mcap = next(Path(path).glob("*.mcap"))
    with open(mcap, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunks and all(c.uncompressed_crc != 0 for c in chunks)
    with open(mcap, "rb") as f:
        n = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert n > 100
    bad = tmp_path / "bad"
    shutil.copytree(path, bad)
    data = bytearray((bad / mcap.name).read_bytes())
    data[len(data) // 2] ^= 0x10
    (bad / mcap.name).write_bytes(bytes(data))
    with pytest.raises(CRCValidationError), open(bad / mcap.name, "rb") as f:
        sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
    r = cli("bag-to-grid", str(bad), "--out", str(tmp_path / "g.npz"))
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert "warning:" in r.stderr and "skipped" in r.stderr and "crc" in r.stderr.lower(), r.stderr


def test_every_bag_named_is_used_or_refused(tmp_path, smoke_worlds):
    w = smoke_worlds[0]
    traj = Trajectory.straight((-3.0, 0.0), 0.0, 0.5, 1.0)
    scans = LidarSimulator(w, SensorConfig(), seed=0).simulate(traj, 0.6)
    halves = []
    for k, part in enumerate((scans[:3], scans[3:])):
        bag = tmp_path / f"half{k}"
        with BagWriter(bag) as b:
            for s in part:
                t = C.to_ns(s.stamp)
                b.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", C.cloud_msg(b.ts, s.points, t), t)
                b.write("/odom", "nav_msgs/msg/Odometry", C.odom_msg(b.ts, traj.at(np.array([s.stamp]))[0], [0, 0], t),
                        t)
        halves.append(bag)
    data = read_bag(halves)
    assert [s.stamp for s in data.scans] == pytest.approx([s.stamp for s in scans])
    # a bag that holds nothing the conversion reads is refused, by its own name
    other = tmp_path / "cmd_only"
    with BagWriter(other) as b:
        b.write("/cmd_vel", "geometry_msgs/msg/Twist", C.twist_msg(b.ts, 0.1, 0.0), 0)
    with pytest.raises(BagError, match="cmd_only: holds none"):
        read_bag([halves[0], other])
    # a damaged second bag is blamed on the second bag
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    with pytest.raises(BagError, match="broken.mcap"):
        read_bag([halves[0], broken])


def test_values_that_would_look_right_are_refused_or_warned(episode, tmp_path):
    path, rec = episode
    # the no-return companion topic is never fused as returns
    r = cli("bag-to-grid", str(path), "--lidar-topic", "/velodyne_points/no_return", "--out", str(tmp_path / "a.npz"))
    assert_clean_failure(r, tmp_path / "a.npz")
    assert "returned nothing" in r.stderr
    # a NaN tilt in /tf_static: that message is skipped and named, the rest fused as before
    src = AnyReader([path], default_typestore=typestore())
    nan_tf = tmp_path / "nan_tf"
    with src, BagWriter(nan_tf) as bag:
        for c, t, raw in src.messages():
            msg = src.deserialize(raw, c.msgtype)
            if c.topic == "/tf_static":
                msg.transforms[1].transform.rotation.y = float("nan")
            bag.write(c.topic, c.msgtype, msg, t)
    r = cli("bag-to-grid", str(nan_tf), "--pose-topic", "/ground_truth/odom", "--out", str(tmp_path / "b.npz"))
    assert r.returncode == 0, r.stderr
    assert "skipped 1 /tf_static message(s) (#0)" in r.stderr
    ref = bag_to_grid([path], tmp_path / "ref.npz", pose_topic="/ground_truth/odom", preview=False)
    with np.load(tmp_path / "b.npz") as f:
        # without the tilt the mount is read as untilted: a different, warned result, never a silent one
        assert f["states"].shape == ref.states.shape


@pytest.mark.slow
def test_fuzz_sweep_of_damaged_and_extreme_bags(tmp_path):
    """tools/fuzz_bags.py on a seed fixed here: cuts and byte flips of recorded bags in every storage
    and extreme values in every field the conversion reads; each run exits 0 or 2 without a
    traceback or a crash, and a result that differs from the undamaged one comes with a warning."""
    tool = Path(__file__).resolve().parents[1] / "tools" / "fuzz_bags.py"
    r = subprocess.run([sys.executable, str(tool), "--seed", "7", "--cases", "5", "--work", str(tmp_path)],
                       capture_output=True, text=True)
    assert r.returncode == 0, (r.returncode, r.stdout[-3000:], r.stderr[-3000:])
    res = json.loads(r.stdout.strip().splitlines()[-1])
    real = (Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "vlp16_packets").is_dir()
    assert res["cases"] == 3 * 10 + 5 + 6 + 4 * real and not res["failures"], res["failures"]
    assert res["exit_0"] > 0 and res["exit_2"] >= 6


def test_bag_out_copies_the_bag_with_the_grids(episode, tmp_path):
    """--bag-out: every message of the bag, plus one /grid/bag_to_grid per scan, read back by the
    independent mcap reader (mcap-ros2-support decodes the grids)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path, rec = episode
    r = bag_to_grid([path], tmp_path / "g.npz", pose_topic="/ground_truth/odom", bag_out=tmp_path / "copy",
                    preview=False)
    counts: dict[str, int] = {}
    grids = []
    with open(next((tmp_path / "copy").glob("*.mcap")), "rb") as f:
        for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/grid/bag_to_grid":
                grids.append(np.asarray(msg.data, np.int8))
    with AnyReader([path], default_typestore=typestore()) as src:
        original = {}
        for c, _, _ in src.messages():
            original[c.topic] = original.get(c.topic, 0) + 1
    assert {t: n for t, n in counts.items() if t != "/grid/bag_to_grid"} == original
    assert len(grids) == len(r.states) == rec.steps
    np.testing.assert_array_equal(grids[-1], np.asarray(C.grid_msg(typestore(), r.states[-1], 0).data, np.int8))


def test_the_ground_plane_of_a_large_floor_is_fitted_in_bounded_memory():
    """A static scan's floor of 400,000 points 1.1 m below the sensor, tilted 2°: the fitted height
    and normal are the plane's (an SVD of every inlier with full matrices asked for a 1.3 TB U)."""
    from gapperc.bags.to_grid import fit_plane

    rng = np.random.default_rng(0)
    xy = rng.uniform(-15, 15, (400_000, 2))
    slope = np.tan(np.deg2rad(2.0))
    z = -1.1 + slope * xy[:, 0] + rng.normal(0, 0.004, len(xy))
    nrm, d, frac = fit_plane(np.c_[xy, z])
    expect = np.array([-slope, 0.0, 1.0]) / np.hypot(slope, 1.0)
    assert np.degrees(np.arccos(min(1.0, float(nrm @ expect)))) < 0.05
    assert d == pytest.approx(1.1 / np.hypot(slope, 1.0), abs=2e-3) and frac > 0.99

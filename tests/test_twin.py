"""The simulator held against recordings: the sensor table against velodyne-decoder's own
calibrations, the model detected from packets and clouds, the twin of a simulated room against the
room, the noise fit against noise put in on purpose, and the real recording end to end."""
from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import trimesh

from gapperc.bags import BagWriter, typestore
from gapperc.bags import convert as C
from gapperc.sensors import LidarSimulator, NoiseConfig
from gapperc.sensors.models import MODELS, TABLES, detect_from_packet
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.trajectory import Trajectory
from gapperc.world.io import load_world
from helpers import cli, packet_copy

SENSOR = SensorConfig(tilt_deg=0.0, gimbal_rev_s=0.0, mount_xyz=(0.0, 0.0, 0.8))


def _decoder_table(model) -> dict:
    """The installed velodyne-decoder's own table of ``model``: the calibration it decodes with by
    default, or (the HDL-64E, calibrated per unit) the bundled file gapperc took its angles from."""
    import velodyne_decoder as vd
    import yaml

    if model.factory_id is None:
        text = (Path(vd.__file__).parent / "calibrations" / TABLES[model.name]["calibration_file"]).read_text()
    else:
        text = vd.Calibration.default_calibs[getattr(vd.Model, model.decoder_model)].to_string()
    lasers = sorted(yaml.safe_load(text)["lasers"], key=lambda laser: laser["laser_id"])
    return {"elevation": np.degrees([la["vert_correction"] for la in lasers]),
            "azimuth": np.degrees([la.get("rot_correction", 0.0) for la in lasers]),
            "offset": np.array([la.get("vert_offset_correction", 0.0) for la in lasers])}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_sensor_table_matches_velodyne_decoders_calibrations(name):
    """Angles within 0.01° (the manuals' tables round to it) and laser origins within 0.1 mm of the
    decoder's (the HDL-64E's origins are per-unit corrections, not modelled); every laser fires once
    a cycle, inside it."""
    m = MODELS[name]
    ref = _decoder_table(m)
    assert len(ref["elevation"]) == m.lasers
    np.testing.assert_allclose(m.elevation_deg, ref["elevation"], atol=0.01)
    np.testing.assert_allclose(m.azimuth_offset_deg, ref["azimuth"], atol=0.01)
    if m.factory_id is not None:
        np.testing.assert_allclose(m.vertical_offset_m, ref["offset"], atol=1e-4)
    t, laser = m.firing_times(0.0, m.cycle_s * 3)
    assert np.bincount(laser).tolist() == [3] * m.lasers
    np.testing.assert_array_equal(np.floor(t / m.cycle_s + 1e-9), np.repeat(np.arange(3), m.lasers))
    assert 0 <= m.firing_offset_s.min() and m.firing_offset_s.max() < m.cycle_s


def _retag(bag: Path, out: Path, product: int) -> Path:
    """A copy of the real bag whose packets name another product in their factory byte."""
    def edit(k, msg):
        for p in msg.packets:
            p.data = p.data.copy()
            p.data[1205] = product

    return packet_copy(bag, out, edit)


def test_the_model_is_read_from_the_packets_and_an_unknown_one_refused(real_packets_bag, tmp_path):
    ts = typestore()
    con = sqlite3.connect(next(Path(real_packets_bag).glob("*.db3")))
    blob = con.execute("select data from messages limit 1").fetchone()[0]
    packet = bytes(ts.deserialize_cdr(blob, "velodyne_msgs/msg/VelodyneScan").packets[0].data)
    assert (detect_from_packet(packet)[0].name, detect_from_packet(packet)[1]) == ("VLP-16", "dual")
    r = cli("bag-to-grid", real_packets_bag, "--out", tmp_path / "g16.npz")
    assert r.returncode == 0 and "VLP-16" in r.stdout, r.stderr
    # the same blocks tagged as a VLP-32C decode as one: 32 lasers, rings past 15
    bag32 = _retag(Path(real_packets_bag), tmp_path / "as32", 0x28)
    r = cli("bag-to-grid", bag32, "--out", tmp_path / "g32.npz", "--clouds-out", tmp_path / "pcd32")
    assert r.returncode == 0 and "VLP-32C" in r.stdout, r.stderr
    from gapperc.bags.to_grid import read_bag

    data = read_bag([bag32])
    assert data.sensor.model == "VLP-32C" and max(int(s.points["ring"].max()) for s in data.scans) > 15
    # a Velarray (0x31) is not in the table: one line, exit 2, nothing written
    bad = _retag(Path(real_packets_bag), tmp_path / "velarray", 0x31)
    for cmd in (("bag-to-grid", bad, "--out", tmp_path / "gx.npz"), ("twin", bad, "--out", tmp_path / "tx")):
        r = cli(*cmd)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert "unknown lidar model" in r.stderr and "0x31" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "gx.npz").exists() and not (tmp_path / "tx").exists()


def _room(tmp_path) -> Path:
    """A closed 8 x 6 x 3 m room with a pillar, floor at z = 0, as a world without a doorway."""
    room = trimesh.creation.box(extents=(8.0, 6.0, 3.0))
    room.apply_translation((1.0, 0.5, 1.5))
    pillar = trimesh.creation.box(extents=(0.4, 0.4, 3.0))
    pillar.apply_translation((2.0, 1.5, 1.5))
    mesh = trimesh.util.concatenate([room, pillar])
    folder = tmp_path / "room"
    folder.mkdir()
    (folder / "room.ply").write_bytes(mesh.export(file_type="ply"))
    (folder / "room.json").write_text(json.dumps({"mesh": "room.ply", "gap": None}))
    return folder / "room.json"


def _recording(world_path: Path, out: Path, noise: NoiseConfig, *, revolutions=4, shift_m=0.0, rings=None) -> Path:
    """A static VLP-16 in the room, written as PointCloud2 revolutions without poses."""
    world = load_world(world_path)
    scans = LidarSimulator(world, SENSOR, noise, seed=5, self_occlusion=False).simulate(
        Trajectory.static((0.0, 0.0, 0.0)), revolutions * SENSOR.revolution_s)
    with BagWriter(out) as bag:
        for k, s in enumerate(scans):
            pts = s.points.copy()
            if k == len(scans) - 1:
                pts["x"] += shift_m
            if rings is not None:
                pts["ring"] = pts["ring"] % rings + (rings - 1) * (np.arange(len(pts)) % 2 == 0)
            t_ns = C.to_ns(1.0 + s.stamp)
            bag.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", C.cloud_msg(bag.ts, pts, t_ns), t_ns)
    return out


def test_twin_of_a_simulated_static_scan_reproduces_the_room(tmp_path):
    world_path = _room(tmp_path)
    bag = _recording(world_path, tmp_path / "rec", NoiseConfig())
    r = cli("twin", bag, "--out", tmp_path / "tw")
    assert r.returncode == 0, r.stderr
    twin = load_world(tmp_path / "tw" / "twin.json")
    assert twin.meta.params["twin"]["lidar_model"] == "VLP-16" and twin.meta.door_type == "none"
    truth = load_world(world_path).mesh
    pts, _ = trimesh.sample.sample_surface(twin.mesh, 20000, seed=0)
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(truth.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(truth.faces, np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert np.median(d) < 0.01 and np.percentile(d, 95) < 0.03, np.percentile(d, [50, 95, 99])
    # the twin is a world like any other: the raycaster runs in it
    r = cli("raycast-world", tmp_path / "tw" / "twin.json", "--out", tmp_path / "rc.npz", "--duration", "0.2")
    assert r.returncode == 0, r.stderr


@pytest.mark.slow
def test_the_fit_recovers_the_noise_of_a_synthetic_recording(tmp_path):
    from gapperc.evaluate.sim_to_real import real_comparison

    bag = _recording(_room(tmp_path), tmp_path / "rec", NoiseConfig(range_sigma=0.02, drop_rate=0.1))
    section, doc, _ = real_comparison([bag])
    fitted = doc["noise"]
    assert fitted["range_sigma"] == pytest.approx(0.02, rel=0.1)
    assert fitted["drop_rate"] == pytest.approx(0.1, abs=0.03)
    assert section["return_rate_error_pts"]["after"] < section["return_rate_error_pts"]["before"]
    assert section["range_sigma_sim_m"]["after"] == pytest.approx(section["range_sigma_real_m"]["after"], rel=0.2)
    assert all(section["goals"].values()), section["goals"]


@pytest.mark.parametrize("case, why", [("few", "too few"), ("moving", "moves"), ("rings", "unknown lidar model")])
def test_bad_recordings_get_one_line_and_no_world(tmp_path, case, why):
    world_path = _room(tmp_path)
    if case == "few":
        bag = tmp_path / "few"
        with BagWriter(bag) as w:
            s = LidarSimulator(load_world(world_path), SENSOR, NoiseConfig(), self_occlusion=False).scan(
                Trajectory.static((0.0, 0.0, 0.0)), 0.0, 0.002)
            w.write("/velodyne_points", "sensor_msgs/msg/PointCloud2", C.cloud_msg(w.ts, s.points, 10**9), 10**9)
    else:
        bag = _recording(world_path, tmp_path / case, NoiseConfig(), revolutions=2,
                         shift_m=1.0 if case == "moving" else 0.0, rings=24 if case == "rings" else None)
    r = cli("twin", bag, "--out", tmp_path / "tw")
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert why in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "tw").exists()

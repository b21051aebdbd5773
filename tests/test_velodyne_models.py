"""Every Velodyne model velodyne-decoder decodes, end to end: simulated (``raycast-world
--sensor-model``), written as the sensor's own data packets, detected from their factory bytes,
decoded by velodyne-decoder in ``bag-to-grid`` and ``twin``: the cloud that comes back is the cloud
that was simulated, within the decoder's rounding."""
from __future__ import annotations

import numpy as np
import pytest

from gapperc.bags.to_grid import read_bag
from gapperc.sensors import load_scans_npz
from gapperc.sensors.models import MODELS, detect_from_packets
from gapperc.sensors.packets import firing_cells
from helpers import cli, refused

pytestmark = pytest.mark.slow
NAMED = {"VLP-32A": "VLP-32A"}
"""Models whose packets do not tell them from another (VLP-32A and -B share a product id)."""


@pytest.fixture(scope="module")
def world(tmp_path_factory, smoke_worlds):
    from gapperc.world import save_world_set

    folder = tmp_path_factory.mktemp("w")
    save_world_set(smoke_worlds[:1], folder / "w", info={})
    traj = folder / "still.csv"
    traj.write_text("t,x,y,yaw\n100,-2,0,0\n101,-2,0,0\n")  # a recording's stamps are never 0
    return folder / "w" / "smoke_000.json", traj


def _simulate(world, tmp_path, name, *extra):
    w, traj = world
    r = cli("raycast-world", w, "--trajectory", traj, "--duration", "0.2", "--sensor-model", name, "--noise", "none",
            "--tilt-deg", "30", "--gimbal-rev-s", "0", *extra)
    assert r.returncode == 0, r.stderr
    return r


def tolerance(model, laser, rng, rpm=600.0):
    """Per return (n,), m: half the distance unit, the 0.01° azimuth unit, and the two ways of
    placing a laser's origin (gapperc's along the sensor's z axis, the decoder's perpendicular to
    the beam) that differ by 2 |offset| sin(elevation / 2). The HDL-64E S1's decoder has no firing
    timing, so its azimuths are a column's (one cycle's turn)."""
    el = np.deg2rad(model.elevation_deg[laser])
    tol = model.distance_resolution_m / 2 + rng * np.deg2rad(0.01) + 2 * np.abs(model.vertical_offset_m[laser]) \
        * np.abs(np.sin(el / 2))
    if model.name == "HDL-64E S1":
        tol = tol + rng * np.deg2rad(model.azimuth_step_deg(rpm))
    return tol + 1e-4


@pytest.mark.parametrize("name", sorted(MODELS))
def test_simulated_packets_decode_to_the_simulated_cloud(world, tmp_path, name):
    model = MODELS[name]
    _simulate(world, tmp_path, name, "--out", tmp_path / "sim.npz")
    _simulate(world, tmp_path, name, "--format", "bag", "--packets", "--out", tmp_path / "bag")
    sim, _ = load_scans_npz(tmp_path / "sim.npz")
    args = ("--lidar-model", NAMED[name]) if name in NAMED else ()
    r = cli("bag-to-grid", tmp_path / "bag", "--out", tmp_path / "g.npz", *args)
    assert r.returncode == 0, r.stderr
    assert f"({name};" in r.stdout and "fused 2 scans" in r.stdout, r.stdout
    data = read_bag([tmp_path / "bag"], lidar_model=NAMED.get(name))
    assert data.sensor.model == name and len(data.scans) == len(sim) == 2
    first_packet = model.cycles_per_packet * model.cycle_s
    for k, (want, got) in enumerate(zip(sim, data.scans)):
        cycle, laser, rng = firing_cells(model, want)
        order = np.lexsort((laser, cycle))  # the packets' order: cycle by cycle, laser by laser
        a, b = want.points[order], got.points
        assert len(a) == len(b) > 1000
        np.testing.assert_array_equal(a["ring"], b["ring"])
        err = np.linalg.norm(np.column_stack([a[c] - b[c] for c in "xyz"]).astype(np.float64), axis=1)
        tol = tolerance(model, laser[order], rng[order])
        if name == "VLS-128" and k == 0:  # the decoder takes the spin rate from the packet before
            tol = np.where(a["time"] < first_packet, tol + rng[order] * np.deg2rad(0.2), tol)
        assert np.all(err <= tol), (name, float(err.max()), float((err / tol).max()))
        dt = np.abs((want.stamp + a["time"].astype(np.float64)) - (got.stamp + b["time"].astype(np.float64)))
        # the S1's manual gives no firing times: the decoder's guess and gapperc's differ within two packets;
        # the VLS-128's first scan is timed by the decoder in float32 seconds from the epoch of the stream
        dt_tol = 2 * first_packet if name == "HDL-64E S1" else \
            1e-6 + 2 * float(np.spacing(np.float32(want.stamp))) if (name == "VLS-128" and k == 0) else 1e-6
        assert dt.max() <= dt_tol, dt.max()
    r = cli("twin", tmp_path / "bag", "--out", tmp_path / "twin", *args)
    assert r.returncode == 0 and f'"lidar_model": "{name}"' in r.stdout, r.stderr


def test_packets_name_their_model_and_an_unknown_byte_is_refused(world, tmp_path):
    """The factory byte names the model; an HDL-64E is told by its upper and lower blocks and its
    status stream; a byte no model has gets one line naming it and the models gapperc knows."""
    from gapperc.sensors import SensorConfig, Trajectory, preset
    from gapperc.sensors.packets import revolution_packets
    from gapperc.sensors.run import raycast_world
    from gapperc.world import load_world

    w = load_world(world[0])
    for name, m in MODELS.items():
        sensor = SensorConfig(model=name, gimbal_rev_s=0.0)
        scan = raycast_world(w, Trajectory.static((-2.0, 0.0, 0.0)), duration=0.1, sensor=sensor,
                             noise=preset("none")).scans[0]
        packets, stamps = revolution_packets(m, scan, sensor)
        assert packets.shape[1] == 1206 and np.all(np.diff(stamps) > 0)
        assert detect_from_packets(packets, NAMED.get(name))[0] is m, name
        if m.factory_id is not None:
            assert set(packets[:, 1205]) == {m.factory_id}
    packets[:, 1205] = 0x31
    _simulate(world, tmp_path, "VLP-16", "--format", "bag", "--packets", "--out", tmp_path / "bag")
    from gapperc.bags import typestore  # noqa: F401  the bag's types
    bad = tmp_path / "bad"
    from gapperc.bags import BagWriter
    from gapperc.bags import convert as C

    with BagWriter(bad) as bag:
        bag.write("/velodyne_packets", "velodyne_msgs/msg/VelodyneScan",
                  C.velodyne_scan_msg(bag.ts, packets, stamps + 100), C.to_ns(100 + stamps[-1]))
    r = cli("bag-to-grid", bad, "--out", tmp_path / "g.npz")
    refused(r, "product id 0x31 (Velarray)")
    assert all(n in r.stderr for n in MODELS)

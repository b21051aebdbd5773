"""``gapperc noise-report``: its numbers recompute from its own episodes with the metrics module's
scores, its sources share the reference's poses, and the page renders in headless Chromium."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gapperc.grid import FREE, OCCUPIED, UNKNOWN
from gapperc.perception.metrics import scores
from helpers import cli, refused
from test_evaluate import screenshot

pytestmark = pytest.mark.slow


OFFLINE, POLICY = "policies/selector_calibrated.pt", "policies/archive/gap_policy_lidar.pt"
MODELS = ("--models", OFFLINE, "--models", POLICY)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    from conftest import REAL_DATA

    out = tmp_path_factory.mktemp("nr") / "report"
    real = REAL_DATA / "vlp16_packets"
    r = cli("noise-report", "--worlds", "smoke", "--episodes", "2", "--max-steps", "25", "--out", out,
            "--workers", "2", *(("--real", real) if real.is_dir() else ()), *MODELS)
    assert r.returncode == 0, r.stderr
    return out


def test_numbers_recompute_from_the_reports_own_episodes(report):
    rep = json.loads((report / "report.json").read_text())
    with np.load(report / "episodes.npz") as ep:
        names, states, gt = list(ep["names"]), ep["states"], ep["gt"]
    assert set(names) == set(rep["sources"]) and rep["meta"]["steps"] == len(gt) == 50
    assert rep["meta"]["condition"]["presets"]["physics"] == "nominal"
    lidar = states[names.index("lidar")] != FREE
    for name, s in zip(names, states):
        r = rep["sources"][name]
        known = s != UNKNOWN
        occ = scores((s == OCCUPIED) & known, (gt == 1) & known)
        free = scores((s == FREE) & known, (gt == 0) & known)
        assert r["occupied_iou"] == pytest.approx(occ.iou) and r["free_iou"] == pytest.approx(free.iou)
        assert r["occupied_precision"] == pytest.approx(occ.precision)
        assert r["unknown_fraction"] == pytest.approx((s == UNKNOWN).mean())
        assert r["disagreement_vs_lidar"] == pytest.approx(((s != FREE) != lidar).mean())
        near = np.hypot(*np.meshgrid((39.5 - np.arange(80)) * 0.1, (39.5 - np.arange(80)) * 0.1, indexing="ij")) < 1
        band = scores((s == FREE) & known & near, (gt == 0) & known & near)
        assert r["by_band"]["0-1 m"]["free_iou"] == pytest.approx(band.iou)
    g = rep["sources"]["gt"]
    assert g["occupied_iou"] == 1.0 and g["disagreement_vs_gt"] == 0.0 and g["unknown_fraction"] == 0.0
    # ground truth reads every gap at its width, within the one cell the grid rule takes
    assert g["gap"]["all"]["width_error_m"] < 0.1
    assert rep["goal"]["gt_vs_lidar"] == pytest.approx(g["disagreement_vs_lidar"])
    assert "lidar (real-vlp16)" in rep["sources"]


def test_the_real_recording_runs_end_to_end(report, real_packets_bag):
    """The real panel's figures against an independent chamfer (open3d's) of the decoded clouds, its
    twin a loadable world, its fitted preset the NoiseConfig the report says, the goals met."""
    import open3d as o3d

    from gapperc.bags.to_grid import read_bag
    from gapperc.sensors.noise import load_fitted_preset
    from gapperc.world.io import load_world

    real = json.loads((report / "report.json").read_text())["real"]
    assert real["lidar_model"] == "VLP-16" and real["return_mode"] == "dual" and real["static"]
    assert real["preset_name"] == "real-vlp16"
    clouds = [o3d.geometry.PointCloud(o3d.utility.Vector3dVector(s.xyz.astype(np.float64)))
              for s in read_bag([real["bag_path"]]).scans]
    rr = np.mean([(np.mean(a.compute_point_cloud_distance(b)) + np.mean(b.compute_point_cloud_distance(a))) / 2
                  for a, b in zip(clouds[:-1], clouds[1:])])
    assert real["chamfer_real_real_m"]["after"] == pytest.approx(rr, rel=1e-3)
    for k in ("return_rate_error_pts", "range_sigma_real_m", "range_sigma_sim_m", "chamfer_sim_real_m"):
        assert set(real[k]) == {"before", "after"} and all(np.isfinite(v) for v in real[k].values()), k
    assert all(real["goals"].values()), real["goals"]
    twin = load_world(report / "twin" / "twin.json")
    assert len(twin.mesh.faces) == real["twin_faces"]
    fitted = load_fitted_preset(report / "real-vlp16.json")
    assert fitted.range_sigma == pytest.approx(real["fitted"]["noise"]["range_sigma"])


def test_the_ablation_recomputes_and_the_blind_zone_is_the_unknown_ring(report):
    """Every ablation source's figures from its own states; a setup two names share was rolled once
    (the same grids); switching the body off empties the unknown ring around the robot."""
    from gapperc.evaluate.noise_report import FACTORS, SETTINGS

    rep = json.loads((report / "report.json").read_text())
    ab = rep["ablation"]
    with np.load(report / "episodes.npz") as ep:
        names, states, gt = list(ep["ablation_names"]), ep["ablation_states"], ep["gt"]
        lidar = ep["states"][list(ep["names"]).index("lidar")]
        clean = ep["states"][list(ep["names"]).index("lidar (no noise)")]
    expected = {"all on", "all off", *(f"{f} {w}" for f in FACTORS for w in ("off", "alone")), *SETTINGS}
    assert set(names) == set(ab["figures"]) == expected
    for name, s in zip(names, states):
        f = ab["figures"][name]
        known = s != UNKNOWN
        assert f["occupied_iou"] == pytest.approx(scores((s == OCCUPIED) & known, (gt == 1) & known).iou)
        assert f["disagreement_vs_gt"] == pytest.approx(((s != FREE) != (gt == 1)).mean())
        assert f["unknown_fraction"] == pytest.approx((s == UNKNOWN).mean())
    # the reference lidar is "all on"; the clean lidar with its body is the blind zone alone
    np.testing.assert_array_equal(states[names.index("all on")], lidar)
    np.testing.assert_array_equal(states[names.index("body blind zone alone")], clean)
    near = np.hypot(*np.meshgrid((39.5 - np.arange(80)) * 0.1, (39.5 - np.arange(80)) * 0.1, indexing="ij")) < 1.5
    ring = {n: (states[names.index(n)][:, near] == UNKNOWN).mean() for n in ("all on", "body blind zone off")}
    assert ring["all on"] > 0.3 and ring["body blind zone off"] < ring["all on"] / 3, ring
    cost = ab["costs"]["body blind zone"]["removed"]
    fig = ab["figures"]
    assert cost["disagreement_vs_gt"] == pytest.approx(fig["all on"]["disagreement_vs_gt"]
                                                       - fig["body blind zone off"]["disagreement_vs_gt"])
    assert cost["disagreement_vs_gt"] > 0


def test_the_model_table_matches_a_dataset_and_evaluate_policy(report, tmp_path):
    """The offline model's cells equal its scores on a dataset built from the report's spec (zarr,
    another code path); the policy's cells equal ``evaluate-policy``'s."""
    from gapperc.dataset.torch_dataset import GapDataset
    from gapperc.evaluate.noise_report import POLICY_SEED
    from gapperc.learn.offline import evaluate, load_checkpoint

    models = json.loads((report / "report.json").read_text())["models"]
    assert set(models) == {OFFLINE, POLICY}
    assert models[OFFLINE]["trained_on"] == "gt+noise" and models[POLICY]["trained_on"] == "lidar"
    spec = tmp_path / "spec.toml"
    spec.write_text('[dataset]\nworld_set = "smoke"\nepisodes = 2\ngrid_sources = ["gt", "lidar"]\n'
                    'three_state = true\nodometry = "default"\nmax_steps = 25\nseed = 3\n')
    assert cli("build-dataset", spec, "--out", tmp_path / "ds").returncode == 0
    model = load_checkpoint(OFFLINE)
    for source in ("gt", "lidar"):
        want = evaluate(model, GapDataset(tmp_path / "ds", source))
        got = models[OFFLINE]["test"][source]
        for k in ("tau_accuracy", "width_error_cm", "marker_angle_error_deg"):
            assert got[k] == pytest.approx(want[k], rel=1e-5), (source, k)
    r = cli("evaluate-policy", POLICY, "--worlds", "smoke", "--episodes", "2", "--grid-source", "lidar",
            "--seed", str(POLICY_SEED))
    assert r.returncode == 0, r.stderr
    assert models[POLICY]["test"]["lidar"]["success_rate"] == json.loads(r.stdout)["success_rate"]
    assert set(models[POLICY]["test"]) == {"gt", "gt+noise (calibrated)", "lidar"}


def test_an_open_floor_without_noise_agrees_with_ground_truth():
    """Where GT and lidar agree by construction (an open floor, noise off, beams through the body,
    a whole gimbal turn fused) the per-cell disagreement is zero; the body's blind zone alone makes
    it large, so the comparison can fail."""
    import trimesh

    from gapperc.evaluate.noise_report import fidelity
    from gapperc.perception.ground_truth import ground_truth_grids
    from gapperc.sensors import NoiseConfig, OdometryNoise, SensorConfig
    from gapperc.sim.grid_source import LidarGridSource
    from gapperc.sim.physics import CONTROL_DT, RobotSim
    from gapperc.world.doorway import assemble
    from gapperc.world.world import scene_meta

    tf = np.eye(4)
    tf[2, 3] = -0.05
    floor = trimesh.creation.box(extents=(20, 20, 0.1), transform=tf)
    world = assemble("open_floor", [("floor", "floor", (20.0, 20.0, 0.1), tf, 0.5, None)], scene_meta(floor))
    sim = RobotSim(world)
    sim.reset((0.3, -0.2, 0.4), seed=0)
    turn = round(1 / SensorConfig().gimbal_rev_s / CONTROL_DT)
    gt = ground_truth_grids(world, sim.pose2d()[None])
    assert not gt.any()
    out = {}
    for body in (False, True):
        src = LidarGridSource(NoiseConfig(), OdometryNoise(), warmup=turn, self_occlusion=body)
        src.reset(world, sim, np.random.default_rng(0))
        src.observe(sim)
        out[body] = fidelity(src.states()[None], gt, np.ones((80, 80), bool))["disagreement_vs_gt"]
    assert out[False] < 1e-3 and out[True] > 0.05, out


def test_the_page_renders_with_its_heatmaps(report, tmp_path):
    img = screenshot(report / "report.html", tmp_path / "page.png", height=3000)
    # magma's dark end (disagreement near 0) and its bright end (near 1) are both on screen
    for rgb in ((0x00, 0x00, 0x04), (0xfc, 0xfd, 0xbf)):
        assert (np.abs(img.astype(int) - rgb).sum(axis=2) < 40).sum() > 200, rgb


def test_an_existing_report_is_kept(report):
    before = (report / "report.json").read_bytes()
    refused(cli("noise-report", "--worlds", "smoke", "--episodes", "1", "--out", report), "--overwrite")
    refused(cli("noise-report", "--worlds", "nowhere", "--out", report.parent / "x"), "nowhere")
    assert (report / "report.json").read_bytes() == before and not (report.parent / "x").exists()

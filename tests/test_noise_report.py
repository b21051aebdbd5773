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


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    from conftest import REAL_DATA

    out = tmp_path_factory.mktemp("nr") / "report"
    real = REAL_DATA / "vlp16_packets"
    r = cli("noise-report", "--worlds", "smoke", "--episodes", "2", "--max-steps", "25", "--out", out,
            "--workers", "2", *(("--real", real) if real.is_dir() else ()))
    assert r.returncode == 0, r.stderr
    return out


def test_numbers_recompute_from_the_reports_own_episodes(report):
    rep = json.loads((report / "report.json").read_text())
    with np.load(report / "episodes.npz") as ep:
        names, states, gt = list(ep["names"]), ep["states"], ep["gt"]
    assert set(names) == set(rep["sources"]) and rep["meta"]["steps"] == len(gt) == 50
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

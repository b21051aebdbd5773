"""build-dataset: labels against the worlds' geometry, determinism, resuming, training, bad input."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from gapperc.dataset import DatasetSpec, build_dataset
from gapperc.dataset.torch_dataset import GapDataset
from gapperc.errors import ConfigError
from gapperc.perception import ground_truth_grids
from gapperc.world import make_world_set
from helpers import cli, tiny_spec, tree_bytes

SPEC = tiny_spec()


@pytest.fixture(scope="module")
def built(tiny_dataset):
    return tiny_dataset


def test_labels_equal_world_geometry(built):
    ds = GapDataset(built)
    a = ds.arrays()
    import zarr

    root = zarr.open_group(built / "data.zarr", mode="r")
    pose, target = np.asarray(root["pose"]), np.asarray(root["target"])
    worlds = make_world_set("smoke")
    for i in range(0, len(pose), 7):
        w = worlds[a["world"][i]]
        m = np.asarray(w.meta.markers)
        x, y, yaw = pose[i].astype(np.float64)
        for k, marker in ((1, m[1]), (3, m[2])):
            dx, dy = marker[0] - x, marker[1] - y
            assert a["aux"][i, k] == pytest.approx(np.hypot(dx, dy), abs=1e-4)
            ang = np.arctan2(dy, dx) - yaw
            assert a["aux"][i, k + 1] == pytest.approx(np.arctan2(np.sin(ang), np.cos(ang)), abs=1e-4)
        assert a["aux"][i, 0] == pytest.approx(w.meta.width)
        assert a["tau_label"][i] == float(target[i] in (1, 2))
        np.testing.assert_array_equal(a["grid"][i, 0], ground_truth_grids(w, pose[i][None].astype(np.float64))[0])
    man = json.loads((built / "manifest.json").read_text())
    assert man["samples"] == len(ds) and man["split"]["world_set"] == "smoke" and len(man["episode_seeds"]) == 3


def test_same_spec_same_bytes_with_any_workers(built, tmp_path):
    build_dataset(SPEC, tmp_path / "two", workers=2)
    assert tree_bytes(built) == tree_bytes(tmp_path / "two")
    other = DatasetSpec(**{**SPEC.to_dict(), "seed": 6})
    build_dataset(other, tmp_path / "other", workers=1)
    assert tree_bytes(built) != tree_bytes(tmp_path / "other")


@pytest.mark.slow
def test_killed_build_resumes_to_the_same_bytes(built, tmp_path):
    spec_file = tmp_path / "spec.toml"
    d = SPEC.to_dict()
    spec_file.write_text("[dataset]\n" + "\n".join(
        f"{k} = {json.dumps(list(v) if isinstance(v, tuple) else v)}" for k, v in d.items()).replace("false", "false"))
    out = tmp_path / "resumed"
    cmd = [sys.executable, "-m", "gapperc.cli", "build-dataset", str(spec_file), "--out", str(out)]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(600):
        if list((out / "episodes").glob("ep_*.npz")) if (out / "episodes").exists() else []:
            break
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not (out / "manifest.json").exists()
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert tree_bytes(out) == tree_bytes(built)


@pytest.mark.slow
def test_short_training_lowers_loss_and_beats_the_mean(built):
    from gapperc.learn.offline import TrainConfig, evaluate, train

    ds = GapDataset(built, "gt")
    model, losses = train(ds, TrainConfig(mode="selector", epochs=12, lr=2e-3))
    assert losses[-1] < 0.5 * losses[0]
    m = evaluate(model, ds)
    assert m["aux_mse"] < m["aux_mse_predicting_train_mean"]
    assert m["tau_mse"] < np.var(ds.arrays(grid=False)["tau_label"])


def test_bad_specs_outputs_and_checkpoints(built, tmp_path):
    bad = tmp_path / "bad.toml"
    for text in ('[dataset]\nepisodes = 2\ncolour = "red"\n', "[dataset]\nepisodes = 0\n",
                 '[dataset]\ndriver = "autopilot"\n',
                 "[dataset\n"):
        bad.write_text(text)
        r = cli("build-dataset", str(bad), "--out", str(tmp_path / "x"))
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "x").exists(), r.stderr
    # an output folder holding another dataset: refused, nothing overwritten
    before = (built / "manifest.json").read_bytes()
    good = tmp_path / "good.toml"
    good.write_text('[dataset]\nworld_set = "smoke"\nepisodes = 1\ngrid_sources = ["gt"]\nmax_steps = 5\n')
    r = cli("build-dataset", str(good), "--out", str(built))
    assert r.returncode == 2 and (built / "manifest.json").read_bytes() == before
    # a checkpoint of another architecture
    import torch

    from gapperc.learn.offline import load_checkpoint

    torch.save({"arch": "SomethingElse/3", "state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(ConfigError, match="another architecture"):
        load_checkpoint(tmp_path / "other.pt")


@pytest.mark.parametrize("name", ["aux_regressor", "selector_calibrated"])
def test_committed_checkpoints_load_and_predict(name, built):
    import torch

    from gapperc.learn.offline import load_checkpoint

    path = Path(__file__).resolve().parents[1] / "policies" / f"{name}.pt"
    model = load_checkpoint(path)
    a = GapDataset(built).arrays()
    with torch.no_grad():
        tau, aux = model(torch.from_numpy(a["grid"][:16]), torch.from_numpy(a["state"][:16]),
                         torch.from_numpy(a["goal"][:16]))
    assert tau.shape == (16,) and aux.shape == (16, 5) and torch.isfinite(aux).all()
    assert ((tau >= 0) & (tau <= 1)).all()
    card = path.with_suffix(".md").read_text()
    assert "Made by" in card and "parameters" in card and path.with_suffix(".metrics.json").is_file()


def test_a_specs_physics_moves_its_episodes_and_an_unknown_one_is_refused(tmp_path):
    """The same spec under the contact and the legacy physics: the same starts, other poses (the
    scripted driver turns slower on the contact model's skid-steer moment)."""
    from gapperc.dataset.episode import rollout
    from gapperc.dataset.spec import DatasetSpec
    from gapperc.world import make_world_set
    from helpers import refused

    worlds = make_world_set("smoke")
    poses = {p: rollout(DatasetSpec(grid_sources=("gt",), max_steps=30, physics=p), 0, worlds)["pose"]
             for p in ("nominal", "legacy")}
    np.testing.assert_array_equal(poses["nominal"][0], poses["legacy"][0])
    assert np.abs(poses["nominal"][-1] - poses["legacy"][-1]).max() > 0.01
    bad = tmp_path / "bad.toml"
    bad.write_text('[dataset]\nphysics = "icy"\n')
    refused(cli("build-dataset", bad, "--out", tmp_path / "ds"), "icy")

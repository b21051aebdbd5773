"""The calibrated gt+noise model: its fit recovers a known table, its files round-trip, the
vector environment's batched draws equal single ones, and on real lidar grids it explains more of
the lidar's errors than ground truth does."""
from __future__ import annotations

import json

import numpy as np
import pytest

from gapperc.errors import ConfigError
from gapperc.sim.noise_model import SHAPE, NoiseModel, fit_noise_model, load_noise_model, shadowed
from helpers import cli, refused


@pytest.fixture(scope="module")
def gt_episodes(smoke_worlds):
    """Ground truth along scripted episodes of the smoke worlds: (gt, steps, poses) each."""
    from gapperc.dataset.episode import rollout
    from gapperc.dataset.spec import DatasetSpec

    spec = DatasetSpec(world_set="smoke", episodes=6, grid_sources=("gt",), max_steps=120, seed=4)
    out = []
    for i in range(spec.episodes):
        ep = rollout(spec, i, smoke_worlds)
        out.append((np.unpackbits(ep["grid_gt"], axis=-1), ep["step"], ep["pose"].astype(float)))
    return out


def _known_model() -> NoiseModel:
    """A table with a different rate for every (edge class, shadow, seen) and a blind radius."""
    p = np.zeros(SHAPE)
    edge_rate = np.array([0.95, 0.55, 0.25, 0.08])
    p[:] = edge_rate[None, :, None, None, None]
    p[:, :, 1] = 0.85  # shadowed
    p[..., 0] = np.maximum(p[..., 0], 0.7)  # never seen
    return NoiseModel(p, np.full(SHAPE, 0.3), 1.8, {})


def _draws(model, gt_episodes, seed):
    rng = np.random.default_rng(seed)
    for gt, steps, poses in gt_episodes:
        ep = model.episode(poses[0])
        states = np.stack([ep.draw(g, p, int(s), rng) for g, p, s in zip(gt, poses, steps)])
        yield gt, states != 0, steps, poses, states


def test_fit_recovers_the_table_and_the_blind_radius_it_was_drawn_with(gt_episodes):
    truth = _known_model()
    data = list(_draws(truth, gt_episodes, 0))
    fit = fit_noise_model(lambda: iter(data), {}, reach_candidates_m=(1.0, 1.8, 2.6))
    assert fit.reach_inner_m == 1.8
    # entries seen often enough to pin their rate: within 4 binomial standard errors
    n = np.zeros(np.prod(SHAPE))
    for gt, _, steps, poses, _ in data:
        ep = fit.episode(poses[0])
        n += np.bincount(np.stack([ep.index(g, p, int(s)) for g, p, s in zip(gt, poses, steps)]).ravel(),
                         minlength=len(n))
    busy = n >= 400
    assert busy.sum() > 100
    err = np.abs(fit.p_nonfree.ravel() - truth.p_nonfree.ravel())[busy]
    se = np.sqrt(truth.p_nonfree.ravel() * (1 - truth.p_nonfree.ravel()) / np.maximum(n, 1))[busy]
    assert np.all(err < 4 * se + 0.01), err.max()
    pick = busy & (truth.p_nonfree.ravel() > 0.5)
    se_q = np.sqrt(0.3 * 0.7 / np.maximum(n * truth.p_nonfree.ravel(), 1))[pick]
    assert np.all(np.abs(fit.p_unknown.ravel()[pick] - 0.3) < 4 * se_q + 0.01)


def test_shadow_is_what_lies_behind_a_wall_seen_from_the_centre():
    occ = np.zeros((80, 80), bool)
    occ[20, 30:50] = True  # a wall 2 m ahead, 2 m wide
    sh = shadowed(occ)
    assert sh[:20, 38:42].all() and not sh[21:, :].any()  # behind it, nothing in front
    assert not sh[:20, :10].any()  # off to the side, in view


def test_model_files_round_trip_and_others_are_refused(tmp_path):
    m = _known_model()
    path = tmp_path / "m.json"
    path.write_text(json.dumps(m.to_json()))
    back = load_noise_model(path)
    assert np.allclose(back.p_nonfree, m.p_nonfree) and back.reach_inner_m == 1.8
    d = m.to_json()
    d["p_nonfree"][3] = 1.5
    path.write_text(json.dumps(d))
    with pytest.raises(ConfigError, match="outside"):
        load_noise_model(path)
    path.write_text("{}")
    with pytest.raises(ConfigError, match="not a gapperc noise model"):
        load_noise_model(path)


def test_vector_env_batched_draws_equal_single_envs(smoke_worlds):
    from gapperc.sim import GapBehaviourEnv
    from gapperc.sim.vector import GapVectorEnv

    venv = GapVectorEnv(3, worlds=smoke_worlds, grid_source="gt+noise")
    singles = [GapBehaviourEnv(worlds=smoke_worlds, grid_source="gt+noise") for _ in range(3)]
    obs, _ = venv.reset(seed=7)
    one = [e.reset(seed=7 + i)[0] for i, e in enumerate(singles)]
    assert np.array_equal(obs["grid"], np.stack([o["grid"] for o in one]))
    rng = np.random.default_rng(0)
    for _ in range(12):
        a = rng.uniform(-1, 1, (3, 2))
        obs = venv.step(a)[0]
        one = [e.step(x)[0] for e, x in zip(singles, a)]
        assert np.array_equal(obs["grid"], np.stack([o["grid"] for o in one]))


@pytest.mark.slow
def test_fit_noise_on_lidar_grids_explains_them_better_than_ground_truth(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text('[dataset]\nworld_set = "smoke"\nepisodes = 3\ngrid_sources = ["gt", "lidar"]\n'
                    'three_state = true\nmax_steps = 100\nseed = 5\n')
    ds = tmp_path / "ds"
    assert cli("build-dataset", spec, "--out", ds, "--workers", "2").returncode == 0
    model = tmp_path / "model.json"
    r = cli("fit-noise", ds, "--out", model)
    assert r.returncode == 0, r.stderr
    m = load_noise_model(model)
    import zarr

    root = zarr.open_group(ds / "data.zarr", mode="r")
    gt = np.unpackbits(root["grid_gt"][:], axis=-1)
    lidar = np.unpackbits(root["grid_lidar"][:], axis=-1).astype(bool)
    steps, poses, eps = root["step"][:], root["pose"][:].astype(float), root["episode"][:]
    rng = np.random.default_rng(1)
    drawn = []
    for e in np.unique(eps):
        k = eps == e
        ep = m.episode(poses[k][0])
        drawn += [ep.draw(g, p, int(s), rng) != 0 for g, p, s in zip(gt[k], poses[k], steps[k])]
    calibrated, plain = (np.stack(drawn) != lidar).mean(), (gt.astype(bool) != lidar).mean()
    assert calibrated < 0.8 * plain, (calibrated, plain)
    # the model drives build-dataset's gt+noise grids; refusals write nothing
    spec2 = tmp_path / "n.toml"
    spec2.write_text('[dataset]\nworld_set = "smoke"\nepisodes = 1\ngrid_sources = ["gt", "gt+noise"]\n'
                     'max_steps = 20\n')
    assert cli("build-dataset", spec2, "--out", tmp_path / "n", "--noise-model", model).returncode == 0
    refused(cli("build-dataset", spec2, "--out", tmp_path / "bad", "--noise-model", spec2), "not a gapperc noise model")
    assert not (tmp_path / "bad").exists()
    refused(cli("fit-noise", tmp_path / "n", "--out", tmp_path / "m2.json"), "without lidar")
    assert not (tmp_path / "m2.json").exists()
    refused(cli("fit-noise", ds, "--out", model), "--overwrite")


def test_a_coherent_field_keeps_each_cells_chance_and_draws_neighbours_and_steps_alike(gt_episodes):
    """``coherent_uniforms``: each value uniform (the table's chances kept), neighbours correlated
    over the length asked; an episode drawn from it gives the same grid twice at the same pose and
    step, where the cell-by-cell draw does not, and its chance of a non-free cell stays the table's."""
    from gapperc.sim.noise_model import coherent_uniforms, default_noise_model

    u = coherent_uniforms(3.0, np.random.default_rng(0))
    for q in (0.1, 0.5, 0.9):
        assert abs((u < q).mean() - q) < 0.03
    corr = np.corrcoef(u[:, :-1].ravel(), u[:, 1:].ravel())[0, 1]
    white = np.random.default_rng(1).random(u.shape)
    assert corr > 0.8 and abs(np.corrcoef(white[:, :-1].ravel(), white[:, 1:].ravel())[0, 1]) < 0.02
    model = default_noise_model()
    gt, steps, poses = gt_episodes[0]
    coherent = model.episode(poses[0], 0.3, np.random.default_rng(2))
    again = [coherent.draw(gt[5], poses[5], 5, np.random.default_rng(3)) for _ in range(2)]
    assert np.array_equal(*again)
    plain = model.episode(poses[0])
    rng = np.random.default_rng(3)
    assert not np.array_equal(plain.draw(gt[5], poses[5], 5, rng), plain.draw(gt[5], poses[5], 5, rng))
    # over many fields, a cell's chance of being shown not free is the table's
    index = model.episode(poses[0]).index(gt[5], poses[5], 5)
    want = model.p_nonfree.ravel()[index]
    got = np.mean([model.episode(poses[0], 0.3, np.random.default_rng(10 + k)).draw(gt[5], poses[5], 5, rng) != 0
                   for k in range(200)], axis=0)
    assert np.abs(got - want).mean() < 0.02
    with pytest.raises(ConfigError, match="coherence_m"):
        from gapperc.sim.grid_source import NoisyGroundTruthSource

        NoisyGroundTruthSource("handset", coherence_m=0.3)

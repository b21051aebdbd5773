"""Online PPO: the arithmetic against hand-computed cases, SB3 on the VecEnv adapter, learning,
resume and the command line."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from gapperc.errors import ConfigError
from gapperc.learn import ppo


def test_gae_matches_hand_computed_case():
    # two envs, three steps; env 0 ends after step 1 (index 1), env 1 never ends
    r = np.array([[1.0, 0.5], [2.0, 0.0], [0.0, 1.0]])
    v = np.array([[0.5, 1.0], [1.0, 0.5], [2.0, 0.2]])
    d = np.array([[0, 0], [1, 0], [0, 0]], float)
    last = np.array([3.0, 0.4])
    g, lam = 0.9, 0.8
    adv, ret = ppo.gae(r, v, d, last, gamma=g, lam=lam)
    # env 0: step 2 bootstraps from last; step 1 is terminal; step 0 sees step 1
    d02 = 0.0 + g * 3.0 - 2.0
    d01 = 2.0 - 1.0
    d00 = 1.0 + g * 1.0 - 0.5
    a0 = [d00 + g * lam * d01, d01, d02]
    d12 = 1.0 + g * 0.4 - 0.2
    d11 = 0.0 + g * 0.2 - 0.5
    d10 = 0.5 + g * 0.5 - 1.0
    a1 = [d10 + g * lam * (d11 + g * lam * d12), d11 + g * lam * d12, d12]
    np.testing.assert_allclose(adv[:, 0], a0, rtol=1e-6)
    np.testing.assert_allclose(adv[:, 1], a1, rtol=1e-6)
    np.testing.assert_allclose(ret, adv + v, rtol=1e-6)


def test_clipped_surrogate_matches_hand_computed_case():
    old = torch.log(torch.tensor([0.5, 0.5, 0.5, 0.5]))
    new = torch.log(torch.tensor([0.8, 0.3, 0.55, 0.2]))  # ratios 1.6, 0.6, 1.1, 0.4
    adv = torch.tensor([1.0, 1.0, -2.0, -1.0])
    # per sample min(ρA, clip(ρ)A) with ε = 0.2: 1.2, 0.6, -2.2, -0.8
    expected = -np.mean([1.2, 0.6, -2.2, -0.8])
    assert float(ppo.clipped_surrogate(new, old, adv, 0.2)) == pytest.approx(expected)


def _tiny(tmp_path, **kw):
    from gapperc.learn.online import OnlineConfig

    base = dict(worlds="smoke", eval_worlds="smoke", test_worlds="smoke", envs=2, workers=1, n_steps=20, minibatch=20,
                epochs=2, eval_every=0, eval_episodes=1, threads=1, checkpoint_s=0.0, steps=120)
    base.update(kw)
    return OnlineConfig(**base)


def _weights(path) -> bytes:
    ck = torch.load(path, map_location="cpu", weights_only=True)
    return b"".join(t.numpy().tobytes() for t in ck["state_dict"].values())


@pytest.mark.slow
def test_resumed_run_equals_uninterrupted_one(tmp_path):
    from gapperc.learn.online import claim_run, train_online

    full = _tiny(tmp_path)
    claim_run(tmp_path / "a", resume=False, overwrite=False)
    train_online(full, tmp_path / "a")
    # the same run stopped after two of its three iterations, then resumed
    claim_run(tmp_path / "b", resume=False, overwrite=False)
    train_online(_tiny(tmp_path, steps=80), tmp_path / "b")
    first = _weights(tmp_path / "b.pt")
    claim_run(tmp_path / "b", resume=True, overwrite=False)
    train_online(full, tmp_path / "b", resume=True)
    assert _weights(tmp_path / "b.pt") == _weights(tmp_path / "a.pt") != first
    hist = [json.loads(line) for line in (tmp_path / "b.run" / "history.jsonl").read_text().splitlines()]
    assert [h["iteration"] for h in hist] == [1, 2, 3]
    # another config is refused, by name
    from gapperc.errors import ConfigError

    with pytest.raises(ConfigError, match="lr"):
        train_online(_tiny(tmp_path, lr=5e-4), tmp_path / "b", resume=True)


def test_sb3_ppo_on_the_adapter_bootstraps_truncations_from_the_terminal_observation(smoke_worlds):
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.utils import obs_as_tensor

    from gapperc.learn.sb3 import SB3VecEnv
    from gapperc.sim.vector import make_vector_env

    seen = []  # (step, env, raw reward, terminal obs, next obs) of every truncation

    class Recording(SB3VecEnv):
        t = 0

        def step_wait(self):
            obs, rew, done, infos = super().step_wait()
            for i in np.flatnonzero(done):
                assert infos[i]["TimeLimit.truncated"]
                seen.append((self.t % 8, i, float(rew[i]), infos[i]["terminal_observation"],
                             {k: v[i] for k, v in obs.items()}))
            self.t += 1
            return obs, rew, done, infos

    env = Recording(make_vector_env(2, worlds=smoke_worlds, max_steps=5))
    assert env.observation_space["grid"].high.max() == 255  # SB3 sees an image, not a flat vector
    checked = []

    class Check(BaseCallback):
        def _on_step(self):
            return True

        def _on_rollout_end(self):
            buf = self.model.rollout_buffer
            for t, i, raw, term_obs, next_obs in seen:
                with torch.no_grad():
                    v_term = float(self.model.policy.predict_values(
                        obs_as_tensor({k: v[None] for k, v in term_obs.items()}, "cpu"))[0, 0])
                    v_next = float(self.model.policy.predict_values(
                        obs_as_tensor({k: v[None] for k, v in next_obs.items()}, "cpu"))[0, 0])
                expected = raw + self.model.gamma * v_term
                assert buf.rewards[t, i] == pytest.approx(expected, abs=1e-5)
                assert abs(v_term - v_next) > 1e-6  # the terminal observation, not the reset one
                checked.append(t)
            seen.clear()

    model = PPO("MultiInputPolicy", env, n_steps=8, batch_size=16, n_epochs=1, seed=0, device="cpu")
    model.learn(32, callback=Check())
    assert len(checked) >= 4
    env.close()


TINY = ["--worlds", "smoke", "--steps", "40", "--envs", "2", "--workers", "1"]


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    p = tmp_path_factory.mktemp("cfg") / "tiny.toml"
    p.write_text('n_steps = 20\nminibatch = 20\nepochs = 1\neval_every = 0\neval_episodes = 1\n'
                 'eval_worlds = "smoke"\ntest_worlds = "smoke"\nthreads = 1\n')
    return p


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory, tiny_config):
    from helpers import cli

    out = tmp_path_factory.mktemp("pol") / "gap"
    r = cli("train", "gap-policy", "--out", out, "--config", tiny_config, *TINY)
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.slow
def test_train_gap_policy_writes_card_metrics_curve_and_logs(tiny_policy):
    stem = tiny_policy
    for suffix in (".pt", ".md", ".metrics.json", ".png"):
        assert stem.with_suffix(suffix).is_file()
    m = json.loads(stem.with_suffix(".metrics.json").read_text())
    assert set(m["test"]) == {"gt", "gt+noise", "lidar"} and 0 <= m["test"]["lidar"]["success_rate"] <= 1
    card = stem.with_suffix(".md").read_text()
    assert "gapperc train gap-policy" in card and "evaluate-policy" in card
    tb = list((stem.parent / "gap.run" / "tb").glob("events.out.tfevents.*"))
    assert tb, "no TensorBoard event file"
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb[0].parent))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"rollout/episode_return", "train/approx_kl", "train/entropy", "time/steps_per_s"} <= tags


@pytest.mark.slow
def test_evaluate_policy_prints_one_json_line_that_replays(tiny_policy):
    from helpers import cli

    args = ("evaluate-policy", tiny_policy.with_suffix(".pt"), "--worlds", "smoke", "--episodes", "3", "--seed", "4")
    a = cli(*args)
    assert a.returncode == 0, a.stderr
    lines = a.stdout.strip().splitlines()
    assert len(lines) == 1
    res = json.loads(lines[0])
    eps = res["episodes"]
    assert len(eps) == 3 and res["success_rate"] == sum(e["success"] for e in eps) / 3
    assert sum(res["failures"].values()) == sum(not e["success"] for e in eps)
    c = res["contact"]  # the contact figures summarise the episodes' own
    assert c["clean_success_rate"] == sum(e["clean"] for e in eps) / 3
    assert c["max_peak_force_n"] == max(e["peak_force_n"] for e in eps)
    assert all(e["clean"] <= e["success"] and (e["contact_s"] > 0.5 or e["clean"] == e["success"]) for e in eps)
    assert "clean success" in a.stderr
    b = cli(*args, "--workers", "2")
    assert json.loads(b.stdout) == res  # the same episodes in any worker count


@pytest.mark.slow
def test_sampled_actions_replay_and_collapse_to_the_mean_when_the_spread_does(tiny_policy, tmp_path):
    """``--sampled`` draws actions from the policy, the same draws for the same seed; with the
    policy's spread shrunk to nothing its episodes are the deterministic ones, step for step, while
    with the trained spread they are not."""
    import torch
    from helpers import cli

    from gapperc.learn.policies import load_policy, save_policy

    def run(path, *extra):
        r = cli("evaluate-policy", path, "--worlds", "smoke", "--episodes", "2", "--seed", "4", *extra)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)

    def trace(res):
        return [(e["steps"], round(e["episode_return"], 6), e["contact_steps"]) for e in res["episodes"]]

    pt = tiny_policy.with_suffix(".pt")
    sampled = run(pt, "--sampled")
    assert sampled["actions"] == "sampled" and run(pt, "--sampled") == sampled
    assert trace(sampled) != trace(run(pt))
    net, ck = load_policy(pt)
    with torch.no_grad():
        net.log_std.fill_(-30.0)
    narrow = save_policy(net, tmp_path / "narrow.pt", train=ck["train"], info=ck["info"])
    assert trace(run(narrow, "--sampled")) == trace(run(narrow))


@pytest.mark.slow
def test_online_bad_input_is_one_line(tiny_policy, tiny_config, tmp_path):
    from helpers import cli, digest, refused

    before = digest(tiny_policy.parent)
    refused(cli("evaluate-policy", "policies/aux_regressor.pt", "--worlds", "smoke", "--episodes", "1"),
            "not a gapperc policy checkpoint")
    refused(cli("evaluate-policy", tiny_policy.with_suffix(".pt"), "--grid-source", "blocks", "--worlds", "smoke"),
            "unknown grid source")
    refused(cli("train", "gap-policy", "--out", tmp_path / "x", "--grid-source", "blocks", *TINY),
            "unknown grid source")
    refused(cli("train", "gap-policy", "--out", tiny_policy, "--config", tiny_config, *TINY), "--resume")
    refused(cli("train", "gap-policy", "--out", tiny_policy, "--config", tiny_config, *TINY, "--seed", "3",
                "--resume"), "another config: seed")
    refused(cli("train", "gap-policy", "--out", tmp_path / "y", "--resume", *TINY), "nothing to resume")
    rising = tmp_path.parent / f"{tmp_path.name}_rising.toml"
    rising.write_text("log_std_final = 0.5\n")
    refused(cli("train", "gap-policy", "--out", tmp_path / "w", "--config", rising, *TINY), "falling ceiling")
    refused(cli("train", "selector", "--rl", "--out", tmp_path / "z", "--gap-policy",
                "policies/archive/selector_supervised.pt", *TINY), "expected a gap_policy")
    assert digest(tiny_policy.parent) == before
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_short_run_on_an_easy_doorway_beats_the_untrained_policy(tmp_path):
    """20 iterations on one wide doorway, at the trainer's learning rate, raise the mean episode
    return by over 10. The run is seeded (seed 0), so this is one fixed run; in this budget 3 of the
    seeds 0-3 clear the margin (seed 0 by 20), and at 3e-3 (this test's rate until 2026-12-22) none does."""
    from gapperc.learn.online import claim_run, train_online
    from gapperc.world import DoorwayConfig, make_doorway, save_world_set

    easy = make_doorway(DoorwayConfig(width=(0.95, 0.95), clutter=(0, 0)), seed=1, door_type="plain", name="easy")
    save_world_set([easy], tmp_path / "easy", info={"name": "easy"})
    cfg = _tiny(tmp_path, worlds=str(tmp_path / "easy"), eval_worlds=str(tmp_path / "easy"),
                test_worlds=str(tmp_path / "easy"), envs=4, n_steps=180,
                minibatch=180, epochs=8, steps=4 * 180 * 20, threads=2)
    claim_run(tmp_path / "p", resume=False, overwrite=False)
    train_online(cfg, tmp_path / "p")
    hist = [json.loads(line) for line in (tmp_path / "p.run" / "history.jsonl").read_text().splitlines()]
    first, last = (np.mean([h["episode_return"] for h in part]) for part in (hist[:4], hist[-4:]))
    assert last > first + 10.0, (first, last)


def test_mix_gives_each_member_its_grid_source(smoke_worlds):
    from gapperc.learn.online import OnlineConfig
    from gapperc.sim.grid_source import GroundTruthSource, LidarGridSource, NoisyGroundTruthSource
    from gapperc.sim.vector import make_vector_env

    cfg = OnlineConfig(grid_source="mix", envs=4, workers=1)
    assert cfg.sources() == ["gt", "gt+noise", "lidar", "gt"]
    env = make_vector_env(4, worlds=smoke_worlds, grid_source=cfg.sources())
    kinds = [type(e.source) for e in env.envs]
    assert kinds == [GroundTruthSource, NoisyGroundTruthSource, LidarGridSource, GroundTruthSource]
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(np.zeros((4, 2)))
    # the lidar member's grid shows its unknown near field, the ground-truth members' do not
    near = obs["grid"][:, 0, 30:50, 30:50].mean(axis=(1, 2))
    assert near[2] > near[0] + 0.05 and near[0] == near[3] == 0


def test_the_lidar_training_profile_reaches_the_training_members_only(smoke_worlds):
    """``lidar_profile = "train"``: the lidar members of the sampler cast the training profile's rays,
    the gt ones are untouched, and a measurement's env (``evaluate_policy``'s condition) is full."""
    from gapperc.learn.online import OnlineConfig, make_sampler
    from gapperc.sim.conditions import Condition
    from gapperc.sim.grid_source import LIDAR_PROFILES

    cfg = OnlineConfig(grid_source="mix", envs=3, workers=1, lidar_profile="train")
    sampler = make_sampler(cfg, smoke_worlds)
    try:
        lidar = [e.source for e, name in zip(sampler.env.envs, cfg.sources()) if name == "lidar"]
        assert len(lidar) == 1 and lidar[0].profile == LIDAR_PROFILES["train"]
    finally:
        sampler.close()
    assert Condition().env_kwargs("lidar")["grid_source"].profile == LIDAR_PROFILES["full"]
    with pytest.raises(ConfigError, match="unknown lidar profile"):
        OnlineConfig(lidar_profile="fastest")


@pytest.mark.slow
def test_worker_count_does_not_change_the_weights_when_the_learner_infers(tmp_path):
    from gapperc.learn.online import claim_run, train_online

    for name, workers in (("one", 1), ("two", 2)):
        claim_run(tmp_path / name, resume=False, overwrite=False)
        train_online(_tiny(tmp_path, steps=80, workers=workers, inference="learner"), tmp_path / name)
    assert _weights(tmp_path / "one.pt") == _weights(tmp_path / "two.pt")


def test_rollout_workers_repeat_and_their_transitions_replay_in_a_plain_vector_env(smoke_worlds):
    """Policy copies in 2 worker processes: the same rollout twice, and each member's recorded actions,
    replayed from the same reset seeds in a single-process vector env, give the recorded observations,
    rewards and ends (a truncation's reward less its bootstrap, γ V(final observation))."""
    from gapperc.learn.online import OnlineConfig, make_net, make_sampler
    from gapperc.learn.policies import as_tensors
    from gapperc.sim.vector import make_vector_env

    cfg = OnlineConfig(worlds="smoke", envs=4, workers=2, n_steps=60)
    net = make_net(cfg)
    sampler = make_sampler(cfg, smoke_worlds)
    try:
        buf, again = sampler.collect(net, 11), sampler.collect(net, 11)
    finally:
        sampler.close()
    for k in buf.obs:
        assert np.array_equal(buf.obs[k], again.obs[k])
    assert np.array_equal(buf.action, again.action) and buf.episodes == again.episodes
    assert len({buf.action[:, i].tobytes() for i in range(4)}) == 4  # each member draws its own actions

    env = make_vector_env(4, worlds=smoke_worlds, max_steps=60)
    obs, _ = env.reset(seed=11)
    ends = []
    for t in range(60):
        for k, v in obs.items():
            assert np.array_equal(buf.obs[k][t], v), (k, t)
        obs, rew, term, trunc, info = env.step(buf.action[t])
        assert np.array_equal(buf.done[t], (term | trunc).astype(np.float32))
        expected = rew.copy()
        for i in np.flatnonzero(trunc):
            with torch.no_grad():
                fo = {k: v[None] for k, v in info["final_obs"][i].items()}
                expected[i] += cfg.gamma * net.dist(as_tensors(fo))[1].item()
        np.testing.assert_allclose(buf.reward[t], expected, rtol=1e-5, atol=1e-6)
        ends += [(t, int(i)) for i in np.flatnonzero(term | trunc)]
    env.close()
    assert [(e["t"], e["member"]) for e in buf.episodes] == ends and len(ends) >= 4


def test_pooled_grid_and_channels_last_give_the_default_layouts_outputs():
    from gapperc.learn.networks import GapActorCritic, SelectorActorCritic, pooled_grid

    gen = torch.Generator().manual_seed(3)
    grid = (torch.rand(6, 1, 80, 80, generator=gen) < 0.3).to(torch.uint8)
    obs = {"grid": grid, "state": torch.randn(6, 5, 7, generator=gen), "goal": torch.randn(6, 2, generator=gen)}
    by_hand = grid.numpy().reshape(6, 1, 40, 2, 40, 2).mean(axis=(3, 5))
    assert np.array_equal(pooled_grid(grid).numpy(), by_hand)
    for cls in (GapActorCritic, SelectorActorCritic):
        torch.manual_seed(0)
        net = cls().eval()
        fast = cls().eval()
        fast.load_state_dict(net.state_dict())
        fast = fast.to(memory_format=torch.channels_last)
        with torch.no_grad():
            ref = net(obs)
            out = fast({**{k: v for k, v in obs.items() if k != "grid"}, "grid_pooled": pooled_grid(grid)})
        for a, b in zip(ref, out):
            if a is not None and a.ndim:
                assert torch.allclose(a, b, atol=1e-5), cls.__name__


def test_the_command_input_reaches_the_heads_and_older_policies_load_or_widen_unchanged():
    from gapperc.errors import ConfigError
    from gapperc.learn.networks import GapActorCritic
    from gapperc.learn.online import OnlineConfig, make_net
    from gapperc.learn.policies import load_policy

    gen = torch.Generator().manual_seed(1)
    obs = {"grid": (torch.rand(3, 1, 80, 80, generator=gen) < 0.3).to(torch.uint8),
           "state": torch.randn(3, 5, 7, generator=gen), "command": torch.zeros(3, 2)}
    torch.manual_seed(0)
    net = GapActorCritic(command=True).eval()
    with torch.no_grad():
        net.pi[-1].weight.normal_()  # the policy head's output layer starts near zero (gain 0.01)
        rest, _, v_rest = net(obs)
        pushing, _, v_push = net({**obs, "command": torch.tensor([[1.0, 0.0]] * 3)})
    assert not torch.allclose(rest, pushing) and not torch.allclose(v_rest, v_push)
    old, _ = load_policy("policies/archive/gap_policy_gt.pt", "gap_policy")  # written before the input
    assert old.command is False and old.pi[0].in_features == 256 + 35
    assert make_net(OnlineConfig(command_input=True)).pi[0].in_features == 256 + 37
    with pytest.raises(ConfigError, match="command_input is for the gap policy"):
        OnlineConfig(task="selector", command_input=True)
    with pytest.raises(ConfigError, match="with the command input, but command_input is false"):
        make_net(OnlineConfig(init="policies/gap_policy_gt_cmd_long.pt"))
    # an older policy fine-tuned with the input starts out acting as it did, whatever the command
    wide = make_net(OnlineConfig(init="policies/archive/gap_policy_gt.pt", command_input=True)).eval()
    assert wide.command and wide.pi[0].in_features == 256 + 37
    with torch.no_grad():
        ref, _, v_ref = old(obs)
        for cmd in (torch.zeros(3, 2), torch.tensor([[1.0, -1.0]] * 3)):
            out, _, v_out = wide({**obs, "command": cmd})
            assert torch.allclose(out, ref, atol=1e-6) and torch.allclose(v_out, v_ref, atol=1e-5)


@pytest.mark.slow
def test_log_std_ceiling_falls_to_log_std_final(tmp_path):
    from gapperc.learn.online import claim_run, log_std_ceiling, train_online

    cfg = _tiny(tmp_path, log_std_init=0.0, log_std_final=-1.0, steps=120)
    assert [log_std_ceiling(cfg, s) for s in (0, 60, 120, 240)] == [0.0, -0.5, -1.0, -1.0]
    claim_run(tmp_path / "p", resume=False, overwrite=False)
    train_online(cfg, tmp_path / "p")
    ck = torch.load(tmp_path / "p.pt", map_location="cpu", weights_only=True)
    # a few Adam steps from 0 move the learned log std by far less than 1: the ceiling holds it
    assert ck["state_dict"]["log_std"].tolist() == [-1.0, -1.0]


@pytest.mark.slow
def test_a_run_saved_before_the_newer_fields_still_resumes(tiny_policy, tiny_config, tmp_path):
    """A run's state.pt of an older version lacks the config fields added since; it resumes with
    their defaults (the behaviour it was trained with), and a run of another config is still refused."""
    from gapperc.config import build_config
    from gapperc.learn.online import NEW_FIELDS, OnlineConfig, load_state, run_paths

    state = torch.load(run_paths(tiny_policy)["state"], map_location="cpu", weights_only=True)
    for k in NEW_FIELDS:
        state["config"].pop(k, None)
    old = tmp_path / "state.pt"
    torch.save(state, old)
    same = dict(worlds="smoke", steps=40, envs=2, workers=1, **NEW_FIELDS)  # what the old run was trained with
    back = load_state(old, build_config(OnlineConfig, tiny_config, **same))
    assert not set(NEW_FIELDS) & set(back["config"]) and back["global_step"] == 40
    with pytest.raises(ConfigError, match="another config"):
        load_state(old, build_config(OnlineConfig, tiny_config, **{**same, "seed": 9}))


@pytest.mark.slow
def test_a_config_files_seed_is_not_overridden_by_the_command_lines_default(tiny_config, tmp_path):
    from helpers import cli

    seeded = tmp_path / "seeded.toml"
    seeded.write_text(tiny_config.read_text() + "seed = 3\n")
    r = cli("train", "gap-policy", "--out", tmp_path / "p", "--config", seeded, *TINY)
    assert r.returncode == 0, r.stderr
    assert torch.load(tmp_path / "p.pt", map_location="cpu", weights_only=True)["train"]["seed"] == 3

"""The second trust audit: checkpoints that cannot run code, commands that cannot destroy their
inputs, damage that is counted instead of silently fused, and inputs that used to crash or hang.
Every command runs through the real CLI entry point (in this process, unless it must be killed)."""
from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from gapperc.errors import ConfigError, WorldError
from helpers import cli, digest, packet_copy, refused, spec_file, sqlite_drive_bag

TINY = ["--worlds", "smoke", "--steps", "40", "--envs", "2", "--workers", "1"]


@pytest.fixture(scope="module")
def world_set(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("w") / "W"
    assert cli("make-world", "--set", "smoke", "--out", out).returncode == 0
    return out


class Payload:
    """Unpickled, it creates ``path``: the harm a shared checkpoint could do when opened."""

    def __init__(self, path: Path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


def _malicious(path: Path, marker: Path, **fields) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": "gapperc.policy/1", "kind": "gap_policy", **fields, "payload": Payload(marker)}, path)
    return path


def test_a_crafted_checkpoint_is_refused_by_every_loader_without_running(world_set, tmp_path):
    marker = tmp_path / "PWNED"
    evil = _malicious(tmp_path / "evil.pt", marker)
    _malicious(tmp_path / "r.run" / "state.pt", marker)  # a run's resumable state, as --resume reads it
    init = tmp_path / "init.toml"
    init.write_text(f'init = "{evil}"\nn_steps = 20\nminibatch = 20\nepochs = 1\neval_every = 0\n')
    o = tmp_path / "o"
    commands = [
        ("evaluate-policy", evil, "--worlds", "smoke", "--episodes", "1"),
        ("evaluate-policy", "selector_lidar_building", "--gap-policy", evil, "--worlds", "smoke", "--episodes", "1"),
        ("evaluate", "--modes", "manual", "--gap-policy", evil, "--worlds", "smoke", "--trials", "1", "--out", o / "1"),
        ("evaluate", "--modes", "auto", "--selector", evil, "--worlds", "smoke", "--trials", "1", "--out", o / "2"),
        ("noise-report", "--models", evil, "--worlds", "smoke", "--episodes", "1", "--no-ablation", "--out", o / "3"),
        ("train", "selector", "--rl", "--gap-policy", evil, "--out", o / "4", *TINY),
        ("train", "gap-policy", "--config", init, "--out", o / "5", *TINY),
        ("train", "gap-policy", "--resume", "--out", tmp_path / "r", *TINY),
    ]
    for cmd in commands:
        refused(cli(*cmd), "objects other than weights")
        assert not marker.exists(), f"{cmd[:2]} ran the checkpoint's code"
    assert not o.exists()


def _policy(path: Path, *, poison: bool = False, widen: bool = False) -> Path:
    """A fresh (untrained) gap policy saved as gapperc saves one: with NaN weights, or with a
    config that does not match its weights."""
    from gapperc.learn.networks import GapActorCritic
    from gapperc.learn.policies import save_policy

    net = GapActorCritic()
    if poison:
        with torch.no_grad():
            next(net.parameters()).fill_(float("nan"))
    save_policy(net, path, train={}, info={})
    if widen:
        ck = torch.load(path, weights_only=True)
        ck["state_dict"] = {k: torch.cat([v, v]) if v.ndim else v for k, v in ck["state_dict"].items()}
        torch.save(ck, path)
    return path


def _supervised_selector(path: Path, *, poison: bool) -> Path:
    from gapperc.learn.networks import ARCH, SelectorNet

    net = SelectorNet()
    if poison:
        with torch.no_grad():
            for p in net.parameters():
                p.fill_(float("nan"))
    torch.save({"arch": ARCH, "net": net.config, "train": {"mode": "selector"}, "state_dict": net.state_dict()}, path)
    return path


def test_non_finite_or_mismatched_weights_are_refused(tmp_path):
    nan_policy = _policy(tmp_path / "nan.pt", poison=True)
    refused(cli("evaluate-policy", nan_policy, "--worlds", "smoke", "--episodes", "1"), "NaN or infinite")
    refused(cli("evaluate-policy", _policy(tmp_path / "wide.pt", widen=True), "--worlds", "smoke", "--episodes", "1"),
            "do not fit the network")
    nan_selector = _supervised_selector(tmp_path / "sel.pt", poison=True)
    refused(cli("noise-report", "--models", nan_selector, "--worlds", "smoke", "--episodes", "1", "--no-ablation",
                "--out", tmp_path / "nr"), "NaN or infinite")
    from gapperc.learn.policies import load_policy

    net, ck = load_policy(_policy(tmp_path / "ok.pt"))  # the same files, finite and matching, load
    assert ck["kind"] == "gap_policy" and all(torch.isfinite(p).all() for p in net.parameters())
    assert load_policy(_supervised_selector(tmp_path / "ok_sel.pt", poison=False))[1]["kind"] == "selector_supervised"
    assert not (tmp_path / "nr").exists()


def test_no_command_writes_into_or_over_its_inputs(world_set, tmp_path):
    """Every command, every input, with and without --overwrite, inputs named in a spec or config too."""
    w = world_set
    spec = spec_file(tmp_path / "spec.toml", world_set=str(w), episodes=1, grid_sources=["gt"], max_steps=5)
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(f'worlds = "{w}"\n')
    mine = tmp_path / "mine"
    assert cli("make-world", "--set", "smoke", "--out", mine).returncode == 0
    (mine / "doorway.toml").write_text("clutter = [0, 1]\n")
    side = w / "smoke_000.json"
    clouds = tmp_path / "c.npz"
    assert cli("raycast-world", side, "--duration", "0.1", "--out", clouds).returncode == 0
    commands = [
        ("evaluate", "--modes", "stack", "--worlds", w, "--trials", "1", "--out", w, "--overwrite"),
        ("evaluate", "--modes", "stack", "--worlds", f"smoke,{w}", "--trials", "1", "--out", w / "ev"),
        ("noise-report", "--worlds", w, "--episodes", "1", "--out", w, "--overwrite"),
        ("noise-report", "--worlds", w, "--episodes", "1", "--out", w / "nr"),
        ("build-dataset", spec, "--out", w / "ds"),
        ("build-dataset", spec, "--out", w),
        ("train", "gap-policy", "--worlds", w, "--out", w / "p", "--steps", "40", "--envs", "2"),
        ("train", "gap-policy", "--config", cfg, "--out", w / "p", "--steps", "40", "--envs", "2"),
        ("train", "aux", "--data", w, "--test-data", w, "--out", w / "aux"),
        ("fit-noise", w, "--out", w / "model.json"),
        ("render-grid", w, "--out", w, "--overwrite"),
        ("raycast-world", side, "--duration", "0.2", "--out", w / "smoke_000.ply", "--overwrite"),
        ("fuse", clouds, "--world", side, "--out", side, "--overwrite"),
        ("make-world", "--set", "smoke", "--config", mine / "doorway.toml", "--out", mine, "--overwrite"),
    ]
    kept, listing = {**digest(w), **digest(mine)}, sorted(os.listdir(w))
    for cmd in commands:
        r = cli(*cmd)
        refused(r, "input")
        assert {**digest(w), **digest(mine)} == kept and sorted(os.listdir(w)) == listing, cmd[:2]
    # beside the inputs, the same output is fine
    r = cli("render-grid", w, "--out", tmp_path / "grids")
    assert r.returncode == 0 and len(list((tmp_path / "grids").glob("*.png"))) == 3, r.stderr


@pytest.mark.slow
def test_a_second_build_into_the_same_folder_is_refused_and_a_killed_one_resumes(tmp_path):
    spec = spec_file(tmp_path / "s.toml", world_set="smoke", episodes=4, grid_sources=["gt", "lidar"], max_steps=150)
    other = spec_file(tmp_path / "other.toml", world_set="smoke", episodes=4, grid_sources=["gt"], max_steps=5, seed=3)
    out = tmp_path / "ds"
    p = subprocess.Popen([sys.executable, "-m", "gapperc.cli", "build-dataset", str(spec), "--out", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        for _ in range(1200):
            if (out / "episodes").exists():
                break
            time.sleep(0.05)
        assert (out / "spec.json").is_file(), "episodes were written before the spec"
        for s in (other, spec):  # another spec, or the same one: the folder has one builder
            refused(cli("build-dataset", s, "--out", out), "another build-dataset")
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    refused(cli("build-dataset", other, "--out", out), "another spec")  # the lock went with the process
    # what a build killed between its episodes/ folder and its spec (an earlier version) left resumes
    left = tmp_path / "left"
    (left / "episodes").mkdir(parents=True)
    (left / "episodes" / f".ep_00000.npz.gapperc-tmp-{2**22 + 7}-0123abcd.npz").write_bytes(b"cut")
    r = cli("build-dataset", other, "--out", left)
    assert r.returncode == 0, r.stderr
    assert json.loads((left / "spec.json").read_text())["seed"] == 3
    assert len(list((left / "episodes").glob("ep_*.npz"))) == 4


def test_a_spec_too_large_for_the_disk_is_refused_before_any_work(tmp_path):
    for n in (100_000_000, 2**63 - 1):
        spec = spec_file(tmp_path / f"big{n}.toml", world_set="smoke", episodes=n)
        refused(cli("build-dataset", spec, "--out", tmp_path / "big"), "GB on disk")
    assert not (tmp_path / "big").exists()


def _edit_sidecar(src: Path, dst: Path, edit) -> Path:
    dst.mkdir()
    shutil.copy(src.with_suffix(".ply"), dst)
    doc = json.loads(src.read_text())
    edit(doc)
    (dst / src.name).write_text(json.dumps(doc))
    return dst / src.name


def test_sidecar_parts_bounds_and_mesh_are_checked_against_the_mesh(world_set, tmp_path):
    from gapperc.world import load_world

    side = world_set / "smoke_000.json"

    def move(kinds, dx):
        def edit(doc):
            for p in doc["parts"]:
                if p["kind"] in kinds:
                    p["transform"][0][3] += dx
        return edit

    def flip_bounds(doc):
        doc["bounds"] = doc["bounds"][::-1]

    def mesh_outside(doc):
        doc["mesh"] = str(side.with_suffix(".ply").resolve())

    def faces_past_the_end(doc):
        doc["parts"][-1]["faces"][1] += 1000

    cases = [(move(("jamb", "lintel"), 100.0), "not where its faces are"), (move(("jamb",), 0.05), "not where"),
             (flip_bounds, "min < max"), (lambda d: d.__setitem__("bounds", [[-50, -6], [8, 6]]), "outside the mesh"),
             (mesh_outside, "outside the sidecar's folder"), (faces_past_the_end, "names faces")]
    for k, (edit, needle) in enumerate(cases):
        bad = _edit_sidecar(side, tmp_path / f"c{k}", edit)
        with pytest.raises(WorldError, match=needle):
            load_world(bad)
    # within the tolerance (a sidecar written by another tool, rounded to mm) it loads
    ok = _edit_sidecar(side, tmp_path / "ok", move(("jamb",), 0.004))
    assert load_world(ok).name == "smoke_000"


def test_names_must_be_printable(world_set, tmp_path):
    for k, name in enumerate(["a\nb", "evil\u202etxt.exe", " ", "tab\there"]):
        bad = _edit_sidecar(world_set / "smoke_000.json", tmp_path / f"n{k}", lambda d: d.__setitem__("name", name))
        refused(cli("render-grid", bad, "--out", tmp_path / f"r{k}"), "not a plain file name")
    assert not list(tmp_path.glob("r*"))


def test_success_intervals_hold_the_rate_at_every_trial_count(tmp_path):
    """Wilson intervals at 0 % and 100 % for n = 1..100 contain the rate and reach it exactly; the
    figure draws at the counts that used to fail (6, 21, 31, 38 at 100 %; 11, 22, 27 at 0 %)."""
    from gapperc.evaluate.trial_report import _success_figure
    from gapperc.stats import wilson

    for n in range(1, 101):
        assert wilson(n, n)[1] == 1.0 and wilson(0, n)[0] == 0.0
        for k in (0, n):
            lo, hi = wilson(k, n)
            assert 0.0 <= lo <= k / n <= hi <= 1.0
        lo, hi = wilson(n // 2, n)
        assert lo < n // 2 / n < hi or n == 1
    for n in (6, 11, 21, 22, 27, 31, 38):
        modes = {m: {"success_rate": r, "ci95": list(wilson(int(r * n), n))} for m, r in
                 (("stack", 0.0), ("manual", 1.0), ("auto", 1.0))}
        assert _success_figure({"modes": modes}).startswith("<img")


# -- bags --------------------------------------------------------------------------------------------
def test_damaged_packets_cost_their_message_not_the_bag(real_packets_bag, tmp_path):
    from gapperc.bags.to_grid import read_bag

    whole = read_bag([real_packets_bag])
    assert whole.summary.scans == 4 and not whole.summary.lines()

    def bad_factory_byte(k, msg):
        if k == 0:
            msg.packets[0].data = msg.packets[0].data.copy()
            msg.packets[0].data[1205] = 0x31

    def stamps(k, msg):
        if k == 1:  # all the same
            for p in msg.packets:
                p.stamp.sec, p.stamp.nanosec = msg.packets[0].stamp.sec, msg.packets[0].stamp.nanosec
        if k == 2:  # zero
            for p in msg.packets:
                p.stamp.sec = p.stamp.nanosec = 0

    for edit, needle, kept in ((bad_factory_byte, "unknown lidar model", 3), (stamps, "packet stamps", 2)):
        bag = packet_copy(real_packets_bag, tmp_path / edit.__name__, edit)
        data = read_bag([bag])
        assert data.summary.scans == kept
        assert any(needle in line for line in data.summary.lines()), data.summary.lines()
        good = [s for s in whole.scans if any(abs(s.stamp - d.stamp) < 1e-9 for d in data.scans)]
        assert len(good) == kept and all(np.array_equal(a.points, b.points) for a, b in zip(good, data.scans))
        r = cli("bag-to-grid", bag, "--out", tmp_path / f"{edit.__name__}.npz", "--no-preview")
        assert r.returncode == 0 and needle in r.stderr, r.stderr


def test_sqlite_rows_of_other_types_and_repeated_rows(tmp_path):
    from gapperc.bags.to_grid import read_bag

    bag = sqlite_drive_bag(tmp_path)
    ref = read_bag([bag])
    db = next(bag.glob("*.db3"))
    odd = tmp_path / "odd"
    shutil.copytree(bag, odd)
    con = sqlite3.connect(next(odd.glob("*.db3")))
    ids = [r[0] for r in con.execute("select m.id from messages m join topics t on m.topic_id = t.id "
                                     "where t.name = '/velodyne_points' order by m.timestamp")]
    con.execute("update messages set data = 'text, not a blob' where id = ?", (ids[1],))
    # a table of another recorder, which does not declare timestamps NOT NULL
    con.executescript("create table m2 (id INTEGER PRIMARY KEY, topic_id INTEGER, timestamp INTEGER, data BLOB);"
                      "insert into m2 select id, topic_id, timestamp, data from messages; drop table messages;"
                      "alter table m2 rename to messages;")
    con.execute("update messages set timestamp = NULL where id = ?", (ids[2],))
    con.commit()
    con.close()
    data = read_bag([odd])
    assert data.summary.scans == ref.summary.scans - 2
    assert any("2 message row(s) skipped" in line for line in data.summary.lines()), data.summary.lines()
    # every row twice: the scans are used as recorded, the repeats named, nothing divides by zero
    twice = tmp_path / "twice"
    shutil.copytree(bag, twice)
    con = sqlite3.connect(next(twice.glob("*.db3")))
    con.execute("insert into messages (topic_id, timestamp, data) select topic_id, timestamp, data from messages")
    con.commit()
    con.close()
    r = cli("bag-to-grid", twice, "--out", tmp_path / "twice.npz", "--no-preview")
    assert r.returncode == 0 and "repeat an earlier one" in r.stderr, r.stderr
    # the same bag named twice is one line
    refused(cli("bag-to-grid", bag, bag, "--out", tmp_path / "same.npz"), "named twice")
    refused(cli("bag-to-grid", bag, db, "--out", tmp_path / "same.npz"), "named twice")


def test_only_regular_bag_files_are_read(tmp_path):
    bag = sqlite_drive_bag(tmp_path)
    mixed = tmp_path / "mixed"
    shutil.copytree(bag, mixed)
    (mixed / "other.mcap").write_bytes(b"\x89MCAP0\r\n")
    refused(cli("bag-to-grid", mixed, "--out", tmp_path / "g.npz"), "both .mcap and .db3")
    fifo = tmp_path / "fifo"
    fifo.mkdir()
    os.mkfifo(fifo / "x_0.db3")
    zero = tmp_path / "zero.mcap"
    zero.symlink_to("/dev/zero")
    loop = tmp_path / "loop.mcap"
    loop.symlink_to(loop)
    for path, needle in ((fifo, "not a regular file"), (fifo / "x_0.db3", "not a regular file"),
                         (zero, "not a regular file"), (loop, "in a loop")):
        refused(cli("bag-to-grid", path, "--out", tmp_path / "g.npz"), needle)
    assert not (tmp_path / "g.npz").exists()


def test_an_unreadable_db3_leaves_no_salvage_copy(tmp_path, monkeypatch):
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "bad_0.db3").write_bytes(b"SQLite format 3\x00\x02\x00" + bytes(range(256)) * 16)  # 512 B pages
    refused(cli("bag-to-grid", bad, "--out", tmp_path / "g.npz"), "not a readable sqlite3 bag")
    assert not list(scratch.iterdir())


# -- training ----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_run_killed_in_its_final_test_leaves_no_checkpoint_without_its_card(tmp_path):
    cfg = tmp_path / "tiny.toml"
    cfg.write_text('n_steps = 20\nminibatch = 20\nepochs = 1\neval_every = 0\neval_episodes = 2\n'
                   'eval_worlds = "smoke"\ntest_worlds = "smoke"\nthreads = 1\n')
    stem = tmp_path / "gap"
    args = ["train", "gap-policy", "--out", str(stem), "--config", str(cfg), "--worlds", "smoke", "--steps", "30",
            "--envs", "2", "--workers", "1"]
    p = subprocess.Popen([sys.executable, "-m", "gapperc.cli", *args], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    state = tmp_path / "gap.run" / "state.pt"  # saved after the last iteration, before the final test
    try:
        for _ in range(6000):
            if state.exists() or p.poll() is not None:
                break
            time.sleep(0.02)
        time.sleep(0.5)
        assert p.poll() is None, "the run ended before it could be killed in its final test"
    finally:
        p.send_signal(signal.SIGKILL)
        _, err = p.communicate()
    # --steps 30 is one whole iteration of 2 x 20: the run said so
    assert "training 40 steps: 30 rounded up to whole iterations of 40 (2 environments x 20 steps)" in err
    assert not [s for s in (".pt", ".md", ".metrics.json", ".png") if stem.with_suffix(s).exists()]
    staged = tmp_path / "gap.run" / "final.pt"
    r = cli(*args, "--resume", "--test-episodes", "1")  # past the last iteration: the final test runs again
    assert r.returncode == 0, r.stderr
    assert all(stem.with_suffix(s).is_file() for s in (".pt", ".md", ".metrics.json", ".png"))
    assert not staged.exists()
    from gapperc.learn.policies import load_policy

    assert load_policy(stem.with_suffix(".pt"))[1]["info"]["steps"] == 40
    m = json.loads(stem.with_suffix(".metrics.json").read_text())
    assert {s: v["n_episodes"] for s, v in m["test"].items()} == {"gt": 1, "gt+noise": 1, "lidar": 1}


def test_config_and_checkpoint_errors_are_config_errors(tmp_path):
    from gapperc.learn.checkpoint import read_checkpoint

    with pytest.raises(ConfigError, match="no such"):
        read_checkpoint(tmp_path / "none.pt")
    with pytest.raises(ConfigError, match="not a regular file"):
        read_checkpoint(tmp_path)
    (tmp_path / "junk.pt").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(ConfigError, match="not a readable"):
        read_checkpoint(tmp_path / "junk.pt")

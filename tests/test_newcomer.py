"""What a new user ran into, each fixed: commands that say what they will do, show their progress
and name the real problem first."""
from __future__ import annotations

import csv
import json


from helpers import cli, refused, sqlite_drive_bag


def test_evaluate_policy_summarises_for_a_person_and_writes_its_episodes(untrained, tmp_path):
    args = ("evaluate-policy", untrained, "--worlds", "smoke", "--episodes", "3", "--seed", "2")
    r = cli(*args, "--out", tmp_path / "ev")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])  # the JSON stays one line on stdout
    k = sum(e["success"] for e in res["episodes"])
    assert f"success {k / 3:.1%} ({k} of 3; 95 % interval" in r.stderr
    assert "failures: " in r.stderr and "by door type: " in r.stderr
    for t in {e["door_type"] for e in res["episodes"]}:
        n = sum(e["door_type"] == t for e in res["episodes"])
        assert f"{t} {sum(e['success'] for e in res['episodes'] if e['door_type'] == t)}/{n}" in r.stderr
    with open(tmp_path / "ev" / "episodes.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(row["episode"]) for row in rows] == [0, 1, 2]
    assert [row["cause"] for row in rows] == [e["cause"] for e in res["episodes"]]
    assert json.loads((tmp_path / "ev" / "summary.json").read_text()) == res
    refused(cli(*args, "--out", tmp_path / "ev"), "--overwrite")


def test_fuse_names_a_missing_or_foreign_input_first(tmp_path):
    refused(cli("fuse", tmp_path / "nothere.npz", "--out", tmp_path / "nothere.npz"), "no such clouds file")
    js = tmp_path / "clouds.json"
    js.write_text("{}")
    r = cli("fuse", js, "--out", tmp_path / "g.npz")
    refused(r, "not a raycast-world clouds file")
    assert "allow_pickle" not in r.stderr


def test_bag_to_grid_counts_the_lidar_topic_and_names_every_output(tmp_path):
    bag = sqlite_drive_bag(tmp_path)  # 5 clouds and 5 odometry messages
    r = cli("bag-to-grid", bag, "--out", tmp_path / "g.npz", "--clouds-out", tmp_path / "pcd")
    assert r.returncode == 0, r.stderr
    assert "read 5 messages from /velodyne_points" in r.stdout
    assert f"wrote {tmp_path / 'pcd'}/ (5 PCD clouds)" in r.stdout and f"wrote {tmp_path / 'g.png'}" in r.stdout


def test_record_help_says_what_it_rolls_out():
    r = cli("record", "--help")
    assert r.returncode == 0 and "selection env" in r.stdout and "scripted gap behaviour (" not in r.stdout

"""``make bench``'s history (tools/bench_history.py) on a benchmark script of known output: runs
until two agree, keeps the better, appends the commit and load, and flags a real drop only."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

import bench_history  # noqa: E402

SCRIPT = """
import json, pathlib, sys
state = pathlib.Path(sys.argv[0]).with_suffix(".count")
k = int(state.read_text()) if state.exists() else 0
state.write_text(str(k + 1))
rate = [100.0, 150.0, 104.0, 300.0][k]
print("warming up")
print(json.dumps({"bench": "toy", "things_per_s": rate, "median_ms": 1000.0 / rate, "items": 7}))
"""


def test_a_benchmark_runs_until_two_runs_agree_and_the_better_is_kept(tmp_path):
    script = tmp_path / "bench_toy.py"
    script.write_text(SCRIPT)
    line, runs = bench_history.measure(script, [], tries=4)
    assert runs == 3  # 100, 150 (off by 50 %), 104: within 10 % of the first
    assert line["things_per_s"] == 104.0 and line["items"] == 7


def test_history_lines_carry_the_commit_and_load_and_only_a_real_drop_is_flagged(tmp_path):
    script = tmp_path / "bench_toy.py"
    script.write_text(SCRIPT)
    history = tmp_path / "history.jsonl"
    assert bench_history.main([str(script), "--history", str(history)]) == 0
    entry = json.loads(history.read_text().splitlines()[-1])
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    assert entry["commit"] == head and entry["loadavg"] >= 0 and entry["figures"]["things_per_s"] == 104.0
    then = {**entry, "commit": "0" * 40, "figures": {**entry["figures"], "things_per_s": 200.0, "median_ms": 5.0}}
    busy_then = bench_history.compare(entry, {**then, "loadavg": entry["loadavg"] + 5})
    assert [line.endswith("DROP") for line in busy_then] == [True, True]  # half the rate, twice the latency
    quiet_then = bench_history.compare(entry, {**then, "loadavg": -1.0})
    assert not any(line.endswith("DROP") for line in quiet_then)  # busier now: not the code's fault
    same = bench_history.compare(entry, {**entry, "loadavg": entry["loadavg"] + 5})
    assert not any(line.endswith("DROP") for line in same)
    # a host that took more of the CPU for other guests is busier, whatever the guest's load says
    assert entry["steal"] is None or 0.0 <= entry["steal"] <= 1.0
    stolen_now = {**entry, "steal": 0.30}
    assert not any(line.endswith("DROP") for line in bench_history.compare(stolen_now, {**then, "steal": 0.0}))
    quiet_host = bench_history.compare({**entry, "steal": 0.0}, {**then, "steal": 0.30})
    assert all(line.endswith("DROP") for line in quiet_host)


def test_the_stolen_share_is_read_from_the_kernels_counters():
    before = bench_history.cpu_ticks()
    if not Path("/proc/stat").exists():
        assert before is None
    else:
        assert before[0] > before[1] >= 0  # all ticks since boot, of which some (or none) stolen
    assert bench_history.steal_share((100, 10), (300, 60)) == 0.25

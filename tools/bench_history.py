"""``make bench``: run every ``tools/bench_*.py``, append its figures to
``results/bench/history.jsonl`` with the commit and the machine's load, and compare them with the
last committed line of the same benchmark.

Each benchmark runs until two of its runs agree within 10 % on every figure (at most ``--tries``
runs); the better of those two is kept. A figure more than 15 % worse than the committed one is
flagged when the machine is no busier than it was then: its 1-minute load average at the start no
higher, and no larger a share of its CPU time taken by the hypervisor for other guests during the
runs (Linux's steal time; a VM's load average does not show it).
Which way is better comes from the figure's name: rates and ratios up, times, latencies and
memory down; other figures are recorded and not compared.

    .venv/bin/python tools/bench_history.py [--only raycast,env] [--tries 4] [--history PATH] [BENCH.py ...]
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HISTORY = ROOT / "results" / "bench" / "history.jsonl"
AGREE = 0.10
"""Two runs agree when every compared figure is within this fraction of the other's."""
DROP = 0.15
"""A figure this much worse than the committed one is flagged."""
LOWER_BETTER = ("peak_rss", "_ms", "_s_per", "latency", "wall_s", "_mb")
HIGHER_BETTER = ("per_s", "ratio", "real_time", "speedup")
STEAL_MARGIN = 0.02
"""A steal share this much above the committed line's counts as a busier host."""


def direction(key: str) -> int:
    """+1: higher is better, -1: lower is better, 0: not compared."""
    if any(k in key for k in LOWER_BETTER):
        return -1
    if any(k in key for k in HIGHER_BETTER):
        return 1
    return 0


def figures(line: dict) -> dict[str, float]:
    """The numeric, compared figures of a benchmark's JSON line."""
    return {k: float(v) for k, v in line.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and direction(k)}


def agree(a: dict, b: dict, tol: float = AGREE) -> bool:
    fa, fb = figures(a), figures(b)
    return all(abs(fa[k] - fb[k]) <= tol * max(abs(fa[k]), abs(fb[k]), 1e-12) for k in fa.keys() & fb.keys())


def better(a: dict, b: dict) -> dict:
    """The run that wins on more of the compared figures (the first one on a tie)."""
    fa, fb = figures(a), figures(b)
    score = sum(direction(k) * ((fa[k] > fb[k]) - (fa[k] < fb[k])) for k in fa.keys() & fb.keys())
    return a if score >= 0 else b


def run_once(script: Path, args: list[str]) -> dict:
    """The last JSON line with a ``bench`` key that ``script`` prints."""
    r = subprocess.run([sys.executable, str(script), *args], capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        raise RuntimeError(f"{script.name} failed (exit {r.returncode}): {r.stderr.strip()[-500:]}")
    for line in reversed(r.stdout.strip().splitlines()):
        try:
            out = json.loads(line)
        except ValueError:
            continue
        if isinstance(out, dict) and "bench" in out:
            return out
    raise RuntimeError(f"{script.name} printed no JSON line with a 'bench' key")


def measure(script: Path, args: list[str], tries: int) -> tuple[dict, int]:
    """Runs until two agree (each new run against every earlier one); the better of the pair and
    the number of runs. Without agreement after ``tries``, the best run of all."""
    runs: list[dict] = []
    for _ in range(max(tries, 2)):
        new = run_once(script, args)
        for old in runs:
            if agree(old, new):
                return better(old, new), len(runs) + 1
        runs.append(new)
    best = runs[0]
    for r in runs[1:]:
        best = better(best, r)
    return {**best, "agreed": False}, len(runs)


def cpu_ticks() -> tuple[int, int] | None:
    """(all, stolen) CPU ticks since boot from /proc/stat, or None where there is none."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    return sum(fields[:8]), (fields[7] if len(fields) > 7 else 0)


def steal_share(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """The share of CPU time stolen between two :func:`cpu_ticks` readings (None without both)."""
    if before is None or after is None or after[0] <= before[0]:
        return None
    return (after[1] - before[1]) / (after[0] - before[0])


def busier(entry: dict, previous: dict) -> bool:
    """Whether ``entry`` ran on a busier machine than ``previous``: a higher load average, or more
    stolen time where both lines know it."""
    steal, then = entry.get("steal"), previous.get("steal")
    return entry["loadavg"] > previous["loadavg"] or (
        steal is not None and then is not None and steal > then + STEAL_MARGIN)


def committed_history(path: Path) -> list[dict]:
    """The history as committed at HEAD (empty outside git or before the first commit of it)."""
    try:
        rel = path.resolve().relative_to(ROOT)
        text = subprocess.run(["git", "show", f"HEAD:{rel}"], capture_output=True, text=True, cwd=ROOT,
                              check=True).stdout
    except (ValueError, subprocess.CalledProcessError, FileNotFoundError):
        return []
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def compare(entry: dict, previous: dict | None) -> list[str]:
    """One line a figure: now, then, the change, and DROP where it fell by more than 15 % on a
    machine no busier than then."""
    lines = []
    then = figures(previous["figures"]) if previous else {}
    quieter = previous is not None and not busier(entry, previous)
    for k, v in figures(entry["figures"]).items():
        if k not in then:
            lines.append(f"  {k}: {v:g} (no committed figure)")
            continue
        change = (v - then[k]) / max(abs(then[k]), 1e-12)
        worse = -direction(k) * change
        flag = "  DROP" if worse > DROP and quieter else ""
        lines.append(f"  {k}: {v:g} against {then[k]:g} at {previous['commit'][:8]} ({change:+.0%}){flag}")
    return lines


def git(*args: str) -> str:
    r = subprocess.run(["git", *args], capture_output=True, text=True, cwd=ROOT)
    return r.stdout.strip() if r.returncode == 0 else ""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scripts", nargs="*", type=Path, help="Benchmarks [default: every tools/bench_*.py].")
    ap.add_argument("--only", default="", help="Comma-separated names (raycast, env, ...).")
    ap.add_argument("--tries", type=int, default=4, help="Most runs of one benchmark.")
    ap.add_argument("--history", type=Path, default=HISTORY)
    a = ap.parse_args(argv)
    scripts = a.scripts or sorted(p for p in (ROOT / "tools").glob("bench_*.py") if p.name != Path(__file__).name)
    if a.only:
        names = {f"bench_{n.strip()}.py" for n in a.only.split(",")}
        scripts = [s for s in scripts if s.name in names]
    committed = committed_history(a.history)
    a.history.parent.mkdir(parents=True, exist_ok=True)
    dropped = 0
    for script in scripts:
        load, ticks = os.getloadavg()[0], cpu_ticks()
        line, runs = measure(script, [], a.tries)
        steal = steal_share(ticks, cpu_ticks())
        entry = {"bench": line["bench"], "script": script.name, "commit": git("rev-parse", "HEAD") or "unknown",
                 "dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
                 "time": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                 "loadavg": round(load, 2), "steal": None if steal is None else round(steal, 4),
                 "cpus": os.cpu_count(), "machine": platform.machine(),
                 "runs": runs, "figures": line}
        previous = next((e for e in reversed(committed) if e["bench"] == entry["bench"]), None)
        report = compare(entry, previous)
        dropped += sum(r.endswith("DROP") for r in report)
        print(f"{entry['bench']} ({runs} runs, load {load:.2f}"
              + (f", then {previous['loadavg']:.2f}" if previous else "")
              + ("" if steal is None else f"; {steal:.1%} of CPU time stolen"
                 + (f", then {previous['steal']:.1%}" if previous and previous.get("steal") is not None else ""))
              + "):")
        print("\n".join(report))
        with a.history.open("a") as f:
            f.write(json.dumps(entry) + "\n")
    print(f"appended {len(scripts)} lines to {a.history}" + (f"; {dropped} figures dropped" if dropped else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Measure a committed PPO checkpoint again, on the episodes its card names, and rewrite the test
figures of its ``STEM.metrics.json`` and ``STEM.md``: for when code downstream of the network (the
behaviour stack under a selector, a grid source) has changed since it was trained. The weights and
the training record stay as they were; the metrics gain a ``remeasured`` note of when, what and why,
after any earlier ones.

    .venv/bin/python tools/remeasure_card.py policies/STEM.pt --why "..." [--workers 2] [--sources gt+noise]
"""
from __future__ import annotations

import argparse
import datetime
import json
import subprocess
from dataclasses import replace
from pathlib import Path

from gapperc.files import write_json, write_text
from gapperc.learn.cards import METRICS_HEADING, metrics_lines
from gapperc.learn.online import MIX, OnlineConfig, measure_saved
from gapperc.learn.policies import load_policy
from gapperc.world import world_set


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("policy", type=Path)
    ap.add_argument("--why", required=True)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sources", nargs="+", choices=MIX, default=list(MIX),
                    help="grid sources to measure again; the others keep their figures")
    args = ap.parse_args()
    cfg = replace(OnlineConfig(**load_policy(args.policy)[1]["train"]), workers=args.workers)
    metrics_path, card_path = args.policy.with_suffix(".metrics.json"), args.policy.with_suffix(".md")
    metrics = json.loads(metrics_path.read_text())
    fresh = measure_saved(args.policy, cfg, world_set(cfg.test_worlds), 0, 0, 0.0, args.sources)["test"]
    test = {src: fresh.get(src, metrics["test"].get(src)) for src in MIX if src in fresh or src in metrics["test"]}
    for src, m in fresh.items():
        before = metrics["test"].get(src, {}).get("success_rate")
        print(f"{args.policy.stem} {src}: {before if before is None else f'{before:.1%}'} -> {m['success_rate']:.1%}")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    metrics["test"] = test
    earlier = metrics.get("remeasured", [])
    earlier = [earlier] if isinstance(earlier, dict) else earlier
    metrics["remeasured"] = [*earlier, {"date": datetime.date.today().isoformat(), "commit": commit,
                                        "sources": sorted(fresh), "why": args.why}]
    # the card's Metrics section: its figure lines replaced, one note per re-measure (oldest first), the rest kept
    head, _, rest = card_path.read_text().partition(METRICS_HEADING + "\n\n")
    kept = [p for p in rest.rstrip("\n").split("\n\n")[1:] if not p.startswith("Re-measured")]
    notes = [f"Re-measured on {r['date']} at commit {r['commit']} ({', '.join(r.get('sources', MIX))}): {r['why']}"
             for r in metrics["remeasured"]]
    write_json(metrics_path, metrics)
    write_text(card_path, head + METRICS_HEADING + "\n\n" + "\n\n".join(["\n".join(metrics_lines(test)), *notes, *kept])
               + "\n")


if __name__ == "__main__":
    main()

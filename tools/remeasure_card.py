"""Measure a committed PPO checkpoint again, on the episodes its card names, and rewrite the test
figures of its ``STEM.metrics.json`` and ``STEM.md``: for when code downstream of the network (the
behaviour stack under a selector, a grid source) has changed since it was trained. The weights and
the training record stay as they were; the metrics gain a ``remeasured`` note of when and why.

    .venv/bin/python tools/remeasure_card.py policies/selector_lidar.pt --why "..." [--workers 2]
"""
from __future__ import annotations

import argparse
import datetime
import json
import subprocess
from pathlib import Path

from gapperc.files import write_json, write_text
from gapperc.learn.cards import METRICS_HEADING, metrics_lines
from gapperc.learn.policies import load_policy
from gapperc.learn.policy_eval import evaluate_policy
from gapperc.world import world_set

KEYS = ("n_episodes", "success_rate", "mean_time_s", "mean_contact_steps", "failures")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("policy", type=Path)
    ap.add_argument("--why", required=True)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    _, ck = load_policy(args.policy)
    train = ck["train"]
    metrics_path, card_path = args.policy.with_suffix(".metrics.json"), args.policy.with_suffix(".md")
    metrics = json.loads(metrics_path.read_text())
    worlds = world_set(train["eval_worlds"])
    test = {}
    for src in metrics["test"]:
        res = evaluate_policy(args.policy, worlds=worlds, grid_source=src, episodes=train["eval_episodes"],
                              seed=10_000 + train["seed"], workers=args.workers)
        test[src] = {k: res[k] for k in KEYS}
        print(f"{args.policy.stem} {src}: {metrics['test'][src]['success_rate']:.1%} -> {res['success_rate']:.1%}")
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    metrics["test"] = test
    metrics["remeasured"] = {"date": datetime.date.today().isoformat(), "commit": commit, "why": args.why}
    card = card_path.read_text()
    head, _, rest = card.partition(METRICS_HEADING + "\n\n")
    tail = rest.split("\n\n", 1)[1] if "\n\n" in rest else ""
    note = f"Re-measured on {metrics['remeasured']['date']} at commit {commit}: {args.why}"
    card = head + METRICS_HEADING + "\n\n" + "\n".join(metrics_lines(test)) + "\n\n" + note + "\n" + \
        ("\n" + tail if tail.strip() and not tail.startswith("Re-measured") else "")
    write_json(metrics_path, metrics)
    write_text(card_path, card)


if __name__ == "__main__":
    main()

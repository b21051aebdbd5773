"""``evaluate-policy`` with a watchdog of any settings, for choosing them on ``val`` (the command line
takes only the named recoveries of ``sim.recovery.RECOVERIES``). Lidar grids, deterministic actions,
episode k on world k mod len(worlds) seeded from (``--seed``, k), as ``evaluate-policy`` runs them:
the defaults reproduce ``--recovery backoff`` episode for episode. Writes ``OUT/episodes.csv`` and
``OUT/summary.json``, and prints one line.

    python tools/evaluate_watchdog.py POLICY WORLDS EPISODES OUT [--worst] [--set min_command=0.1 ...]
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import fields, replace
from pathlib import Path

from gapperc.errors import ConfigError, GapperError
from gapperc.files import claim_output
from gapperc.learn.policy_eval import evaluate_policy, write_episodes
from gapperc.parallel import Backend
from gapperc.sim.conditions import Condition, suite
from gapperc.sim.recovery import RecoveryConfig
from gapperc.world import world_set

WORST = suite("robust")["worst case"]
"""The robustness suite's combined worst case."""


def recovery(settings: list[str]) -> RecoveryConfig:
    """The default watchdog with ``field=value`` settings applied (checked by RecoveryConfig)."""
    types = {f.name: type(getattr(RecoveryConfig(), f.name)) for f in fields(RecoveryConfig)}
    out = RecoveryConfig()
    for item in settings:
        name, _, value = item.partition("=")
        if name not in types:
            raise ConfigError(f"no watchdog setting {name!r}; known: {', '.join(types)}")
        out = replace(out, **{name: types[name](value)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", help="a registered model's name or a checkpoint")
    ap.add_argument("worlds", help="a world set's name or folder")
    ap.add_argument("episodes", type=int)
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=10000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--worst", action="store_true", help="under the suite's combined worst case")
    ap.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE", help="RecoveryConfig settings")
    a = ap.parse_args()
    try:
        print(run(a))
    except (GapperError, ValueError) as err:  # a bad setting, an OUT that exists, an unknown policy or set
        print(f"evaluate_watchdog: {err}", file=sys.stderr)
        sys.exit(2)


def run(a) -> str:
    rc = recovery(a.set)
    claim_output(a.out, overwrite=False, folder=True, what="OUT")
    res = evaluate_policy(a.policy, worlds=world_set(a.worlds), grid_source="lidar", episodes=a.episodes,
                          seed=a.seed, backend=Backend("local", a.workers), condition=WORST if a.worst else Condition(),
                          recovery=rc)
    write_episodes(res, a.out)
    clean = res["contact"]["clean_share_of_successes"]
    return (f"{a.worlds}{' worst case' if a.worst else ''}, {rc}: success {res['success_rate']:.1%} of {a.episodes}, "
            f"failures {res['failures']}, clean share {'-' if clean is None else f'{clean:.1%}'}")


if __name__ == "__main__":
    main()

"""How cleanly the privileged scripted gap behaviour passes: success and clean success (no more than
0.5 s touching) on the episodes ``evaluate-policy`` runs (the same worlds, seeds and starts), a
reference for what a learned policy's clean passes could be. Prints one JSON line.

    python tools/clean_reference.py val --episodes 90 [--seed 10000] [--out results/x/clean_val.json]
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from gapperc.files import write_text
from gapperc.grid import GAP_EXIT
from gapperc.learn.policy_eval import play_episode
from gapperc.sim.envs import GapBehaviourEnv
from gapperc.sim.scripted import Context, scripted_gap
from gapperc.world import world_set


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("worlds", help="a world set's name or folder")
    ap.add_argument("--episodes", type=int, default=90)
    ap.add_argument("--seed", type=int, default=10000)
    ap.add_argument("--out", help="also write the JSON line here")
    args = ap.parse_args()
    worlds = world_set(args.worlds)
    env = GapBehaviourEnv(worlds=worlds)

    def scripted(obs):
        exit_xy = np.asarray(env.world.meta.markers[GAP_EXIT])[:2]
        return scripted_gap(None, Context(env.world, env.sim.pose2d(), exit_xy))

    results = [play_episode(scripted, env, e, args.seed) for e in range(args.episodes)]
    ok = sum(r.success for r in results)
    clean = sum(r.clean for r in results)
    line = json.dumps({"worlds": args.worlds, "episodes": args.episodes, "seed": args.seed,
                       "success_rate": ok / args.episodes, "clean_success_rate": clean / args.episodes,
                       "clean_share_of_successes": clean / ok if ok else None,
                       "mean_contact_s": float(np.mean([r.contact_s for r in results]))})
    print(line)
    if args.out:
        write_text(args.out, line + "\n")


if __name__ == "__main__":
    main()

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
from gapperc.learn.policy_eval import derived_seed
from gapperc.sim.contact_log import ContactLog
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
    success, clean, contact = [], [], []
    for e in range(args.episodes):
        env.reset(seed=derived_seed(args.seed, e), options={"world_index": e % len(worlds)})
        log, done, info = ContactLog(), False, {}
        while not done:
            exit_xy = np.asarray(env.world.meta.markers[GAP_EXIT])[:2]
            _, _, term, trunc, info = env.step(scripted_gap(None, Context(env.world, env.sim.pose2d(), exit_xy)))
            log.record(env.sim)
            done = term or trunc
        stats = log.stats()
        success.append(info["success"])
        clean.append(info["success"] and stats.clean)
        contact.append(stats.contact_s)
    ok = sum(success)
    line = json.dumps({"worlds": args.worlds, "episodes": args.episodes, "seed": args.seed,
                       "success_rate": ok / args.episodes, "clean_success_rate": sum(clean) / args.episodes,
                       "clean_share_of_successes": sum(clean) / ok if ok else None,
                       "mean_contact_s": float(np.mean(contact))})
    print(line)
    if args.out:
        write_text(args.out, line + "\n")


if __name__ == "__main__":
    main()

"""Record the robot simulation's state at one step of one ``evaluate-policy`` episode, as JSON that a
test can start a :class:`~gapperc.sim.physics.RobotSim` from (``RobotSim.restore``: a contact case
that only a policy's approach reaches), with where it came from.

    python tools/record_sim_state.py gap_policy_lidar_doors_buildings --worlds val --episode 55 \\
        --step 110 --seed 10000 --grid-source lidar --out tests/data/rolled_jam.json
"""
from __future__ import annotations

import argparse
import json

from gapperc.files import write_text
from gapperc.learn.policies import load_policy
from gapperc.learn.policy_eval import derived_seed, greedy_action, make_env
from gapperc.world import world_set


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("policy", help="a gap policy checkpoint or registry name")
    ap.add_argument("--worlds", required=True)
    ap.add_argument("--episode", type=int, required=True)
    ap.add_argument("--step", type=int, required=True, help="control steps to run before recording")
    ap.add_argument("--seed", type=int, default=10000)
    ap.add_argument("--grid-source", default="lidar")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    net, _ = load_policy(args.policy, "gap_policy")
    worlds = world_set(args.worlds)
    env = make_env("gap_policy", worlds, args.grid_source)
    wi = args.episode % len(worlds)
    obs, _ = env.reset(seed=derived_seed(args.seed, args.episode), options={"world_index": wi})
    for _ in range(args.step):
        obs, *_ = env.step(greedy_action(net, obs))
    sim = env.sim
    state = {"made_by": vars(args), "worlds": args.worlds, "world_index": wi, "world": env.world.name,
             **sim.snapshot()}
    write_text(args.out, json.dumps(state, indent=1) + "\n")
    print(f"wrote {args.out}: {env.world.name} at step {args.step}, pose {sim.pose6().round(3).tolist()}")


if __name__ == "__main__":
    main()

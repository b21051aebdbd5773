"""Table I's manual mode on a world set with the lidar map fused afresh at the hand-over: at the gap
behaviour's first step the lidar source is reset (a new perception stack, its warm-up revolutions at
the robot's pose), as an ``evaluate-policy`` episode starts, and fuses on from there. Does the map
fused over the stack's approach throw the policy? The watchdog and the guard as in
``table1_handover.py``.

    .venv/bin/python results/from_scratch_view/table1_fresh_map.py POLICY TRIALS WORLDS
"""
import sys

import numpy as np
import torch

from gapperc.evaluate.trials import EvalConfig, GapGuard, WithRecovery, chooser, run_trial
from gapperc.grid import FREE
from gapperc.learn.policies import PolicyController, load_policy
from gapperc.learn.policy_eval import derived_seed
from gapperc.sim.envs import BehaviourSelectionEnv
from gapperc.sim.physics import CONTROL_DT
from gapperc.sim.recovery import recovery_preset
from gapperc.world import world_set


class FreshMap:
    """The policy, with the env's lidar source reset at its first step after each :meth:`reset`."""

    def __init__(self, inner):
        self.inner, self.env, self.on = inner, None, False

    def reset(self):
        self.on = False

    def __call__(self, obs, ctx):
        if not self.on:
            self.on = True
            env = self.env
            env.source.reset(env.world, env.sim, np.random.default_rng(0))
            obs = {**obs, "grid": (env.source.states() != FREE).astype(np.uint8)[None]}
        return self.inner(obs, ctx)


def main() -> None:
    policy, n, worlds = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    torch.set_num_threads(1)
    fresh = FreshMap(PolicyController(load_policy(policy, "gap_policy")[0]))
    cfg = EvalConfig(grid_source="lidar", worlds=worlds, trials=n, modes=("manual",), recovery="backoff")
    behaviour = GapGuard(WithRecovery(fresh, recovery_preset("backoff")), cfg.refuse_after_s, cfg.progress_m)
    fresh.env = env = BehaviourSelectionEnv(worlds=world_set(worlds), gap_behaviour=behaviour,
                                            max_steps=round(cfg.time_limit_s / CONTROL_DT) + 1,
                                            **cfg.condition.env_kwargs("lidar"))
    ok, causes = 0, {}
    for k in range(n):
        fresh.reset()
        row, _ = run_trial(env, "manual", chooser("manual"), k, derived_seed(cfg.seed, k), cfg)
        ok += row.success
        causes[row.cause] = causes.get(row.cause, 0) + 1
    print(policy, "fresh map at the hand-over", f"{ok}/{n}", causes, flush=True)


if __name__ == "__main__":
    main()

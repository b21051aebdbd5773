"""Table I's manual mode on a world set, for a gap policy whose command input is either what the env
gives it (the robot's last command, set by the behaviour stack before the hand-over) or its own last
output (zero at each trial's start): does the hand-over's command cause the gap guard's refusals?
The watchdog (``backoff``) and the guard (10 s) as ``gapperc evaluate --recovery backoff`` has them.

    .venv/bin/python results/from_scratch_view/table1_handover.py POLICY env|own TRIALS WORLDS
"""
import sys

import numpy as np
import torch

from gapperc.evaluate.trials import EvalConfig, GapGuard, WithRecovery, chooser, run_trial
from gapperc.learn.policies import PolicyController, load_policy
from gapperc.learn.policy_eval import derived_seed
from gapperc.sim.envs import BehaviourSelectionEnv
from gapperc.sim.physics import CONTROL_DT
from gapperc.sim.recovery import recovery_preset
from gapperc.world import world_set


class OwnCommand:
    """The policy with its own last output as its command input (zero after a reset)."""

    def __init__(self, inner):
        self.inner = inner
        self.reset()

    def reset(self):
        self.last = np.zeros(2, np.float32)

    def __call__(self, obs, ctx):
        a = self.inner({**obs, "command": self.last}, ctx)
        self.last = np.clip(np.asarray(a, np.float32), -1, 1)
        return a


def main() -> None:
    policy, variant, n, worlds = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    torch.set_num_threads(1)
    inner = PolicyController(load_policy(policy, "gap_policy")[0])
    cfg = EvalConfig(grid_source="lidar", worlds=worlds, trials=n, modes=("manual",), recovery="backoff")
    behaviour = GapGuard(WithRecovery(inner if variant == "env" else OwnCommand(inner), recovery_preset("backoff")),
                         cfg.refuse_after_s, cfg.progress_m)
    env = BehaviourSelectionEnv(worlds=world_set(worlds), gap_behaviour=behaviour,
                                max_steps=round(cfg.time_limit_s / CONTROL_DT) + 1, **cfg.condition.env_kwargs("lidar"))
    ok, causes = 0, {}
    for k in range(n):
        row, _ = run_trial(env, "manual", chooser("manual"), k, derived_seed(cfg.seed, k), cfg)
        ok += row.success
        causes[row.cause] = causes.get(row.cause, 0) + 1
    print(policy, variant, f"{ok}/{n}", causes, flush=True)


if __name__ == "__main__":
    main()

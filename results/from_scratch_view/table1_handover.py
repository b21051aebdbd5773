"""Table I's manual mode on a world set for a gap policy, with its inputs at the hand-over varied, to
find what throws it there. ``env``: as Table I gives them (the command input is the robot's last
command, which the behaviour stack set; the lidar map is the one fused over the stack's approach).
``own``: its own last output as the command input (zero at each trial's start). ``fresh``: the lidar
source reset at the gap behaviour's first step (a new perception stack, its warm-up revolutions at
the robot's pose), as an ``evaluate-policy`` episode starts, fusing on from there. The watchdog
(``backoff``) and the guard (10 s) as ``gapperc evaluate --recovery backoff`` has them.

    .venv/bin/python results/from_scratch_view/table1_handover.py POLICY env|own|fresh TRIALS WORLDS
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


class AtHandover:
    """The policy, its inputs varied as ``variant`` says; :meth:`reset` before each trial."""

    def __init__(self, inner, variant: str):
        self.inner, self.variant, self.env = inner, variant, None
        self.reset()

    def reset(self):
        self.last, self.started = np.zeros(2, np.float32), False

    def __call__(self, obs, ctx):
        if self.variant == "own":
            obs = {**obs, "command": self.last}
        elif self.variant == "fresh" and not self.started:
            env = self.env
            env.source.reset(env.world, env.sim, np.random.default_rng(0))
            obs = {**obs, "grid": (env.source.states() != FREE).astype(np.uint8)[None]}
        self.started = True
        a = self.inner(obs, ctx)
        self.last = np.clip(np.asarray(a, np.float32), -1, 1)
        return a


def main() -> None:
    policy, variant, n, worlds = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
    if variant not in ("env", "own", "fresh"):
        sys.exit(f"unknown variant {variant!r}: env, own or fresh")
    torch.set_num_threads(1)
    policy_at = AtHandover(PolicyController(load_policy(policy, "gap_policy")[0]), variant)
    cfg = EvalConfig(grid_source="lidar", worlds=worlds, trials=n, modes=("manual",), recovery="backoff")
    behaviour = GapGuard(WithRecovery(policy_at, recovery_preset("backoff")), cfg.refuse_after_s, cfg.progress_m)
    policy_at.env = env = BehaviourSelectionEnv(worlds=world_set(worlds), gap_behaviour=behaviour,
                                                max_steps=round(cfg.time_limit_s / CONTROL_DT) + 1,
                                                **cfg.condition.env_kwargs("lidar"))
    ok, causes = 0, {}
    for k in range(n):
        policy_at.reset()
        row, _ = run_trial(env, "manual", chooser("manual"), k, derived_seed(cfg.seed, k), cfg)
        ok += row.success
        causes[row.cause] = causes.get(row.cause, 0) + 1
    print(policy, variant, f"{ok}/{n}", causes, flush=True)


if __name__ == "__main__":
    main()

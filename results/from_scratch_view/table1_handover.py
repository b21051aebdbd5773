"""Table I manual trials on val with a gap policy, its command input as the env gives it (the robot's last
command) or as the policy's own last output (zero at each hand-over): does the hand-over cause the refusals?"""
import sys, numpy as np, torch
from gapperc.evaluate.trials import EvalConfig, GapGuard, run_trial, chooser
from gapperc.learn.policies import load_policy, PolicyController
from gapperc.learn.policy_eval import derived_seed
from gapperc.sim.envs import BehaviourSelectionEnv
from gapperc.sim.recovery import recovery_preset
from gapperc.evaluate.trials import WithRecovery
from gapperc.world import world_set
torch.set_num_threads(1)
policy, variant, n, worlds = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
net = load_policy(policy, "gap_policy")[0]
inner = PolicyController(net)

class OwnCommand:
    """The policy's command input is its own last output; zero when it (re)starts."""
    def __init__(self): self.last, self.on = np.zeros(2, np.float32), False
    def reset(self): self.last, self.on = np.zeros(2, np.float32), False
    def __call__(self, obs, ctx):
        a = inner({**obs, "command": self.last}, ctx)
        self.last = np.clip(np.asarray(a, np.float32), -1, 1)
        return a

cfg = EvalConfig(grid_source="lidar", worlds=worlds, trials=n, modes=("manual",), recovery="backoff")
beh = inner if variant == "env" else OwnCommand()
beh = WithRecovery(beh, recovery_preset("backoff"))
beh = GapGuard(beh, cfg.refuse_after_s, cfg.progress_m)
env = BehaviourSelectionEnv(worlds=world_set(worlds), gap_behaviour=beh, max_steps=round(cfg.time_limit_s / 0.1) + 1,
                            **cfg.condition.env_kwargs("lidar"))
ok, causes = 0, {}
for k in range(n):
    row, _ = run_trial(env, "manual", chooser("manual"), k, derived_seed(cfg.seed, k), cfg)
    ok += row.success; causes[row.cause] = causes.get(row.cause, 0) + 1
print(policy.split("/")[-2] if "/" in policy else policy, variant, f"{ok}/{n}", causes, flush=True)

"""The paper's networks, on one convolution trunk over the 80x80 grid.

``SelectorNet``: the supervised selector (τ head and auxiliary head). ``GapActorCritic``: the gap
behaviour's PPO policy (Gaussian [v, w]) and value. ``SelectorActorCritic``: the RL selector's PPO
policy (Bernoulli τ) and value, with the auxiliary head trained jointly (or without it, the ablation)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

ARCH = "gapperc.SelectorNet/1"
TRUNK_FEATURES = 3200
POLICY_FEATURES = 800
OBS_KEYS = ("grid", "grid_pooled", "state", "command", "goal")
"""The observation keys the policy networks read (``grid_pooled``: the trainer's pooled grids); others are left out."""


def grid_trunk() -> nn.Sequential:
    """(B, 1, 80, 80) → (B, 3200): conv 5x5/2 (16) → conv 3x3/2 (32) → conv 3x3/2 (32), ReLU each."""
    return nn.Sequential(
        nn.Conv2d(1, 16, 5, stride=2, padding=2), nn.ReLU(),
        nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(),
        nn.Flatten(),
    )


class SelectorNet(nn.Module):
    """grid (B, 1, 80, 80) in {0, 1}, state (B, 5, 7), goal (B, 2) → τ (B,) in [0, 1], aux (B, 5).

    Trunk: conv 5x5/2 (16) → conv 3x3/2 (32) → conv 3x3/2 (32), ReLU each → 3200 features.
    τ head: FC 3200→128, joined with state (35) and goal (2), FC 165→128, FC 128→1, sigmoid.
    Aux head: FC (3200 + 35 + 2)→64, FC 64→5 (its own two layers on the shared convolutions, with the
    state and goal joined like the τ head's: the goal marker says where the gap is before it is seen).
    """

    def __init__(self, width: int = 128, aux_width: int = 64):
        super().__init__()
        self.trunk = grid_trunk()
        self.grid_fc = nn.Sequential(nn.Linear(3200, width), nn.ReLU())
        self.tau_head = nn.Sequential(nn.Linear(width + 35 + 2, width), nn.ReLU(), nn.Linear(width, 1))
        self.aux_head = nn.Sequential(nn.Linear(3200 + 35 + 2, aux_width), nn.ReLU(), nn.Linear(aux_width, 5))
        self.config = {"width": width, "aux_width": aux_width}

    def forward(self, grid, state, goal):
        f = self.trunk(grid)
        extra = torch.cat([state.flatten(1), goal], dim=1)
        joined = torch.cat([self.grid_fc(f), extra], dim=1)
        return torch.sigmoid(self.tau_head(joined)).squeeze(1), self.aux_head(torch.cat([f, extra], dim=1))


def _mlp(n_in: int, width: int, n_out: int, gain: float) -> nn.Sequential:
    """Two hidden tanh layers (the PPO policies' heads), orthogonal init with ``gain`` on the output."""
    out = nn.Linear(width, n_out)
    nn.init.orthogonal_(out.weight, gain)
    nn.init.zeros_(out.bias)
    return nn.Sequential(nn.Linear(n_in, width), nn.Tanh(), nn.Linear(width, width), nn.Tanh(), out)


def policy_trunk() -> nn.Sequential:
    """(B, 1, 80, 80) → (B, 800), the PPO policies' trunk: 2x2 average pooling (0.2 m cells, the
    fraction blocked kept as grey), conv 4x4/2 (16) → conv 3x3/2 (32) → conv 3x3/2 (32), ReLU each.
    Ten times cheaper to train on a CPU than :func:`grid_trunk` (whose 5x5 convolution over the full
    80x80 grid dominates a PPO update); measured by tools/bench_train.py. The ReLUs work in place (the
    same values, one allocation fewer per layer, about a tenth off a gradient step)."""
    return nn.Sequential(
        nn.AvgPool2d(2),
        nn.Conv2d(1, 16, 4, stride=2, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(inplace=True),
        nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(inplace=True),
        nn.Flatten(),
    )


def pooled_grid(grid: torch.Tensor) -> torch.Tensor:
    """(B, 1, 80, 80) grid in {0, 1} → (B, 1, 40, 40) float, :func:`policy_trunk`'s weightless first
    step (2x2 mean), channels-last. The trainer computes it once per sample (key ``grid_pooled``)
    rather than once per epoch."""
    return F.avg_pool2d(grid.float(), 2).contiguous(memory_format=torch.channels_last)


def trunk_features(trunk: nn.Sequential, obs: dict) -> torch.Tensor:
    """:func:`policy_trunk` on ``obs["grid"]``, or on ``obs["grid_pooled"]`` (:func:`pooled_grid`)."""
    if "grid_pooled" in obs:
        return trunk[1:](obs["grid_pooled"])
    return trunk(obs["grid"].float())


class GapActorCritic(nn.Module):
    """The gap behaviour policy: grid (B, 1, 80, 80) uint8 in {0, 1} and state (B, 5, 7) → action
    mean (B, 2) (normalised [v, w], the env clips to [-1, 1]), a state-independent log std (2,), and
    the value (B,).

    Shared features: :func:`policy_trunk`, FC 800→256 ReLU, joined with the 35 state values (with
    ``command``, also the last command ``obs["command"]`` (B, 2)); then a policy and a value head of
    two 64-wide tanh layers each (stable-baselines3's MultiInputPolicy layout)."""

    kind = "gap_policy"

    def __init__(self, width: int = 256, head: int = 64, log_std_init: float = 0.0, command: bool = False):
        super().__init__()
        self.trunk = policy_trunk()
        self.grid_fc = nn.Sequential(nn.Linear(POLICY_FEATURES, width), nn.ReLU())
        n_in = width + 35 + (2 if command else 0)
        self.pi = _mlp(n_in, head, 2, 0.01)
        self.vf = _mlp(n_in, head, 1, 1.0)
        self.log_std = nn.Parameter(torch.full((2,), float(log_std_init)))
        self.command = command
        self.config = {"width": width, "head": head, "log_std_init": log_std_init}
        if command:  # absent from the checkpoints written before it, which load as they were
            self.config["command"] = True

    def features(self, obs: dict) -> torch.Tensor:
        parts = [self.grid_fc(trunk_features(self.trunk, obs)), obs["state"].flatten(1)]
        if self.command:
            parts.append(obs["command"])
        return torch.cat(parts, dim=1)

    def forward(self, obs: dict):
        """(mean (B, 2), log_std (2,), value (B,))."""
        f = self.features(obs)
        return self.pi(f), self.log_std, self.vf(f).squeeze(1)

    def dist(self, obs: dict):
        """(action distribution, value (B,), None: no auxiliary head)."""
        mean, log_std, value = self(obs)
        return torch.distributions.Normal(mean, log_std.exp()), value, None

    @staticmethod
    def log_prob(dist, action):
        return dist.log_prob(action).sum(-1)

    @staticmethod
    def entropy(dist):
        return dist.entropy().sum(-1)

    @staticmethod
    def greedy(dist):
        return dist.mean.clamp(-1, 1)


class SelectorActorCritic(nn.Module):
    """The RL selector: grid (B, 1, 80, 80), state (B, 5, 7), goal (B, 2) → a Bernoulli over τ ∈ {0, 1}
    (1 runs the gap behaviour), the value (B,) and, with ``aux``, the auxiliary regression (B, 5).

    :func:`policy_trunk`, FC 800→128, joined with state and goal, FC 165→128; a one-layer policy head
    and value head on those; the auxiliary head has two fully connected layers of its own on the shared
    convolutions (FC (800 + 37)→64, FC 64→5), as in the paper."""

    kind = "selector_rl"

    def __init__(self, width: int = 128, aux_width: int = 64, aux: bool = True):
        super().__init__()
        self.trunk = policy_trunk()
        self.grid_fc = nn.Sequential(nn.Linear(POLICY_FEATURES, width), nn.ReLU())
        self.joint = nn.Sequential(nn.Linear(width + 37, width), nn.ReLU())
        self.pi = nn.Linear(width, 1)
        self.vf = nn.Linear(width, 1)
        nn.init.orthogonal_(self.pi.weight, 0.01)
        nn.init.zeros_(self.pi.bias)
        self.aux_head = (nn.Sequential(nn.Linear(POLICY_FEATURES + 37, aux_width), nn.ReLU(), nn.Linear(aux_width, 5))
                         if aux else None)
        self.config = {"width": width, "aux_width": aux_width, "aux": aux}

    def forward(self, obs: dict):
        """(τ logit (B,), value (B,), aux (B, 5) or None)."""
        f = trunk_features(self.trunk, obs)
        extra = torch.cat([obs["state"].flatten(1), obs["goal"]], dim=1)
        h = self.joint(torch.cat([self.grid_fc(f), extra], dim=1))
        aux = self.aux_head(torch.cat([f, extra], dim=1)) if self.aux_head is not None else None
        return self.pi(h).squeeze(1), self.vf(h).squeeze(1), aux

    def dist(self, obs: dict):
        """(τ distribution, value (B,), aux (B, 5) or None)."""
        logit, value, aux = self(obs)
        return torch.distributions.Bernoulli(logits=logit), value, aux

    @staticmethod
    def log_prob(dist, action):
        return dist.log_prob(action.reshape(dist.logits.shape))

    @staticmethod
    def entropy(dist):
        return dist.entropy()

    @staticmethod
    def greedy(dist):
        return (dist.logits > 0).float()


class SupervisedSelector(nn.Module):
    """The supervised :class:`SelectorNet` behind the policies' interface, so that it is rolled out and
    measured like the RL selector: τ > 0.5 runs the gap behaviour."""

    kind = "selector_supervised"

    def __init__(self, net: SelectorNet):
        super().__init__()
        self.net = net
        self.config = net.config

    def dist(self, obs: dict):
        tau, aux = self.net(obs["grid"].float(), obs["state"], obs["goal"])
        return torch.distributions.Bernoulli(probs=tau.clamp(1e-6, 1 - 1e-6)), None, aux

    @staticmethod
    def greedy(dist):
        return (dist.probs > 0.5).float()


def with_command_input(net: GapActorCritic) -> GapActorCritic:
    """``net`` (without the command input) with it added, the heads' weights from the command zero:
    the same actions and values as ``net`` until training moves them (fine-tuning a policy to use it)."""
    wide = GapActorCritic(**{**net.config, "command": True})
    state = net.state_dict()
    for head in ("pi", "vf"):
        w = state[f"{head}.0.weight"]
        state[f"{head}.0.weight"] = torch.cat([w, w.new_zeros(w.shape[0], 2)], dim=1)
    wide.load_state_dict(state)
    return wide


POLICIES = {c.kind: c for c in (GapActorCritic, SelectorActorCritic)}
"""Policy networks by the checkpoint kind that names them."""

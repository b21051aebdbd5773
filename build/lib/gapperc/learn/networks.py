"""The selector network of the paper: convolutions over the grid shared by a τ head (with the
robot state and goal joined after the convolutions) and an auxiliary head of two fully connected
layers of its own regressing [w, m2_dist, m2_angle, m3_dist, m3_angle]."""
from __future__ import annotations

import torch
from torch import nn

ARCH = "gapperc.SelectorNet/1"


class SelectorNet(nn.Module):
    """grid (B, 1, 80, 80) in {0, 1}, state (B, 5, 7), goal (B, 2) → τ (B,) in [0, 1], aux (B, 5).

    Trunk: conv 5x5/2 (16) → conv 3x3/2 (32) → conv 3x3/2 (32), ReLU each → 3200 features.
    τ head: FC 3200→128, joined with state (35) and goal (2), FC 165→128, FC 128→1, sigmoid.
    Aux head: FC (3200 + 35 + 2)→64, FC 64→5 (its own two layers on the shared convolutions, with the
    state and goal joined like the τ head's: the goal marker says where the gap is before it is seen).
    """

    def __init__(self, width: int = 128, aux_width: int = 64):
        super().__init__()
        self.trunk = nn.Sequential(
            nn.Conv2d(1, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Flatten(),
        )
        self.grid_fc = nn.Sequential(nn.Linear(3200, width), nn.ReLU())
        self.tau_head = nn.Sequential(nn.Linear(width + 35 + 2, width), nn.ReLU(), nn.Linear(width, 1))
        self.aux_head = nn.Sequential(nn.Linear(3200 + 35 + 2, aux_width), nn.ReLU(), nn.Linear(aux_width, 5))
        self.config = {"width": width, "aux_width": aux_width}

    def forward(self, grid, state, goal):
        f = self.trunk(grid)
        extra = torch.cat([state.flatten(1), goal], dim=1)
        joined = torch.cat([self.grid_fc(f), extra], dim=1)
        return torch.sigmoid(self.tau_head(joined)).squeeze(1), self.aux_head(torch.cat([f, extra], dim=1))

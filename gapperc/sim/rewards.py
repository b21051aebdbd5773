"""The gap behaviour's reward (docs/paper.md), term by term, as a pure function."""
from __future__ import annotations

import math

from gapperc.grid import wrap_scalar

COEFFS = {"r_v": 1.5, "r_theta": -0.1, "r_a": -0.05, "r_phi": -0.75, "r_s": -0.001, "r_back": -0.25}
"""r = 1.5 r_v - 0.1 r_θ - 0.05 r_a - 0.75 r_φ - 0.001 r_s - 0.25 r_back."""


def gap_reward_terms(prev_xy, xy, yaw, target_xy, yaw_rate, roll, pitch, action, prev_action, v_x, dt=0.1) -> dict:
    """Each term of one transition.

    ``r_v``: speed towards the target over the step, m/s (displacement on the unit vector from the
    previous position to the target, / dt); ``r_theta``: |heading error| to the target, rad;
    ``r_a``: |yaw rate|, rad/s; ``r_phi``: |roll| + |pitch|, rad; ``r_s``: squared change of the
    normalised action; ``r_back``: backward speed max(0, -v_x), m/s.
    """
    px, py = float(prev_xy[0]), float(prev_xy[1])
    x, y = float(xy[0]), float(xy[1])
    tx, ty = float(target_xy[0]), float(target_xy[1])
    norm = max(math.hypot(tx - px, ty - py), 1e-9)
    bearing = math.atan2(ty - y, tx - x)
    return {
        "r_v": ((x - px) * (tx - px) + (y - py) * (ty - py)) / norm / dt,
        "r_theta": abs(wrap_scalar(bearing - float(yaw))),
        "r_a": abs(float(yaw_rate)),
        "r_phi": abs(float(roll)) + abs(float(pitch)),
        "r_s": float(sum((float(a) - float(b)) ** 2 for a, b in zip(action, prev_action))),
        "r_back": max(0.0, -float(v_x)),
    }


def gap_reward(terms: dict) -> float:
    return float(sum(COEFFS[k] * v for k, v in terms.items()))

"""The gap behaviour's reward (PAPER.md), term by term, as a pure function."""
from __future__ import annotations

import numpy as np

COEFFS = {"r_v": 1.5, "r_theta": -0.1, "r_a": -0.05, "r_phi": -0.75, "r_s": -0.001, "r_back": -0.25}
"""r = 1.5 r_v - 0.1 r_θ - 0.05 r_a - 0.75 r_φ - 0.001 r_s - 0.25 r_back."""


def gap_reward_terms(prev_xy, xy, yaw, target_xy, yaw_rate, roll, pitch, action, prev_action, v_x, dt=0.1) -> dict:
    """Each term of one transition.

    ``r_v``: speed towards the target over the step, m/s (displacement on the unit vector from the
    previous position to the target, / dt); ``r_theta``: |heading error| to the target, rad;
    ``r_a``: |yaw rate|, rad/s; ``r_phi``: |roll| + |pitch|, rad; ``r_s``: squared change of the
    normalised action; ``r_back``: backward speed max(0, -v_x), m/s.
    """
    prev_xy, xy, target_xy = np.asarray(prev_xy, float), np.asarray(xy, float), np.asarray(target_xy, float)
    to = target_xy - prev_xy
    u = to / max(np.linalg.norm(to), 1e-9)
    bearing = np.arctan2(*(target_xy - xy)[::-1])
    return {
        "r_v": float((xy - prev_xy) @ u / dt),
        "r_theta": float(abs(np.angle(np.exp(1j * (bearing - yaw))))),
        "r_a": float(abs(yaw_rate)),
        "r_phi": float(abs(roll) + abs(pitch)),
        "r_s": float(np.sum((np.asarray(action) - np.asarray(prev_action)) ** 2)),
        "r_back": float(max(0.0, -v_x)),
    }


def gap_reward(terms: dict) -> float:
    return float(sum(COEFFS[k] * v for k, v in terms.items()))

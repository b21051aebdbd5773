"""Hand-written controllers: the privileged scripted gap behaviour (demonstrations, passability
checks) and a plain go-to-goal controller (the behaviour stack's stand-in)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gapperc.grid import wrap_angle as wrap
from gapperc.world.world import World


@dataclass(frozen=True)
class Context:
    """Privileged facts a scripted behaviour may use; a learned one ignores them."""

    world: World
    pose: np.ndarray  # (3,) true x, y, yaw
    goal: np.ndarray  # (2,) map xy of the current goal


def scripted_gap(obs, ctx: Context, *, lookahead: float = 0.7, gain: float = 2.5) -> np.ndarray:
    """Pure pursuit of the gap's axis (m1 → m4): aim at the point ``lookahead`` m ahead of the
    robot's projection on the axis (closer in when far off it), turn on the spot when badly
    misaligned, slow down within 1.5 m of the wall. Stateless; normalised action [v, w]."""
    m = ctx.world.meta
    n = np.asarray(m.normal)[:2]
    c = np.asarray(m.gap_centre)[:2]
    p, yaw = ctx.pose[:2], ctx.pose[2]
    s = (p - c) @ n
    lat = (p - c) @ np.array([-n[1], n[0]])
    target = c + n * (s + max(lookahead, 0.5 * abs(lat)))
    err = wrap(np.arctan2(*(target - p)[::-1]) - yaw)
    if abs(err) > 0.5:
        return np.array([0.0, np.sign(err)])
    v = (0.35 if abs(s) < 1.5 else 0.7) * np.cos(err) ** 2
    return np.clip(np.array([v, gain * err]), -1, 1)


def go_to_goal(obs, ctx: Context, *, gain: float = 2.0) -> np.ndarray:
    """Turn towards the goal, then drive at it (no obstacle avoidance). Normalised [v, w]."""
    d = ctx.goal - ctx.pose[:2]
    err = wrap(np.arctan2(d[1], d[0]) - ctx.pose[2])
    if abs(err) > 0.6:
        return np.array([0.0, np.sign(err)])
    return np.clip(np.array([0.8 * np.cos(err) * min(1.0, np.hypot(*d)), gain * err]), -1, 1)

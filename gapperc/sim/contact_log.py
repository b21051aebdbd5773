"""How an episode touched the world: contact time, peak force, track slip and time wedged, so that
"touching the frame if it must" can be measured next to success."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gapperc.sim.physics import CONTROL_DT, RobotSim

CLEAN_CONTACT_S = 0.5
"""A success is clean when the robot touched the world for at most this long, s."""
WEDGED_SPEED = 0.02
"""Touching, commanded forward or back, and moving slower than this: wedged, m/s."""


@dataclass(frozen=True)
class ContactStats:
    """One episode's contact with walls, jambs, leaves and clutter (not the floor)."""

    contact_s: float
    """Time in steps that touched the world at any physics step, s."""
    peak_force_n: float
    """Largest total normal force of the world on the hull at the end of a step, N."""
    mean_slip: float
    """Mean over steps of the tracks' mean |commanded − ground speed|, m/s."""
    wedged_s: float
    """Time touching while commanded to move (|v_ref| > 0.1 m/s) and moving under 2 cm/s, s."""

    @property
    def clean(self) -> bool:
        return self.contact_s <= CLEAN_CONTACT_S


class ContactLog:
    """Call :meth:`record` after every step; :meth:`stats` sums the episode up."""

    def __init__(self):
        self.steps = self.touching = self.wedged = 0
        self.peak = self.slip = 0.0

    def record(self, sim: RobotSim) -> int:
        """Note this step; returns the number of contacts now."""
        n, peak, _ = sim.contact_report()
        self.steps += 1
        self.touching += sim.touched
        self.peak = max(self.peak, peak)
        self.slip += float(np.abs(sim.track_slip()).mean())
        moving = abs(float(sim.robot_state()[0])) >= WEDGED_SPEED
        self.wedged += sim.touched and abs(float(sim.ref[0])) > 0.1 and not moving
        return n

    def stats(self) -> ContactStats:
        return ContactStats(round(self.touching * CONTROL_DT, 1), round(self.peak, 1),
                            round(self.slip / max(self.steps, 1), 4), round(self.wedged * CONTROL_DT, 1))


def contact_summary(episodes) -> dict:
    """What the episodes (results or their dicts) touched: clean success (a success with at most
    0.5 s of contact) and its share of the successes, mean contact, slip and wedged time, and the
    peak force (mean of the episodes' peaks and the largest)."""
    eps = [e if isinstance(e, dict) else vars(e) for e in episodes]
    if not eps:
        return {}
    ok = sum(e["success"] for e in eps)
    clean = sum(e["clean"] for e in eps)
    mean = lambda k: float(np.mean([e[k] for e in eps]))  # noqa: E731
    return {"clean_success_rate": clean / len(eps), "clean_share_of_successes": clean / ok if ok else None,
            "mean_contact_s": mean("contact_s"), "mean_peak_force_n": mean("peak_force_n"),
            "max_peak_force_n": float(max(e["peak_force_n"] for e in eps)), "mean_slip": mean("mean_slip"),
            "mean_wedged_s": mean("wedged_s")}

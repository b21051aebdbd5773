"""The options shared by commands that run tasks in parallel or under a condition."""
from __future__ import annotations

from dataclasses import dataclass, field

from gapperc.parallel import Backend
from gapperc.sim.conditions import Condition


@dataclass(frozen=True, kw_only=True)
class Parallel:
    """A command that runs its tasks in processes or on Ray."""

    backend: Backend = field(default_factory=Backend, metadata={"flags": {"kind": "--backend"}})


@dataclass(frozen=True, kw_only=True)
class Conditioned(Parallel):
    """A command that runs episodes under one condition."""

    condition: Condition = field(default_factory=Condition)

"""The one seed derivation: child ``index`` of a run seeded ``seed``, independent of every other
child and of every other run's (numpy's ``SeedSequence``), so that a world, an episode or a trial is
a pure function of (seed, index) on any worker."""
from __future__ import annotations

import numpy as np


def child_seed(seed: int, index: int) -> int:
    """A 32-bit seed for item ``index`` of the stream ``seed``."""
    return int(np.random.SeedSequence(seed, spawn_key=(index,)).generate_state(1)[0])

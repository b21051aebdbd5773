"""A watchdog over the gap behaviour: when the robot pushes forward and does not move, it backs off
and lets the behaviour try again.

Every failure of the lidar gap policies under today's physics is a wedge: a track edge against a
jamb or a leaf, the tracks slipping for the rest of the episode. The paper's policy learned to
"reverse and retry"; this gives any gap behaviour that reflex from what the robot itself measures
(its commanded and its measured forward speed, ``state[:, 0]`` of the observation), with no contact
sensing and no knowledge of the world.
"""
from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass

import numpy as np

from gapperc.choices import Recovery as RecoveryName
from gapperc.errors import ConfigError
from gapperc.sim.conditions import pick_preset


@dataclass(frozen=True)
class RecoveryConfig:
    """When to call the robot wedged, and how to back off."""

    window_steps: int = 20
    """Control steps (0.1 s) over which forward command and forward speed are averaged."""
    min_command: float = 0.3
    """Mean normalised forward command above which the behaviour is pushing."""
    max_speed: float = 0.05
    """Mean measured forward speed, m/s, below which a push is a wedge."""
    back_steps: int = 15
    """Control steps the back-off lasts."""
    back_command: float = -0.5
    """Normalised forward command while backing off (turning stays zero)."""
    back_turn: float = 0.0
    """Normalised turn while backing off, against the behaviour's mean turn over the window (0: straight back)."""
    max_tries: int = 4
    """Back-offs per episode; after these the behaviour keeps the robot."""

    def __post_init__(self):
        if self.window_steps < 1 or self.back_steps < 1 or self.max_tries < 0:
            raise ConfigError(f"recovery needs window_steps, back_steps ≥ 1 and max_tries ≥ 0: {self}")
        if not -1.0 <= self.back_command < 0.0:
            raise ConfigError(f"recovery back_command must lie in [-1, 0), got {self.back_command}")

    def record(self) -> dict:
        return asdict(self)


RECOVERIES = {RecoveryName.none.value: None, RecoveryName.backoff.value: RecoveryConfig()}
"""Named recoveries: ``none`` (the behaviour alone) and ``backoff`` (:class:`RecoveryConfig`'s defaults)."""


def recovery_preset(name: str) -> RecoveryConfig | None:
    """The recovery named ``name`` (None for ``none``); a ConfigError names the known ones."""
    return pick_preset(RECOVERIES, name, "recovery")


class Recovery:
    """``filter(obs, action) -> action``: the behaviour's normalised [v, w] passed through, or the
    back-off's while one runs. Call :meth:`reset` at the start of every episode. When the previous
    step's command (``obs["command"]``) is not what this returned, something else drove in between
    (the behaviour stack under a selector): the watch and any back-off start over."""

    def __init__(self, config: RecoveryConfig = RecoveryConfig()):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.tries, self._left, self._back, self._sent = 0, 0, np.zeros(2, np.float32), None
        self._clear()

    def _clear(self) -> None:
        self._pushes: deque[tuple[float, float, float]] = deque(maxlen=self.config.window_steps)
        """(forward command, turn command, measured forward speed m/s) of the window's steps since the
        last back-off."""

    @property
    def backing(self) -> bool:
        """Whether the back-off still has steps to run."""
        return self._left > 0

    def filter(self, obs: dict, action: np.ndarray) -> np.ndarray:
        """The action to drive this step: ``action`` (normalised [v, w], from the behaviour on ``obs``)
        or the back-off's."""
        if self._sent is not None and "command" in obs and not np.array_equal(obs["command"], self._sent):
            self._left = 0
            self._clear()
        self._sent = self._choose(obs, action)
        return self._sent.copy()

    def _choose(self, obs: dict, action: np.ndarray) -> np.ndarray:
        c = self.config
        if not self._left:
            self._pushes.append((float(action[0]), float(action[1]), float(obs["state"][0, 0])))
            v, w, speed = np.mean(self._pushes, axis=0)
            if (self.tries == c.max_tries or len(self._pushes) < c.window_steps
                    or v <= c.min_command or speed >= c.max_speed):
                return np.clip(np.asarray(action, np.float32).reshape(2), -1, 1)
            self.tries += 1
            self._left = c.back_steps
            self._back = np.array([c.back_command, -c.back_turn * np.sign(w)], np.float32)
        self._left -= 1
        if not self._left:
            self._clear()
        return self._back


class WithRecovery:
    """A gap behaviour (``f(obs, ctx) -> [v, w]``) with the watchdog over it; :meth:`reset` at the
    start of every episode."""

    def __init__(self, behaviour, config: RecoveryConfig):
        self.behaviour, self.watchdog = behaviour, Recovery(config)

    def reset(self) -> None:
        self.watchdog.reset()
        getattr(self.behaviour, "reset", lambda: None)()

    def __call__(self, obs, ctx) -> np.ndarray:
        return self.watchdog.filter(obs, self.behaviour(obs, ctx))

"""One error class per stage, chained with ``raise ... from err``.

The CLI turns any :class:`GapperError` into one line on stderr and exit status 2.
"""
from __future__ import annotations


class GapperError(Exception):
    """Base of every error a user can cause (bad path, bad config, corrupt file)."""


class ConfigError(GapperError):
    """An impossible or unknown configuration value."""


class WorldError(GapperError):
    """A world that cannot be generated, loaded or trusted."""


class SensorError(GapperError):
    """A sensor configuration or trajectory that cannot be simulated."""


class PerceptionError(GapperError):
    """Input the perception stack refuses (for example non-finite points)."""

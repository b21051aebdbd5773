"""``models show``: one model of the registry."""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True, kw_only=True)
class ModelsShow:
    name: str = field(metadata={"argument": True})
    """A model's name, as `gapperc models` lists it."""


def models_show(a: ModelsShow) -> None:
    """Print a model's registry entry and its model card."""
    import sys

    from gapperc.learn.registry import show

    sys.stdout.write(show(a.name))

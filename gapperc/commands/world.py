"""``make-world``: procedural doorway worlds."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from gapperc.console import say
from gapperc.errors import ConfigError


@dataclass(frozen=True, kw_only=True)
class MakeWorld:
    out: Path
    """Output folder of the world set (written atomically)."""
    set_name: Optional[str] = field(default=None, metadata={"flag": "--set"})
    """Named world set: train (98), val (30), test (30), benchmark (100), building (100), corridor (100),
    train_building (98), val_building (30), train_ajar (98), val_ajar (30: leaves open 60-90°), smoke (3),
    narrow (20 impassable), sweep (18, 0.78-0.95 m)."""
    seed: int = 0
    """Seed of a custom world (or of the first of --count custom worlds)."""
    count: int = 1
    """Number of custom worlds, seeds seed..seed+count-1."""
    door_type: Optional[str] = None
    """Force a door type: plain, single, double, frame, threshold."""
    width_min: Optional[float] = None
    """Minimum gap width, m [default: DoorwayConfig.width's]."""
    width_max: Optional[float] = None
    """Maximum gap width, m [default: DoorwayConfig.width's]."""
    clutter_max: Optional[int] = None
    """Maximum number of clutter boxes [default: DoorwayConfig.clutter's]."""
    config: Optional[Path] = None
    """TOML file of DoorwayConfig keys (gapperc/world/doorway.py)."""
    overwrite: bool = False
    """Replace an existing non-empty output folder."""

    def __post_init__(self):
        if self.seed < 0 or self.count < 1:
            raise ConfigError(f"need --seed >= 0 and --count >= 1, got {self.seed} and {self.count}")
        if any(w is not None and not w > 0 for w in (self.width_min, self.width_max)):
            raise ConfigError("--width-min and --width-max must be > 0")
        if self.clutter_max is not None and self.clutter_max < 0:
            raise ConfigError(f"--clutter-max must be >= 0, got {self.clutter_max}")


def make_world(a: MakeWorld) -> None:
    """Generate doorway worlds: one PLY mesh and one JSON sidecar each, plus set.json."""
    from gapperc.config import build_config
    from gapperc.world import DoorwayConfig, make_doorway, make_world_set, save_world_set

    base = build_config(DoorwayConfig, a.config)
    over = {}
    if a.width_min is not None or a.width_max is not None:
        over["width"] = (a.width_min if a.width_min is not None else base.width[0],
                         a.width_max if a.width_max is not None else base.width[1])
    if a.clutter_max is not None:
        over["clutter"] = (min(base.clutter[0], a.clutter_max), a.clutter_max)
    cfg = build_config(DoorwayConfig, a.config, **over)
    if a.set_name is not None:
        worlds = make_world_set(a.set_name, cfg)
        info = {"set": a.set_name}
    else:
        worlds = [make_doorway(cfg, seed=a.seed + i, door_type=a.door_type) for i in range(a.count)]
        info = {"set": "custom", "seed": a.seed}
    save_world_set(worlds, a.out, info=info, overwrite=a.overwrite)
    n_imp = sum(not w.meta.passable for w in worlds)
    widths = [w.meta.width for w in worlds]
    say(f"wrote {len(worlds)} worlds to {a.out} (widths {min(widths):.3f}-{max(widths):.3f} m, {n_imp} impassable)")

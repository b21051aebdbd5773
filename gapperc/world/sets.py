"""Named world sets, each from its own seed stream: ``train`` (98, as in the paper); ``val`` (30) for
everything done while developing (training curves, choosing a run); ``test`` (30 unseen) only for
the figures reported; ``benchmark`` (100: every door type in turn, 0.80–0.85 m) for the headline
figures; ``smoke`` (3); and four beyond the paper: ``narrow`` (20 gaps of 0.70–0.77 m, too narrow
to pass), ``sweep`` (18 gaps from 0.78 to 0.95 m, evenly spaced), ``building`` (100 doorways as
buildings have them, :data:`BUILDING`) and ``corridor`` (100 of those reached down a corridor,
:data:`CORRIDOR`); for training on such doorways without touching those two, ``train_building`` (98)
and ``val_building`` (30) of :data:`TRAIN_BUILDING`, and ``train_ajar`` (98) and ``val_ajar`` (30) of
:data:`AJAR`."""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from gapperc.errors import WorldError
from gapperc.seeds import child_seed
from gapperc.world.doorway import DoorwayConfig, make_doorway
from gapperc.world.world import DOOR_TYPES, World

SETS = {
    # name: (count, seed stream, forced door types or None, forced widths (min, max) or None)
    "train": (98, 20210001, None, None),
    "test": (30, 20210002, None, None),
    "smoke": (3, 20210003, ("plain", "single", "double"), None),
    "narrow": (20, 20210004, None, (0.70, 0.77)),
    "sweep": (18, 20210005, None, (0.78, 0.95)),
    "val": (30, 20210006, None, None),
    "benchmark": (100, 20210007, tuple(DOOR_TYPES[i % len(DOOR_TYPES)] for i in range(100)), (0.80, 0.85)),
    "building": (100, 20210008, tuple(DOOR_TYPES[i % len(DOOR_TYPES)] for i in range(100)), (0.80, 0.85)),
    "corridor": (100, 20210009, tuple(DOOR_TYPES[i % len(DOOR_TYPES)] for i in range(100)), (0.80, 0.85)),
    "train_building": (98, 20210010, None, None),
    "val_building": (30, 20210011, None, None),
    "train_ajar": (98, 20210012, tuple(("single", "double")[i % 2] for i in range(98)), None),
    "val_ajar": (30, 20210013, tuple(("single", "double")[i % 2] for i in range(30)), None),
}
BUILDING = dict(leaf_angle_deg=(60.0, 150.0), side_obstacle_p=0.5, architrave_p=0.5, one_leaf_shut_p=0.5)
"""What the ``building`` set adds to the generator's doorways: leaves open only 60–150° (partly in
the way), a side wall or furniture 5–30 cm beside the opening (half of them), architraves and door
stops (half), and double doors with one leaf bolted shut (half of them)."""
CORRIDOR = {**BUILDING, "side_obstacle_p": 0.0, "one_leaf_shut_p": 0.0, "corridor_p": 1.0}
"""The ``corridor`` set: the building's leaves, architraves and door stops, and a corridor 1.8–2.4 m
wide that leads to every door at 0–90° from its normal (a separate set, so that ``building``, and
every figure measured on it, keeps its worlds)."""
TRAIN_BUILDING = {**BUILDING, "corridor_p": 0.5}
"""``train_building`` and ``val_building``: the building's features, and a corridor to half the doors
(where there is one, no side obstacle and no leaf shut)."""
AJAR = {**BUILDING, "leaf_angle_deg": (60.0, 90.0)}
"""``train_ajar`` and ``val_ajar``: the building's doors with leaves, each open leaf only 60–90° (ajar:
its free edge in the robot's path, to be pushed open), in turn single and double. A third of the
building's leaves are open this little; they are where the lidar gap policies fail most."""
SET_CONFIG = {"building": BUILDING, "corridor": CORRIDOR, "train_building": TRAIN_BUILDING,
              "val_building": TRAIN_BUILDING, "train_ajar": AJAR, "val_ajar": AJAR}
UNCERTIFIED = {"corridor": (82,), "train_building": (89,)}
"""Worlds of a set that the privileged manoeuvre (``sim.passability.certify``) does not pass, by
index: marked ``passable: false`` (a cleverer manoeuvre may pass them; ``params["uncertified"]``
says so). ``tools/certify_worlds.py SET`` finds them; a test checks every corridor world."""
EVEN_WIDTHS = {"sweep"}
"""Sets whose widths are spaced evenly over their range instead of drawn."""


def world_seed(stream: int, index: int) -> int:
    """Seed of world ``index`` of a stream: independent streams never share a world."""
    return child_seed(stream, index)


def make_world_set(name: str, config: DoorwayConfig = DoorwayConfig()) -> list[World]:
    """The named set's worlds, a pure function of its name and ``config``."""
    if name not in SETS:
        raise WorldError(f"unknown world set {name!r}; known: {', '.join(SETS)}")
    count, stream, types, widths = SETS[name]
    config = config.replace(**SET_CONFIG.get(name, {}))
    if widths is None:
        configs = [config] * count
    elif name in EVEN_WIDTHS:
        configs = [config.replace(width=(w, w)) for w in np.linspace(*widths, count)]
    else:
        configs = [config.replace(width=widths)] * count
    worlds = [
        make_doorway(cfg, seed=world_seed(stream, i), door_type=types[i] if types else None, name=f"{name}_{i:03d}")
        for i, cfg in enumerate(configs)
    ]
    for i in UNCERTIFIED.get(name, ()):
        w = worlds[i]
        worlds[i] = replace(w, meta=replace(w.meta, passable=False, params={**w.meta.params, "uncertified": True}))
    return worlds


def world_set(spec: str) -> list[World]:
    """A named set (:data:`SETS`) or, for any other ``spec``, the worlds at that path; several of
    either, comma-separated (``train,train_building``), are taken together in order."""
    from gapperc.world.io import load_worlds

    parts = [p.strip() for p in spec.split(",") if p.strip()] or [spec]
    return [w for p in parts for w in (make_world_set(p) if p in SETS else load_worlds(p))]

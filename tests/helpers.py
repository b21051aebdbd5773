"""Small hand-made worlds whose geometry the tests know exactly."""
from __future__ import annotations

from gapperc.world.doorway import _box, assemble
from gapperc.world.world import DoorwayMeta


def box_world(boxes, half: float = 8.0, reflectivity: float = 0.5):
    """An open (2 half)^2 m floor with the given ((lo), (hi)) boxes."""
    parts = [_box("floor", "floor", (-half, -half, -0.05), (half, half, 0), 0.3)]
    parts += [_box(f"b{i}", "clutter", lo, hi, reflectivity) for i, (lo, hi) in enumerate(boxes)]
    meta = DoorwayMeta((0, 0, 0), (1, 0, 0), 1.0, ((0, 0, 0),) * 4, "none", 0, True, 0.1, ((-half, -half), (half, half)))
    return assemble("boxes", parts, meta)

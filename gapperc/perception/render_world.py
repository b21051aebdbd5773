"""``gapperc render-grid``: the ground-truth grid of each world of a sidecar, mesh or world-set
folder at a pose, as PNG (robot facing up, the footprint in red)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gapperc import robot
from gapperc.errors import ConfigError
from gapperc.perception.ground_truth import ground_truth_grids


def render_world_grids(world: str | os.PathLike, out: str | os.PathLike, *, x: float | None = None,
                       y: float | None = None, yaw: float | None = None,
                       overwrite: bool = False) -> list[tuple[str, np.ndarray, Path]]:
    """Write the grid of every world at ``world`` at the pose (x, y, yaw) (each left None: the gap
    behaviour's start pose, facing the gap): ``out`` is a PNG for one world, a folder of
    ``NAME.png`` for several. Returns (world name, pose (3,), file) for each."""
    from gapperc.files import atomic_output, claim_output
    from gapperc.render import grid_image, write_png
    from gapperc.world import load_worlds, world_files

    out = Path(out)
    worlds = load_worlds(world)
    several = len(worlds) > 1
    if not several and out.suffix.lower() != ".png":
        raise ConfigError(f"--out {out}: a grid is written as PNG; name the file NAME.png")
    claim_output(out, inputs=world_files(world), overwrite=overwrite, folder=several)
    done = []
    with atomic_output(out, folder=several) as tmp:
        for w in worlds:
            start = robot.start_pose(w.meta.markers, w.meta.approach)
            pose = np.array([start[0] if x is None else x, start[1] if y is None else y,
                             start[2] if yaw is None else yaw])
            write_png(tmp / f"{w.name}.png" if several else tmp, grid_image(ground_truth_grids(w, pose[None])[0]))
            done.append((w.name, pose, out / f"{w.name}.png" if several else out))
    return done

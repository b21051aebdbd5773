"""One sha256 over the smoke worlds' simulated clouds and fused maps: the check that a refactor of
the lidar or the mapper left their output bit-identical. Each smoke world, noise none / default /
harsh, strongest and dual returns, 2 s of the default drive (seed 3, default odometry error): the
points, no-return beams and ground-truth clouds of every revolution, then the fused three-state
grids and the ground-truth grids.

    .venv/bin/python tools/hash_smoke.py      # prints {"hash": "smoke", "sha256": ...}
"""
from __future__ import annotations

import hashlib
import json

from gapperc.perception.run import fuse_scans
from gapperc.sensors import ODOMETRY_PRESETS, SensorConfig, preset
from gapperc.sensors.run import default_trajectory, raycast_world
from gapperc.world import make_world_set


def main() -> None:
    h = hashlib.sha256()
    for w in make_world_set("smoke"):
        for noise in ("none", "default", "harsh"):
            for mode in ("strongest", "dual"):
                res = raycast_world(w, default_trajectory(w), duration=2.0, sensor=SensorConfig(return_mode=mode),
                                    noise=preset(noise), odometry=ODOMETRY_PRESETS["default"], seed=3)
                for s in res.scans:
                    h.update(s.points.tobytes())
                    h.update(s.no_return.tobytes())
                    h.update(s.world.tobytes())
                fused = fuse_scans(res.scans, res.believed, true=res.trajectory, sensor=res.sensor, world=w)
                h.update(fused.states.tobytes())
                h.update(fused.gt.tobytes())
    print(json.dumps({"hash": "smoke", "sha256": h.hexdigest()}))


if __name__ == "__main__":
    main()

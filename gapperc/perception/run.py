"""``fuse`` as a library call: clouds from ``raycast-world`` (with their poses) into grids."""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from gapperc.errors import PerceptionError
from gapperc.files import atomic_output, write_json
from gapperc.grid import FREE
from gapperc.perception.ground_truth import ground_truth_grids
from gapperc.perception.mapper import PerceptionConfig, PerceptionStack
from gapperc.perception.metrics import compare, read_gap
from gapperc.sensors.mount import SensorConfig
from gapperc.sensors.scan import Scan, load_scans_npz
from gapperc.sensors.trajectory import Trajectory
from gapperc.world.world import World


@dataclass(frozen=True, eq=False)
class FusedGrids:
    """Per scan: ``times`` (T,) end of the scan, s; ``poses`` (T, 3) x, y, yaw where each grid is
    cropped (the believed pose); ``true`` (T, 3) the true pose (None where there is none: a bag);
    ``states`` (T, 80, 80) three-state and ``grids`` (T, 80, 80) policy encoding; ``gt``
    (T, 80, 80) ground truth at the true pose (None without a world)."""

    times: np.ndarray
    poses: np.ndarray
    true: np.ndarray | None
    states: np.ndarray
    grids: np.ndarray
    gt: np.ndarray | None
    metrics: list[dict] | None
    stats: dict


def fuse_scans(scans: Iterable[Scan], believed: Trajectory, *, true: Trajectory | None = None,
               sensor: SensorConfig = SensorConfig(), config: PerceptionConfig = PerceptionConfig(),
               world: World | None = None, progress=None, each=None) -> FusedGrids:
    """Run the perception stack over ``scans`` (any iterable: a bag is streamed scan by scan), cropping
    after each at the believed pose; ``each(i, scan)`` sees each scan once it is fused. With a
    ``world``, also the ground truth at the true pose (the believed one without ``true``) and the
    metrics of each grid against it."""
    stack = PerceptionStack(config, sensor)
    times, states = [], []
    for i, s in enumerate(scans):
        stack.update(s, believed)
        states.append(stack.states(believed.pose2d(np.array([s.end])))[0])
        times.append(s.end)
        if each is not None:
            each(i, s)
        if progress is not None:
            progress(1)
    if not times:
        raise PerceptionError("no scans to fuse")
    times, states = np.array(times), np.stack(states)
    pb = believed.pose2d(times)
    pt = true.pose2d(times) if true is not None else None
    gt = metrics = None
    if world is not None:
        gt = ground_truth_grids(world, pb if pt is None else pt)
        metrics = []
        for st, g, p in zip(states, gt, pb if pt is None else pt):
            m = compare(st, g)
            m["gap"] = asdict(read_gap(st == FREE, p, world.meta))
            m["gap_truth"] = asdict(read_gap(g == 0, p, world.meta))
            metrics.append(m)
    grids = (states != FREE).astype(np.uint8)
    return FusedGrids(times, pb, pt, states, grids, gt, metrics, asdict(stack.stats))


def load_clouds(path: str | os.PathLike) -> tuple[list[Scan], Trajectory, Trajectory, SensorConfig]:
    """Scans, believed and true trajectories and the sensor of a ``raycast-world`` .npz."""
    if not Path(path).is_file():
        raise PerceptionError(f"{path}: no such clouds file" if not Path(path).exists() else
                              f"{path}: not a file; the clouds are the .npz that raycast-world writes")
    try:
        scans, extra = load_scans_npz(path)
        true = Trajectory(extra["trajectory_times"], extra["trajectory_poses"])
        believed = Trajectory(extra["believed_times"], extra["believed_poses"])
        meta = json.loads(str(extra["meta_json"]))
        s = meta["sensor"]
        sensor = SensorConfig(**{**s, "mount_xyz": tuple(s["mount_xyz"])})
    except (OSError, ValueError, KeyError, TypeError, EOFError) as err:  # numpy's own text misleads here
        raise PerceptionError(f"{path}: not a raycast-world clouds file (an .npz with points, poses and the "
                              f"sensor; {type(err).__name__})") from err
    return scans, believed, true, sensor


def grids_arrays(result: FusedGrids) -> dict[str, np.ndarray]:
    """The one grids ``.npz`` layout (docs/formats.md): ``times``, ``poses``, ``states``, bit-packed
    ``grids`` (T, 80, 10), and where known ``true`` and bit-packed ``gt``."""
    arrays = dict(times=result.times, poses=result.poses, states=result.states,
                  grids=np.packbits(result.grids, axis=-1))
    if result.true is not None:
        arrays["true"] = result.true
    if result.gt is not None:
        arrays["gt"] = np.packbits(result.gt, axis=-1)
    return arrays


def save_fused(result: FusedGrids, out: str | os.PathLike) -> Path:
    """Write the grids (:func:`grids_arrays`) atomically; the metrics as strict JSON beside it."""
    out = Path(out)
    with atomic_output(out) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **grids_arrays(result))
    if result.metrics is not None:
        write_json(metrics_path(out), {"stats": result.stats, "per_scan": result.metrics})
    return out


def metrics_path(out: str | os.PathLike) -> Path:
    """Where :func:`save_fused` writes the metrics of the grids at ``out``."""
    return Path(out).with_suffix(".metrics.json")

"""``make demo``: the main job on the embedded default, end to end as far as gapperc goes."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from gapperc import robot
from gapperc.perception.ground_truth import ground_truth_grids
from gapperc.world import make_world_set, save_world_set
from gapperc.world.world import World


def run_demo(out: str | Path, *, world_set: str = "smoke", lidar_s: float = 8.0, overwrite: bool = False) -> list[Path]:
    """The demo into the folder ``out``, built under a temporary name and renamed when complete; an
    existing ``out`` is replaced only with ``overwrite`` and only if gapperc wrote it. Returns the
    files written (see :func:`_run_demo`)."""
    from gapperc.files import MARK, atomic_output, claim_output, write_text

    out = Path(out)
    if overwrite and out.is_dir() and not (out / MARK).exists() and _earlier_demo(out):
        write_text(out / MARK, "")  # a demo folder of an earlier version, which wrote no mark
    out = claim_output(out, overwrite=overwrite, folder=True, what="demo folder")
    with atomic_output(out, folder=True) as tmp:
        written = _run_demo(tmp, world_set=world_set, lidar_s=lidar_s)
    return [out / Path(p).relative_to(tmp) for p in written]


def _earlier_demo(out: Path) -> bool:
    """Whether ``out`` holds what an earlier version's demo wrote, and nothing else."""
    known = ("worlds", "gt_", "lidar_", "grids_", "preview_", "episode_", "bag_grids_", "dataset_smoke", ".")
    names = [p.name for p in out.iterdir()]
    return (out / "worlds" / "set.json").is_file() and (out / "gt_strip.png").is_file() and all(
        n.startswith(known) for n in names)


def _run_demo(out: Path, *, world_set: str, lidar_s: float) -> list[Path]:
    """World → lidar → grids → preview: generate a world set and write it; simulate ``lidar_s``
    seconds of the VLP-16 (default noise, default odometry error) driving straight at each gap and
    write the clouds; fuse them into grids with the believed poses and write grids, metrics and a
    PNG / MP4 preview of perceived next to ground truth; render the ground-truth grid at each start
    pose next to the lidar points. Returns the files written."""
    from gapperc.evaluate.preview import write_preview
    from gapperc.render import cloud_image, grid_image, strip, write_png
    from gapperc.perception.run import fuse_scans, save_fused
    from gapperc.sensors import ODOMETRY_PRESETS, preset
    from gapperc.sensors.run import default_trajectory, raycast_world, write_raycast

    out = Path(out)
    worlds = make_world_set(world_set)
    save_world_set(worlds, out / "worlds", info={"set": world_set})
    written = []
    images = []
    for w in worlds:
        pose = robot.start_pose(w.meta.markers, w.meta.approach)
        g = ground_truth_grids(w, pose[None])[0]
        img = grid_image(g)
        written.append(write_png(out / f"gt_{w.name}.png", img))
        res = raycast_world(w, default_trajectory(w), duration=lidar_s, noise=preset("default"),
                            odometry=ODOMETRY_PRESETS["default"], seed=0)
        written.append(write_raycast(res, out / f"lidar_{w.name}.npz"))
        fused = fuse_scans(res.scans, res.believed, true=res.trajectory, sensor=res.sensor, world=w)
        written.append(save_fused(fused, out / f"grids_{w.name}.npz"))
        written += write_preview(fused, out / f"preview_{w.name}")
        world_pts = np.concatenate([s.world for s in res.scans[:20]])
        images.append(strip([img, cloud_image(world_pts, pose)]))
    written.append(write_png(out / "gt_strip.png", strip(images)))
    written += _bag_round_trip(worlds[0], out)
    written.append(_smoke_dataset(out))
    return written


SMOKE_SPEC = Path(__file__).resolve().parents[2] / "datasets" / "smoke.toml"


def _smoke_dataset(out: Path) -> Path:
    """The smoke dataset (``datasets/smoke.toml``; the same spec embedded when run elsewhere)."""
    from gapperc.dataset import DatasetSpec, build_dataset, load_spec

    spec = load_spec(SMOKE_SPEC) if SMOKE_SPEC.is_file() else DatasetSpec(
        episodes=3, grid_sources=("gt", "lidar", "gt+noise"), seed=1)
    target = out / "dataset_smoke"
    build_dataset(spec, target, workers=2)
    return target / "manifest.json"


def _bag_round_trip(world: World, out: Path) -> list[Path]:
    """One episode recorded as an mcap bag, then turned back into grids by bag-to-grid."""
    from gapperc.bags.record import record_episode
    from gapperc.bags.to_grid import bag_to_grid

    bag = out / f"episode_{world.name}"
    rec = record_episode(world, bag, seconds=12.0, odometry="default", seed=0)
    res = bag_to_grid([rec.path], out / f"bag_grids_{world.name}.npz")
    return [rec.path, *res.written]

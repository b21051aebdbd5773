"""``render-grid`` and ``fuse``: ground-truth grids of a world, and lidar clouds fused into grids."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from gapperc.console import bar, say


@dataclass(frozen=True, kw_only=True)
class RenderGrid:
    world: Path = field(metadata={"argument": True})
    """World sidecar, mesh or world-set folder."""
    out: Path
    """Output PNG (one world) or folder (several)."""
    x: Optional[float] = None
    """Pose x, m [default: the gap behaviour's start pose]."""
    y: Optional[float] = None
    """Pose y, m [default: the start pose]."""
    yaw: Optional[float] = None
    """Pose yaw, rad [default: facing the gap]."""
    overwrite: bool = False
    """Replace an existing PNG, or a folder gapperc wrote."""


def render_grid(a: RenderGrid) -> None:
    """Render the ground-truth 80x80 grid of a world at a pose as a PNG."""
    from gapperc.perception.render_world import render_world_grids

    for name, pose, path in render_world_grids(a.world, a.out, x=a.x, y=a.y, yaw=a.yaw, overwrite=a.overwrite):
        say(f"{name}: pose ({pose[0]:.2f}, {pose[1]:.2f}, {pose[2]:.2f}) -> {path}")


@dataclass(frozen=True, kw_only=True)
class Fuse:
    clouds: Path = field(metadata={"argument": True})
    """Clouds .npz written by raycast-world (with its poses)."""
    out: Path
    """Output grids .npz; STEM.png / STEM.mp4 previews and STEM.metrics.json (with --world) beside it."""
    world: Optional[Path] = None
    """The world the clouds came from: adds ground truth and metrics."""
    use_true_poses: bool = False
    """Fuse with the true poses instead of the believed ones."""
    preview: bool = True
    """Write the PNG strip and MP4 preview."""
    overwrite: bool = False
    """Replace existing grids, previews and metrics."""


def fuse(a: Fuse) -> None:
    """Fuse lidar clouds into robot-centric 80x80 grids (perception stack)."""
    from gapperc.evaluate.preview import preview_paths, write_preview
    from gapperc.files import claim_outputs
    from gapperc.perception.run import fuse_scans, load_clouds, metrics_path, save_fused
    from gapperc.world import load_world, world_files

    scans, believed, true, sensor = load_clouds(a.clouds)  # a missing or foreign input is named first
    w = load_world(a.world) if a.world else None
    claim_outputs([a.out, *(preview_paths(a.out.with_suffix("")) if a.preview else ()),
                   *([metrics_path(a.out)] if a.world else ())],
                  inputs=[a.clouds] + (world_files(a.world) if a.world else []), overwrite=a.overwrite)
    with bar(total=len(scans), desc="scans", unit="scan") as b:
        res = fuse_scans(scans, true if a.use_true_poses else believed, true=true, sensor=sensor, world=w,
                         progress=b.update)
    written = [save_fused(res, a.out)]
    if a.preview:
        written += write_preview(res, a.out.with_suffix(""))
    st = res.stats
    line = (f"{len(scans)} scans fused, {st['points']:,} points, {st['rejected_non_finite']} non-finite and "
            f"{st['rejected_out_of_range']} out-of-range rejected")
    if res.metrics:
        m = res.metrics[-1]
        line += (f"; last grid: occupied IoU {m['occupied']['iou']:.3f}, unknown {m['unknown_fraction']:.1%}, "
                 f"gap {m['gap']['width_m']:.2f} m ({'open' if m['gap']['open'] else 'closed'})")
    say(line)
    for p in written:
        say(f"wrote {p}")

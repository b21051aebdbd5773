"""Previews of fused grids: a PNG strip and an MP4 of perceived next to ground truth."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from gapperc.files import atomic_output
from gapperc.grid import UNKNOWN
from gapperc.perception.run import FusedGrids
from gapperc.render import grid_image, legend, strip, titled, write_png


def frames(result: FusedGrids, scale: int = 4) -> list[np.ndarray]:
    """One BGR frame per scan: ground truth (if any) | perceived (unknown grey), each titled with
    the time since the first scan, over a legend of the colours."""
    out = []
    t0 = float(result.times[0]) if len(result.times) else 0.0
    for i in range(len(result.times)):
        t = f"t = {float(result.times[i]) - t0:.1f} s"
        imgs = [titled(grid_image(result.gt[i], scale=scale), f"ground truth, {t}")] if result.gt is not None else []
        imgs.append(titled(grid_image(result.grids[i], scale=scale, unknown=result.states[i] == UNKNOWN),
                           f"perceived, {t}"))
        img = strip(imgs)
        out.append(np.concatenate([img, legend(img.shape[1])], axis=0))
    return out


def write_preview(result: FusedGrids, stem: str | Path, *, every: int = 10, fps: float = 10.0) -> list[Path]:
    """``STEM.png`` (every ``every``-th frame stacked) and ``STEM.mp4`` (every frame)."""
    import cv2

    stem = Path(stem)
    fr = frames(result)
    png = write_png(preview_paths(stem)[0], np.concatenate(fr[::every] + ([fr[-1]] if (len(fr) - 1) % every else []),
                                                       axis=0))
    mp4 = preview_paths(stem)[1]
    h, w = fr[0].shape[:2]
    with atomic_output(mp4) as tmp:
        vw = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
        for f in fr:
            vw.write(f)
        vw.release()
        if not tmp.is_file():
            raise OSError(f"OpenCV could not write {mp4}")
    return [png, mp4]


def preview_paths(stem: str | Path) -> tuple[Path, Path]:
    """The PNG strip and MP4 :func:`write_preview` writes for ``stem``."""
    stem = Path(stem)
    return stem.with_suffix(".png"), stem.with_suffix(".mp4")

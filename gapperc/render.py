"""Pictures of grids, for every stage: robot facing up, free white, occupied black, unknown grey,
the footprint in red; PNG files written whole."""
from __future__ import annotations

import numpy as np

from gapperc import robot
from gapperc.grid import GRID_RES, GRID_SIZE, UNKNOWN


def grid_image(grid: np.ndarray, *, scale: int = 4, footprint: bool = True,
               unknown: np.ndarray | None = None) -> np.ndarray:
    """(80, 80) grid → (80*scale, 80*scale, 3) uint8 BGR image. Cells in ``unknown`` are grey."""
    import cv2

    img = np.where(np.asarray(grid)[..., None] > 0, 0, 255).astype(np.uint8).repeat(3, axis=-1)
    if unknown is not None:
        img[np.asarray(unknown, bool)] = 128
    img = cv2.resize(img, (GRID_SIZE * scale, GRID_SIZE * scale), interpolation=cv2.INTER_NEAREST)
    if footprint:
        c = GRID_SIZE * scale / 2
        hl, hw = robot.LENGTH_M / 2 / GRID_RES * scale, robot.WIDTH_M / 2 / GRID_RES * scale
        cv2.rectangle(img, (int(c - hw), int(c - hl)), (int(c + hw), int(c + hl)), (0, 0, 255), 1)
        cv2.arrowedLine(img, (int(c), int(c)), (int(c), int(c - hl)), (0, 0, 255), 1)
    return img


def strip(images: list[np.ndarray], *, gap: int = 4) -> np.ndarray:
    """Images side by side with a grey gap."""
    h = max(i.shape[0] for i in images)
    out = []
    for i, im in enumerate(images):
        if i:
            out.append(np.full((h, gap, 3), 160, np.uint8))
        out.append(np.pad(im, ((0, h - im.shape[0]), (0, 0), (0, 0))))
    return np.concatenate(out, axis=1)


def titled(img: np.ndarray, title: str, *, height: int = 18) -> np.ndarray:
    """``img`` with a white band above it holding ``title`` in black."""
    import cv2

    band = np.full((height, img.shape[1], 3), 255, np.uint8)
    cv2.putText(band, title, (3, height - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([band, img], axis=0)


def legend(width: int, *, height: int = 18) -> np.ndarray:
    """A band naming the colours of :func:`grid_image`: free, occupied, unknown and the footprint."""
    import cv2

    band = np.full((height, width, 3), 224, np.uint8)
    x = 3
    for label, colour in (("free", (255, 255, 255)), ("occupied", (0, 0, 0)), ("unknown", (128, 128, 128)),
                          ("robot", (0, 0, 255))):
        swatch = label != "robot"  # the footprint is drawn as an outline
        cv2.rectangle(band, (x, 4), (x + 10, height - 5), colour, -1 if swatch else 1)
        if swatch:
            cv2.rectangle(band, (x, 4), (x + 10, height - 5), (90, 90, 90), 1)
        cv2.putText(band, label, (x + 14, height - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        x += 14 + 8 * len(label) + 10
    return band


def cloud_image(points_world: np.ndarray, pose: np.ndarray, *, scale: int = 4, z_max: float = 2.5) -> np.ndarray:
    """Bird's-eye view of map-frame points (n, 3) in the 8 x 8 m window of the grid at ``pose`` (3,),
    oriented like :func:`grid_image`, coloured by height. (80*scale, 80*scale, 3) uint8 BGR."""
    import cv2

    x, y, yaw = pose
    d = points_world[:, :2] - [x, y]
    c, s = np.cos(yaw), np.sin(yaw)
    bx, by = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    size = GRID_SIZE * scale
    row = ((GRID_SIZE / 2 - bx / GRID_RES) * scale).astype(int)
    col = ((GRID_SIZE / 2 - by / GRID_RES) * scale).astype(int)
    ok = (row >= 0) & (row < size) & (col >= 0) & (col < size)
    img = np.full((size, size, 3), 255, np.uint8)
    hue = np.clip(points_world[ok, 2] / z_max, 0, 1)
    colours = cv2.applyColorMap((hue * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)
    img[row[ok], col[ok]] = colours
    return img


def figure_png(fig, **savefig) -> bytes:
    """A matplotlib figure as PNG bytes (no software tag, so the same figure gives the same bytes),
    the figure closed."""
    import io

    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", metadata={"Software": None}, **savefig)
    plt.close(fig)
    return buf.getvalue()


def png_bytes(img: np.ndarray) -> bytes:
    """An image (H, W, 3) uint8 BGR encoded as PNG."""
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError("OpenCV could not encode the image as PNG")
    return buf.tobytes()


def write_png(path, img: np.ndarray):
    """An image as a PNG file, written whole or not at all."""
    from gapperc.files import write_bytes

    return write_bytes(path, png_bytes(img))


def write_strip(states: np.ndarray, stem, *, every: int = 10, times: np.ndarray | None = None):
    """``STEM.png``: every ``every``-th three-state grid (T, 80, 80) side by side (unknown grey),
    each titled with its time (``times`` (T,), s, from the first), over a legend."""
    from pathlib import Path

    idx = range(0, len(states), every)
    t = np.zeros(len(states)) if times is None else np.asarray(times, float) - float(np.asarray(times)[0])
    imgs = [titled(grid_image(states[i] != 0, unknown=states[i] == UNKNOWN), f"t = {t[i]:.1f} s") for i in idx]
    img = strip(imgs)
    return [write_png(Path(stem).with_suffix(".png"), np.concatenate([img, legend(img.shape[1])], axis=0))]

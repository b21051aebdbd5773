"""How a lidar grid differs from ground truth, as a table fitted from paired grids: for every cell,
the chance that the lidar grid does not show it free, and that what it shows is unknown, given
what ground truth says around it. ``gapperc fit-noise`` counts the table from a dataset's paired
GT / lidar grids; :class:`NoiseModel` draws calibrated ``gt+noise`` grids from it.

A cell's features (each fitted, none set by hand):

- **where** it is in the robot frame, in blocks of ``BLOCK`` x ``BLOCK`` cells: the body's blind
  ring, the reach of the tilted, spinning puck and the range the lidar really covers;
- **edge class**: occupied, or free at Chebyshev distance 1, 2 or more from an occupied cell
  (edge growth, mixed pixels, pose error);
- **shadow**: an occupied cell lies on the straight line from the robot's centre to it (walls hide
  what is behind them, except through the gap);
- **age**: the episode's step, in ``STEP_EDGES`` buckets (early on, before the gimbal has swept,
  most of the grid is unknown);
- **seen**: the cell lay, at this or an earlier step of the episode, unshadowed at least
  ``reach_inner_m`` from the robot (fitted too: the radius that best explains the lidar grids)
  inside the grid: floor the body hides now stays known once it was in view, and stays unknown if
  it never was.
"""
from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gapperc.errors import ConfigError
from gapperc.grid import CELL_X, CELL_Y, FREE, GRID_CENTRE, GRID_RES, GRID_SIZE, OCCUPIED, UNKNOWN

FORMAT = "gapperc-noise-model-1"
BLOCK = 8
"""Cells per side of a spatial block (80 / 8 = 10 x 10 blocks)."""
STEP_EDGES = (0, 1, 2, 3, 5, 8, 12, 20)
"""Lower edges of the step buckets: [0, 1), [1, 2), ..., [20, ∞)."""
EDGE_CLASSES = 4
"""0 occupied; 1, 2 free at that Chebyshev distance from an occupied cell; 3 farther."""
PRIOR_WEIGHT = 10.0
"""Cells' worth of the coarser estimate (the same features but for the block) that a table entry
is shrunk towards: rare entries borrow from their neighbours in feature space."""
N_BLOCKS = (GRID_SIZE // BLOCK) ** 2
SHAPE = (N_BLOCKS, EDGE_CLASSES, 2, len(STEP_EDGES), 2)
"""(block, edge class, shadowed, step bucket, seen)."""
MEMORY_CELLS = 400
"""Side of an episode's world-frame memory of seen cells, in grid cells (40 m around its start)."""

_idx = np.arange(GRID_SIZE)
_BLOCK_OF = ((_idx[:, None] // BLOCK) * (GRID_SIZE // BLOCK) + _idx[None, :] // BLOCK).astype(np.int64)


def _parents() -> tuple[np.ndarray, ...]:
    """Ancestor tables for the shadow test: ``up[k]`` (6400,) the flat cell 2**k steps closer to
    the robot's centre along the straight line (a step: one cell length back, rounded to a cell;
    the four centre cells are their own parents)."""
    r, c = np.meshgrid(_idx - GRID_CENTRE, _idx - GRID_CENTRE, indexing="ij")
    length = np.hypot(r, c)
    back = np.where(length > 1, (length - 1) / np.maximum(length, 1e-9), 0.0)
    pr = np.clip(np.round(GRID_CENTRE + r * back - 1e-9 * np.sign(r)), 0, GRID_SIZE - 1).astype(np.intp)
    pc = np.clip(np.round(GRID_CENTRE + c * back - 1e-9 * np.sign(c)), 0, GRID_SIZE - 1).astype(np.intp)
    centre = length <= 1
    parent = np.where(centre, (r + GRID_CENTRE) * GRID_SIZE + (c + GRID_CENTRE), pr * GRID_SIZE + pc)
    up = [parent.astype(np.intp).ravel()]
    while (1 << len(up)) < 2 * GRID_SIZE:
        up.append(up[-1][up[-1]])
    return tuple(up)


_UP = _parents()


def _grow(occ: np.ndarray) -> np.ndarray:
    """``occ`` (..., 80, 80) bool dilated by one cell in the 8-neighbourhood."""
    out = occ.copy()
    out[..., 1:, :] |= occ[..., :-1, :]
    out[..., :-1, :] |= occ[..., 1:, :]
    rows = out.copy()
    out[..., :, 1:] |= rows[..., :, :-1]
    out[..., :, :-1] |= rows[..., :, 1:]
    return out


def edge_class(occ: np.ndarray) -> np.ndarray:
    """(..., 80, 80) int64 edge class of every cell of ground-truth occupancy ``occ`` (bool)."""
    d1 = _grow(occ)
    d2 = _grow(d1)
    return np.where(occ, 0, np.where(d1, 1, np.where(d2, 2, 3))).astype(np.int64)


def shadowed(occ: np.ndarray) -> np.ndarray:
    """(..., 80, 80) bool: free cells behind an occupied one, seen from the robot's centre (an
    occupied cell on the chain of cells back along the straight line to it). Pointer doubling
    over the ancestor tables: a handful of gathers, whatever the distance."""
    flat = occ.reshape(*occ.shape[:-2], -1)
    hit = flat[..., _UP[0]]
    for k in range(len(_UP) - 1):
        hit = hit | hit[..., _UP[k]]
    return hit.reshape(occ.shape) & ~occ


def step_bucket(step) -> np.ndarray:
    return np.searchsorted(STEP_EDGES, np.asarray(step), side="right") - 1


def table_index(edge: np.ndarray, shadow: np.ndarray, step, seen: np.ndarray) -> np.ndarray:
    """Flat table index (B, 80, 80) int64 from the features of B grids; ``step`` (B,)."""
    b = step_bucket(step).reshape(-1, 1, 1)
    return (((_BLOCK_OF * EDGE_CLASSES + edge) * 2 + shadow) * len(STEP_EDGES) + b) * 2 + seen


_BX, _BY = np.meshgrid(CELL_X, CELL_Y, indexing="ij")
_BXC, _BYC = _BX / GRID_RES, _BY / GRID_RES


def coherent_uniforms(length_cells: float, rng: np.random.Generator) -> np.ndarray:
    """A (MEMORY_CELLS, MEMORY_CELLS) float32 raster of uniforms on [0, 1) correlated over about
    ``length_cells`` (Gaussian white noise blurred by that sigma, standardised, through the normal
    CDF): each value is still uniform, so a cell keeps the table's chances, but neighbours and
    consecutive steps draw alike, as the lidar's map errors lie along its walls and stay put."""
    from scipy.ndimage import gaussian_filter
    from scipy.special import ndtr

    z = gaussian_filter(rng.standard_normal((MEMORY_CELLS, MEMORY_CELLS)), length_cells, mode="wrap")
    return ndtr(z / z.std()).astype(np.float32)


class SeenMemory:
    """The world-frame cells an episode's lidar has had in view (unshadowed inside ``reach``
    (80, 80) bool, robot frame), on a raster of MEMORY_CELLS square centred on the first pose;
    ``field``, where the episode draws coherently, its uniforms on the same raster."""

    def __init__(self, reach: np.ndarray, origin: np.ndarray, field: np.ndarray | None = None):
        self.reach = reach
        self.origin = np.asarray(origin, float)[:2]
        self.seen = np.zeros((MEMORY_CELLS, MEMORY_CELLS), bool)
        self.field = field
        self.uniforms: np.ndarray | None = None
        """The field under the grid of the last update (80, 80)."""

    def update(self, pose: np.ndarray, shadow: np.ndarray) -> np.ndarray:
        """Mark what is in view at ``pose`` (3,), given this grid's ``shadow`` (80, 80); returns
        (80, 80) bool: the cells of this grid seen now or before."""
        return update_memories([self], np.asarray(pose, float)[None], shadow[None])[0]


def update_memories(memories: list[SeenMemory], poses: np.ndarray, shadows: np.ndarray) -> np.ndarray:
    """:meth:`SeenMemory.update` of B memories at ``poses`` (B, 3) with ``shadows`` (B, 80, 80):
    the cells' raster indices as one batch. Returns (B, 80, 80) bool."""
    poses = np.asarray(poses, float)
    origins = np.stack([m.origin for m in memories])
    c, s = np.cos(poses[:, 2])[:, None, None], np.sin(poses[:, 2])[:, None, None]
    off = (poses[:, :2] - origins) / GRID_RES + MEMORY_CELLS // 2
    i = c * _BXC - s * _BYC + off[:, 0, None, None]
    j = s * _BXC + c * _BYC + off[:, 1, None, None]
    inside = (i >= 0) & (i < MEMORY_CELLS) & (j >= 0) & (j < MEMORY_CELLS)
    k = np.where(inside, i.astype(np.intp) * MEMORY_CELLS + j.astype(np.intp), 0)
    view = inside & ~shadows
    out = np.empty(k.shape, bool)
    for b, m in enumerate(memories):
        flat = m.seen.reshape(-1)
        flat[k[b][view[b] & m.reach]] = True
        out[b] = flat[k[b]]
        if m.field is not None:
            m.uniforms = m.field.reshape(-1)[k[b]]
    return out & inside


_DIST = np.hypot(_BX, _BY)
REACH_CANDIDATES_M = (1.0, 1.4, 1.8, 2.2, 2.6, 3.0)
"""Inner radii of the lidar's view that a fit tries."""


@dataclass(frozen=True, eq=False)
class NoiseModel:
    """``p_nonfree`` and ``p_unknown`` (SHAPE) float: the chance a cell is not free in the lidar
    grid, and that a not-free cell is unknown rather than occupied; ``reach_inner_m``, the radius
    inside which the lidar sees no floor (the body's blind zone); ``source``: what it was fitted
    from (JSON-ready)."""

    p_nonfree: np.ndarray
    p_unknown: np.ndarray
    reach_inner_m: float
    source: dict

    @functools.cached_property
    def p_unknown_abs(self) -> np.ndarray:
        """(prod(SHAPE),) the chance a cell is unknown: ``p_nonfree * p_unknown``, flat."""
        return (self.p_nonfree * self.p_unknown).ravel()

    def sample(self, index: np.ndarray, rngs: list, uniforms: list | None = None) -> np.ndarray:
        """Three-state grids (B, 80, 80) uint8 for table indices ``index`` (B, 80, 80), grid b
        drawn from ``rngs[b]`` (or read from ``uniforms[b]`` (80, 80) where that is not None): one
        uniform per cell, unknown below ``p_nonfree * p_unknown``, occupied below ``p_nonfree``,
        free above."""
        uniforms = uniforms or [None] * len(rngs)
        u = np.stack([r.random(index.shape[1:]) if f is None else f for r, f in zip(rngs, uniforms)])
        out = np.where(u < self.p_nonfree.ravel()[index], OCCUPIED, FREE).astype(np.uint8)
        out[u < self.p_unknown_abs[index]] = UNKNOWN
        return out

    def episode(self, pose: np.ndarray, coherence_m: float = 0.0,
                rng: np.random.Generator | None = None) -> "NoiseEpisode":
        """A fresh episode starting at ``pose`` (3,): its memory of seen cells empty. With
        ``coherence_m`` > 0 its draws come from one world-fixed field of uniforms correlated over
        that length (:func:`coherent_uniforms`, drawn from ``rng``), not from fresh ones each step."""
        field = coherent_uniforms(coherence_m / GRID_RES, rng) if coherence_m > 0 else None
        return NoiseEpisode(self, SeenMemory(_DIST >= self.reach_inner_m, pose, field))

    def to_json(self) -> dict:
        return {"format": FORMAT, "block": BLOCK, "step_edges": list(STEP_EDGES), "edge_classes": EDGE_CLASSES,
                "memory_cells": MEMORY_CELLS, "shape": list(SHAPE),
                "source": self.source, "reach_inner_m": self.reach_inner_m,
                "p_nonfree": np.round(self.p_nonfree, 5).ravel().tolist(),
                "p_unknown": np.round(self.p_unknown, 5).ravel().tolist()}


class NoiseEpisode:
    """One episode's draws: call :meth:`index` or :meth:`draw` once per step, in order."""

    def __init__(self, model: NoiseModel, memory: SeenMemory):
        self.model, self.memory = model, memory

    def index(self, gt: np.ndarray, pose: np.ndarray, step: int) -> np.ndarray:
        """Table index (80, 80) of ground truth ``gt`` (80, 80) at ``pose`` (3,) and ``step``."""
        return self.indices(np.asarray(gt)[None], np.asarray(pose)[None], [step])[0]

    def indices(self, gt: np.ndarray, poses: np.ndarray, steps) -> np.ndarray:
        """:meth:`index` of T consecutive steps (T, 80, 80): the shadow and edge tests as one
        batch, the memory of seen cells updated step by step in order."""
        occ = np.asarray(gt).astype(bool)
        shadow, edge = shadowed(occ), edge_class(occ)
        seen = np.stack([self.memory.update(p, sh) for p, sh in zip(poses, shadow)])
        return table_index(edge, shadow, np.asarray(steps), seen)

    def draw(self, gt: np.ndarray, pose: np.ndarray, step: int, rng: np.random.Generator) -> np.ndarray:
        """Three-state grid (80, 80) uint8 drawn for ground truth ``gt`` at ``pose`` and ``step``."""
        index = self.index(gt, pose, step)
        return self.model.sample(index[None], [rng], [self.memory.uniforms])[0]


def draw_many(episodes: list[NoiseEpisode], gt: np.ndarray, poses: np.ndarray, steps, rngs: list) -> np.ndarray:
    """:meth:`NoiseEpisode.draw` for B episodes of one model at once (B, 80, 80) (a vector
    environment's members): the same grids, the shadow, edge and table steps run as one batch."""
    occ = np.asarray(gt).astype(bool)
    shadow, edge = shadowed(occ), edge_class(occ)
    seen = update_memories([ep.memory for ep in episodes], poses, shadow)
    return episodes[0].model.sample(table_index(edge, shadow, np.asarray(steps), seen), rngs,
                                    [ep.memory.uniforms for ep in episodes])


def load_noise_model(path: str | Path) -> NoiseModel:
    """A model that ``gapperc fit-noise`` wrote; a file of another layout is a clear error."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
        layout = (d["format"], d["block"], tuple(d["step_edges"]), d["edge_classes"],
                  d["memory_cells"])
        p, q = (np.asarray(d[k], float).reshape(SHAPE) for k in ("p_nonfree", "p_unknown"))
        reach = float(d["reach_inner_m"])
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"{path}: not a gapperc noise model ({type(err).__name__}: {err})") from None
    if layout != (FORMAT, BLOCK, STEP_EDGES, EDGE_CLASSES, MEMORY_CELLS):
        raise ConfigError(f"{path}: a noise model of another layout; fit it again with `gapperc fit-noise`")
    if not all(np.isfinite(a).all() and (a >= 0).all() and (a <= 1).all() for a in (p, q)) \
            or not math.isfinite(reach) or reach < 0:
        raise ConfigError(f"{path}: probabilities outside [0, 1] or a negative reach")
    return NoiseModel(p, q, reach, d.get("source", {}))


def _counts(episodes, reach_inner_m: float):
    """Table counts over ``episodes()`` for one reach: cells, not-free cells, three-state cells
    not free, unknown ones (each (prod(SHAPE),))."""
    size = math.prod(SHAPE)
    n, nonfree, n_states, unknown = (np.zeros(size) for _ in range(4))
    model = NoiseModel(np.zeros(SHAPE), np.zeros(SHAPE), reach_inner_m, {})
    for gt, lidar, steps, poses, states in episodes():
        f = model.episode(poses[0]).indices(gt, poses, steps).ravel()
        n += np.bincount(f, minlength=size)
        nonfree += np.bincount(f, weights=np.asarray(lidar).astype(bool).ravel(), minlength=size)
        if states is not None:
            s = np.asarray(states).ravel()
            nf = s != FREE
            n_states += np.bincount(f[nf], minlength=size)
            unknown += np.bincount(f[nf], weights=(s[nf] == UNKNOWN), minlength=size)
    return n, nonfree, n_states, unknown


def fit_noise_model(episodes, source: dict, reach_candidates_m=REACH_CANDIDATES_M) -> NoiseModel:
    """Fit the table from paired grids. ``episodes()`` returns a fresh iterator of episodes, each
    ``(gt, lidar, steps, poses, states)``: ground truth and binary lidar grids (T, 80, 80)
    (nonzero: not free), steps (T,), true poses (T, 3) in step order, and the lidar's three states
    (T, 80, 80) or None. Every candidate reach is counted (one pass each); the fit keeps the one
    whose draws disagree least with the lidar grids it was fitted on (that expectation follows from
    the counts alone)."""
    best = None
    tried = {}
    for r in reach_candidates_m:
        n, nonfree, n_states, unknown = _counts(episodes, r)
        if not n.sum():
            raise ConfigError("no grids to fit the noise model from")
        p = _shrunk(nonfree, n).ravel()
        tried[f"{r:g}"] = float(((nonfree * (1 - p) + (n - nonfree) * p).sum()) / n.sum())
        if best is None or tried[f"{r:g}"] < best[0]:
            best = (tried[f"{r:g}"], r, p.reshape(SHAPE), n, n_states, unknown)
    disagreement, r, p, n, n_states, unknown = best
    q = _shrunk(unknown, n_states) if n_states.sum() else np.zeros(SHAPE)
    return NoiseModel(p, q, r, {**source, "cells": int(n.sum()), "states_fitted": bool(n_states.sum()),
                                "expected_disagreement_by_reach_m": tried,
                                "expected_disagreement": disagreement})


def _shrunk(k: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Each entry's rate k / n shrunk towards that of its features without the block."""
    k, n = k.reshape(SHAPE), n.reshape(SHAPE)
    overall = k.sum() / n.sum()
    coarse_n, coarse_k = n.sum(axis=0), k.sum(axis=0)
    coarse = (coarse_k + overall) / (coarse_n + 1)
    return (k + PRIOR_WEIGHT * coarse) / (n + PRIOR_WEIGHT)


@functools.cache
def default_noise_model() -> NoiseModel:
    """The model shipped with gapperc (fitted on the train doorways; see its ``source``)."""
    return load_noise_model(Path(__file__).with_name("noise_model.json"))

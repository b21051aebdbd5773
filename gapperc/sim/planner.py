"""Hybrid A* for a skid-steer robot over robot-centric grids, and a plain grid A* to compare with.

Grids follow docs/design.md (80 x 80, 0.1 m, robot at the centre); plans are in ``base_link``
(x forward, y left). A pose is free when the robot's 1.40 x 0.78 m rectangle grown by ``margin`` on
every side overlaps no occupied (or unknown) cell, cells taken as full 0.1 m squares (exact
separating-axis test, vectorised over candidate poses). Motion primitives: arcs forward and backward at
three curvatures and turns on the spot (the Titan turns in place). The heuristic is the 2D
distance to the goal on the grid eroded by the robot's half width, computed once per plan.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import cv2
import numpy as np

from gapperc import robot
from gapperc.grid import GRID_CENTRE, GRID_RES, GRID_SIZE, cell_of

HEADING_BINS = 36
"""Heading resolution of the closed set (10°)."""
CLOSED_CELL = 0.15
"""Position resolution of the closed set, m."""


@dataclass(frozen=True)
class PlannerConfig:
    margin: float = 0.05
    """Clearance the robot keeps on every side, m (> 0: never plans into contact)."""
    step: float = 0.2
    """Arc length of one motion primitive, m."""
    curvatures: tuple[float, ...] = (-1.5, 0.0, 1.5)
    """Arc curvatures, 1/m."""
    turn_step: float = math.radians(15)
    """Heading change of a turn on the spot, rad."""
    reverse_cost: float = 2.0
    """Multiplier of the length of backward motion."""
    turn_cost: float = 0.3
    """Cost of a turn on the spot, per rad (as metres)."""
    goal_tolerance: float = 0.3
    max_expansions: int = 20000
    unknown_cost: float = 0.1
    """Extra cost per metre driven with the robot's centre on an unknown cell: unknown space is
    traversable at a cost, never an obstacle (costmap_2d's ``allow_unknown``)."""


class Footprint:
    """The robot rectangle (grown by ``margin``) against grid cells taken as full 0.1 m squares:
    exact by the separating-axis test on the two rectangles' four edge normals."""

    def __init__(self, margin: float):
        self.hl, self.hw = robot.LENGTH_M / 2 + margin, robot.WIDTH_M / 2 + margin
        r = int(math.ceil(math.hypot(self.hl, self.hw) / GRID_RES)) + 1
        dr, dc = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
        near = np.hypot(dr, dc) * GRID_RES <= math.hypot(self.hl, self.hw) + 2 * GRID_RES  # cells that can touch
        self.dr, self.dc = dr[near], dc[near]

    def collides(self, occ: np.ndarray, x, y, th, clearance: np.ndarray | None = None) -> np.ndarray:
        """(n,) whether poses (n,) in base_link overlap an occupied cell (or leave the grid).
        ``clearance`` (80, 80): :func:`clearance` of ``occ``, to settle most poses without the exact test."""
        x, y, th = np.atleast_1d(x).astype(float), np.atleast_1d(y).astype(float), np.atleast_1d(th).astype(float)
        if clearance is not None:
            rr, cc = cell_of(x, y)
            ri, ci = np.round(rr).astype(int), np.round(cc).astype(int)
            inside = (ri >= 0) & (ri < GRID_SIZE) & (ci >= 0) & (ci < GRID_SIZE)
            last = GRID_SIZE - 1
            d = np.where(inside, clearance[np.clip(ri, 0, last), np.clip(ci, 0, last)], -1.0) - GRID_RES * 0.71
            sure_free = d > math.hypot(self.hl, self.hw)
            sure_hit = (d + 2 * GRID_RES * 0.71 < self.hw) | ~inside
            out = sure_hit.copy()
            todo = ~sure_free & ~sure_hit
            if todo.any():
                out[todo] = self.collides(occ, x[todo], y[todo], th[todo])
            return out
        rr, cc = cell_of(x, y)
        ri = np.round(rr).astype(int)[:, None] + self.dr[None]
        ci = np.round(cc).astype(int)[:, None] + self.dc[None]
        dx = (GRID_CENTRE - ri) * GRID_RES - x[:, None]
        dy = (GRID_CENTRE - ci) * GRID_RES - y[:, None]
        c, s = np.abs(np.cos(th))[:, None], np.abs(np.sin(th))[:, None]
        cs, sn = np.cos(th)[:, None], np.sin(th)[:, None]
        u, v = cs * dx + sn * dy, -sn * dx + cs * dy
        half = GRID_RES / 2
        overlap = ((np.abs(u) < self.hl + half * (c + s)) & (np.abs(v) < self.hw + half * (c + s))
                   & (np.abs(dx) < half + self.hl * c + self.hw * s) & (np.abs(dy) < half + self.hl * s + self.hw * c))
        off = (ri < 0) | (ri >= GRID_SIZE) | (ci < 0) | (ci >= GRID_SIZE)
        hit = np.ones(ri.shape, bool)
        ok = ~off
        hit[ok] = occ[ri[ok], ci[ok]] > 0
        return (hit & overlap).any(axis=1)


def _nearest_cell(x, y) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) int indices of the cells under base_link points ``x``, ``y``, clamped to the grid."""
    r, c = cell_of(x, y)
    last = GRID_SIZE - 1
    return np.clip(np.round(r).astype(int), 0, last), np.clip(np.round(c).astype(int), 0, last)


def clearance(occ: np.ndarray) -> np.ndarray:
    """(80, 80) distance (m) from each cell centre to the nearest edge of an occupied cell or of the
    grid (the grid's border counts as blocked)."""
    free = np.pad((occ == 0).astype(np.uint8), 1)
    return (cv2.distanceTransform(free, cv2.DIST_L2, 5)[1:-1, 1:-1] - 0.5) * GRID_RES


def _grid_graph():
    """The 8-connected 80 x 80 grid as edge lists (i, j, length in m), built once."""
    idx = np.arange(GRID_SIZE * GRID_SIZE).reshape(GRID_SIZE, GRID_SIZE)
    src, dst, w = [], [], []
    for dr, dc, length in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2))):
        rows = slice(0, GRID_SIZE - dr)
        cols = slice(max(0, -dc), GRID_SIZE - max(0, dc))
        a = idx[rows, cols]
        b = idx[dr:dr + a.shape[0], max(0, dc):max(0, dc) + a.shape[1]]
        src.append(a.ravel())
        dst.append(b.ravel())
        w.append(np.full(a.size, length * GRID_RES))
    return np.concatenate(src), np.concatenate(dst), np.concatenate(w)


_GRAPH = _grid_graph()


def distance_heuristic(occ: np.ndarray, goal_xy, erode: float) -> np.ndarray:
    """(80, 80) shortest 8-connected distance (m) from each cell to the goal over cells at least
    ``erode`` from any obstacle edge; inf where unreachable (scipy's Dijkstra)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    ok = clearance(occ) >= erode
    gr, gc = (int(round(float(v))) for v in cell_of(*goal_xy))
    out = np.full(occ.shape, np.inf)
    if not (0 <= gr < GRID_SIZE and 0 <= gc < GRID_SIZE):
        return out
    ok[gr, gc] = True
    src, dst, w = _GRAPH
    flat = ok.ravel()
    keep = flat[src] & flat[dst]
    n = GRID_SIZE * GRID_SIZE
    graph = csr_matrix((w[keep], (src[keep], dst[keep])), shape=(n, n))
    d = dijkstra(graph, directed=False, indices=gr * GRID_SIZE + gc)
    return d.reshape(occ.shape)


def grid_astar(occ: np.ndarray, start_xy, goal_xy, erode: float) -> float:
    """Length (m) of the plain 8-connected grid A* path on the eroded grid (the baseline planner)."""
    return float(distance_heuristic(occ, goal_xy, erode)[tuple(int(round(float(v))) for v in cell_of(*start_xy))])


@dataclass(frozen=True)
class Plan:
    poses: np.ndarray  # (n, 3) x, y, theta in base_link; empty when no path
    cost: float
    expansions: int

    @property
    def found(self) -> bool:
        return len(self.poses) > 0


class HybridAStar:
    def __init__(self, config: PlannerConfig = PlannerConfig()):
        self.cfg = config
        self.footprint = Footprint(config.margin)
        prims = []
        for direction in (1.0, -1.0):
            for k in config.curvatures:
                prims.append((direction * config.step, k, config.step * (1 if direction > 0 else config.reverse_cost)))
        self.prims = prims

    @staticmethod
    def _arc(x, y, th, ds, k):
        if k == 0:
            return x + ds * math.cos(th), y + ds * math.sin(th), th
        t2 = th + ds * k
        return x + (math.sin(t2) - math.sin(th)) / k, y - (math.cos(t2) - math.cos(th)) / k, t2

    def _successors(self, x, y, th):
        """All children of a pose, (n,) arrays x, y, theta, cost, and the midpoints of their motion
        (also checked for collision, so an arc cannot clip a corner between its ends)."""
        ends, mids, cs = [], [], []
        for ds, k, cost in self.prims:
            ends.append(self._arc(x, y, th, ds, k))
            mids.append(self._arc(x, y, th, ds / 2, k))
            cs.append(cost)
        for sgn in (1, -1):
            ends.append((x, y, th + sgn * self.cfg.turn_step))
            mids.append((x, y, th + sgn * self.cfg.turn_step / 2))
            cs.append(self.cfg.turn_cost * self.cfg.turn_step)
        e, m = np.array(ends), np.array(mids)
        return e[:, 0], e[:, 1], e[:, 2], np.array(cs), m

    def plan(self, occ: np.ndarray, goal_xy, start=(0.0, 0.0, 0.0), unknown: np.ndarray | None = None) -> Plan:
        """A contact-free path from ``start`` to within ``goal_tolerance`` of ``goal_xy`` over the
        binary grid ``occ`` (80, 80: non-zero is blocked). ``unknown`` (80, 80) bool: cells that
        cost ``unknown_cost`` per metre to cross (an admissible heuristic still, as it ignores them)."""
        cfg = self.cfg
        occ = np.asarray(occ)
        unknown = None if unknown is None or not cfg.unknown_cost else np.asarray(unknown, bool)
        # the robot's centre keeps at least its half width from every obstacle edge: admissible
        h = distance_heuristic(occ, goal_xy, robot.WIDTH_M / 2 + cfg.margin - 1e-6)
        clear = clearance(occ)

        def heur(x, y):
            r, c = _nearest_cell(x, y)
            slack = cfg.goal_tolerance + GRID_RES * 0.71  # h is from cell centres to the goal cell
            return np.maximum(h[r, c] - slack,
                              np.hypot(np.asarray(x) - goal_xy[0], np.asarray(y) - goal_xy[1]) - cfg.goal_tolerance)

        sx, sy, sth = start
        if self.footprint.collides(occ, sx, sy, sth)[0] or not np.isfinite(heur(sx, sy)):
            return Plan(np.zeros((0, 3)), math.inf, 0)

        def key(x, y, th):
            return (int(math.floor(x / CLOSED_CELL)), int(math.floor(y / CLOSED_CELL)),
                    int(round(th / (2 * math.pi) * HEADING_BINS)) % HEADING_BINS)

        open_ = [(float(heur(sx, sy)), 0.0, (sx, sy, sth), None)]
        parents, closed = {}, set()
        n = 0
        while open_ and n < cfg.max_expansions:
            f, g, pose, parent = heapq.heappop(open_)
            k = key(*pose)
            if k in closed:
                continue
            closed.add(k)
            parents[k] = (pose, parent)
            n += 1
            if math.hypot(pose[0] - goal_xy[0], pose[1] - goal_xy[1]) < cfg.goal_tolerance:
                path = []
                while k is not None:
                    p, k = parents[k]
                    path.append(p)
                return Plan(np.array(path[::-1]), g, n)
            xs, ys, ts, cs, mid = self._successors(*pose)
            n_c = len(xs)
            both = self.footprint.collides(occ, np.r_[xs, mid[:, 0]], np.r_[ys, mid[:, 1]], np.r_[ts, mid[:, 2]], clear)
            free = ~(both[:n_c] | both[n_c:])
            if unknown is not None:
                cs = cs + cfg.unknown_cost * cfg.step * unknown[_nearest_cell(xs, ys)]
            hs = heur(xs, ys)
            for i in np.flatnonzero(free & np.isfinite(hs)):
                child = (float(xs[i]), float(ys[i]), float(ts[i]))
                ck = key(*child)
                if ck not in closed:
                    heapq.heappush(open_, (g + cs[i] + float(hs[i]), g + cs[i], child, k))
        return Plan(np.zeros((0, 3)), math.inf, n)

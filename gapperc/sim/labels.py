"""Geometry the environments and datasets label with: marker polar coordinates, start poses."""
from __future__ import annotations

import numpy as np

from gapperc import robot
from gapperc.grid import GAP_EXIT, GRID_RES, GRID_SIZE, wrap_angle
from gapperc.perception.ground_truth import ground_truth_grids
from gapperc.world.world import World


def polar(pose: np.ndarray, point: np.ndarray) -> np.ndarray:
    """[distance, angle] of a map point (2+,) in base_link at ``pose`` (x, y, yaw)."""
    d = np.asarray(point)[:2] - pose[:2]
    return np.array([np.hypot(*d), wrap_angle(np.arctan2(d[1], d[0]) - pose[2])], np.float32)


def aux_labels(world: World, pose: np.ndarray) -> np.ndarray:
    """The auxiliary labels (5,) float32: [w, m2_dist, m2_angle, m3_dist, m3_angle]."""
    m = np.asarray(world.meta.markers)
    return np.concatenate([[world.meta.width], polar(pose, m[1]), polar(pose, m[2])]).astype(np.float32)


def reached(world: World, pose: np.ndarray, marker: int) -> bool:
    """Whether the robot at ``pose`` (x, y, ...) is within reach of marker ``marker`` (0..3 = m1..m4)."""
    d = np.asarray(pose)[:2] - np.asarray(world.meta.markers[marker])[:2]
    return float(np.hypot(*d)) < robot.MARKER_REACH_M


def wall_depth(world: World, xy: np.ndarray) -> np.ndarray:
    """Signed distance (m) of map points ``xy`` (..., 2) past the wall's mid-plane, along the
    direction of travel (negative before it)."""
    m = world.meta
    return (np.asarray(xy)[..., :2] - np.asarray(m.gap_centre)[:2]) @ np.asarray(m.normal)[:2]


def through_gap(world: World, pose: np.ndarray) -> bool:
    """Whether the robot's whole footprint at ``pose`` (3,) lies past the wall's exit face."""
    return bool(wall_depth(world, robot.footprint_corners(pose)).min() > world.meta.wall_thickness / 2)


def in_wall(world: World, pose: np.ndarray) -> bool:
    """Whether part of the robot's footprint at ``pose`` (3,) lies within the wall's slab."""
    depth, half = wall_depth(world, robot.footprint_corners(pose)), world.meta.wall_thickness / 2
    return bool(depth.min() < half and depth.max() > -half)


def passed_gap(world: World, pose: np.ndarray) -> bool:
    """The gap behaviour's success: the exit marker (world m3) reached with the whole footprint past the wall."""
    return reached(world, pose, GAP_EXIT) and through_gap(world, pose)


def footprint_free(world: World, pose: np.ndarray) -> bool:
    """Whether the robot's footprint at ``pose`` lies on free ground-truth cells."""
    g = ground_truth_grids(world, np.asarray(pose, float)[None])[0]
    half_l, half_w = int(np.ceil(robot.LENGTH_M / 2 / GRID_RES)) + 1, int(np.ceil(robot.WIDTH_M / 2 / GRID_RES)) + 1
    mid = GRID_SIZE // 2
    return not g[mid - half_l:mid + half_l, mid - half_w:mid + half_w].any()


def sample_start(world: World, rng: np.random.Generator, *, centre: np.ndarray, radius: float,
                 heading: float, heading_spread: float, tries: int = 200) -> np.ndarray:
    """A pose uniform in the disc (``centre``, ``radius``) with yaw uniform in heading ± spread,
    resampled until the footprint is free. (3,)"""
    for _ in range(tries):
        r, a = radius * np.sqrt(rng.random()), rng.uniform(-np.pi, np.pi)
        p = np.array([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a),
                      wrap_angle(heading + rng.uniform(-heading_spread, heading_spread))])
        if footprint_free(world, p):
            return p
    raise RuntimeError(f"{world.name}: no free start pose near {centre}")

"""A world given as a free-form mesh drives in the physics: its convex pieces (CoACD) stop the robot
where the mesh is, and leave the opening open (the mesh's convex hull would fill it)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import trimesh

from gapperc import robot
from gapperc.sim.physics import RobotSim
from helpers import assert_stopped_at_face

OPENING = (-0.5, 0.5)
"""The frame's clear opening along y, m; its face at x = 0, 0.2 m deep."""


@pytest.fixture(scope="module")
def frame_world(tmp_path_factory):
    """An inverted-U door frame (two posts and a lintel, 1 m clear) as one OBJ with a sidecar, as a
    user gives one; the convex pieces are cached in a folder of the test's own."""
    from gapperc.world import load_world

    folder = tmp_path_factory.mktemp("frame")
    boxes = [((0, -1.5, 0), (0.2, OPENING[0], 2.1)), ((0, OPENING[1], 0), (0.2, 1.5, 2.1)),
             ((0, OPENING[0], 1.9), (0.2, OPENING[1], 2.1))]
    mesh = trimesh.util.concatenate([trimesh.creation.box(bounds=b) for b in boxes])
    mesh.export(folder / "frame.obj")
    (folder / "frame.json").write_text(json.dumps({"mesh": "frame.obj", "gap": None}))
    before = os.environ.get("GAPPERC_CACHE")
    os.environ["GAPPERC_CACHE"] = str(folder / "cache")
    try:
        yield load_world(folder / "frame.json"), folder / "cache"
    finally:
        if before is None:
            del os.environ["GAPPERC_CACHE"]
        else:
            os.environ["GAPPERC_CACHE"] = before


def _drive_straight(world, y: float, seconds: float = 8.0) -> RobotSim:
    sim = RobotSim(world)
    sim.reset((-robot.LENGTH_M / 2 - 1.0, y, 0.0))
    for _ in range(int(seconds / 0.1)):
        sim.step(0.5, 0.0)
    return sim


def test_a_mesh_frame_stops_the_robot_at_its_post_and_lets_it_through_its_opening(frame_world):
    world, cache = frame_world
    assert len(world.parts) == 1 and world.parts[0].kind == "mesh"
    post = _drive_straight(world, y=0.8)  # the right half of the hull meets the post
    assert_stopped_at_face(post, 0.0, (0.5, 0.0))
    through = _drive_straight(world, y=0.0)  # 11 cm a side: the convex hull of the frame would block it
    assert through.pose2d()[0] - robot.LENGTH_M / 2 > 0.3
    assert not through.touched


def test_the_pieces_are_cached_by_the_meshs_hash_and_read_back(frame_world, monkeypatch):
    from gapperc.sim import decompose

    world, cache = frame_world
    RobotSim(world)
    files = list((cache / "convex").glob("*.npz"))
    assert len(files) == 1
    mesh = trimesh.Trimesh(world.mesh.vertices, world.mesh.faces, process=False)
    mesh.remove_unreferenced_vertices()
    key = decompose.mesh_key(mesh, decompose.DecompositionConfig())
    assert files[0].name == f"{key[:32]}.npz"
    decompose._MEMO.clear()
    monkeypatch.setattr(decompose, "_decompose", lambda *a: pytest.fail("decomposed again"))
    pieces = decompose.convex_pieces(mesh)  # from the file, not CoACD
    lo = np.min([p.bounds[0] for p in pieces], axis=0)
    hi = np.max([p.bounds[1] for p in pieces], axis=0)
    np.testing.assert_allclose(lo, mesh.bounds[0], atol=1e-6)  # a watertight mesh: exact pieces
    np.testing.assert_allclose(hi, mesh.bounds[1], atol=1e-6)
    assert all(p.is_convex for p in pieces)
    inside_opening = [p for p in pieces if p.bounds[0][2] < 1.8 and p.bounds[0][1] < OPENING[1]
                      and p.bounds[1][1] > OPENING[0]]
    assert not inside_opening

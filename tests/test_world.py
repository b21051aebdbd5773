"""Worlds: geometry measured from the mesh against the metadata, files, determinism, bad input."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from gapperc import robot
from gapperc.errors import ConfigError, WorldError
from gapperc.world import DoorwayConfig, load_world, load_world_set, make_doorway, make_world_set, save_world_set
from helpers import cli


def independent_width(world) -> float:
    """Clear width by casting rays across the opening with trimesh's pure-numpy intersector."""
    m = world.meta
    c, n, t = np.asarray(m.gap_centre), np.asarray(m.normal), m.wall_thickness
    tan = np.array([-n[1], n[0], 0])
    d, h = np.meshgrid(np.linspace(-t / 2 + 1e-4, t / 2 - 1e-4, 21), np.linspace(0.12, 1.9, 12), indexing="ij")
    o = c + d.reshape(-1, 1) * n + h.reshape(-1, 1) * [0, 0, 1]
    rmi = trimesh.ray.ray_triangle.RayMeshIntersector(world.mesh)
    total = np.zeros(len(o))
    for sign in (1, -1):
        loc, idx, _ = rmi.intersects_location(o, np.tile(sign * tan, (len(o), 1)), multiple_hits=False)
        dist = np.full(len(o), np.inf)
        np.minimum.at(dist, idx, np.linalg.norm(loc - o[idx], axis=1))
        total += dist
    return float(total.min())


@pytest.mark.parametrize("set_name", ["smoke", "test", "train"])
def test_every_world_opening_and_markers(set_name):
    worlds = make_world_set(set_name)
    for w in worlds:
        m = w.meta
        assert abs(independent_width(w) - m.width) < 1e-3, w.name
        assert 0.80 <= m.width <= 0.85 and m.passable
        mk = np.asarray(m.markers)
        n, c = np.asarray(m.normal), np.asarray(m.gap_centre)
        off = m.wall_thickness / 2 + robot.LENGTH_M / 2
        np.testing.assert_allclose(mk[1], c - off * n, atol=1e-9)
        np.testing.assert_allclose(mk[2], c + off * n, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(mk[1] - mk[0]), 1.5)
        np.testing.assert_allclose(np.linalg.norm(mk[3] - mk[2]), 1.5)
        # m1 -> m2 -> m3 -> m4 runs along the direction of travel
        assert np.all(np.diff(mk @ n) > 0)


def test_smoke_has_one_of_each_main_type(smoke_worlds):
    assert [w.meta.door_type for w in smoke_worlds] == ["plain", "single", "double"]


def test_door_types_and_their_parameters():
    cfg = DoorwayConfig()
    for seed in range(6):
        f = make_doorway(cfg, seed=seed, door_type="frame")
        assert 0.02 <= f.meta.params["protrusion"] <= 0.05
        # the wall's hole is wider than the clear width by the two protrusions
        assert f.meta.params["hole_width"] == pytest.approx(f.meta.width + 2 * f.meta.params["protrusion"])
        th = make_doorway(cfg, seed=seed, door_type="threshold")
        h = th.meta.params["threshold_height"]
        assert 0 < h <= 0.03
        # a vertical ray down at the gap centre lands on top of the threshold
        loc, _, _ = th.mesh.ray.intersects_location([th.meta.gap_centre + np.array([0, 0, 1.0])], [[0, 0, -1.0]],
                                                    multiple_hits=False)
        assert loc[0, 2] == pytest.approx(h, abs=1e-6)


def test_narrow_range_is_impassable():
    w = make_doorway(DoorwayConfig(width=(0.6, 0.7)), seed=3, door_type="plain")
    assert not w.meta.passable and abs(independent_width(w) - w.meta.width) < 1e-3


def test_round_trip_same_triangles_and_metadata(tmp_path, smoke_worlds):
    save_world_set(smoke_worlds, tmp_path / "set", info={"set": "smoke"})
    back = load_world_set(tmp_path / "set")
    for a, b in zip(smoke_worlds, back):
        np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
        np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
        assert a.meta == b.meta and a.parts == b.parts


def test_same_seed_same_bytes_different_seed_different_world(tmp_path):
    for k in (1, 2):
        save_world_set(make_world_set("smoke"), tmp_path / f"s{k}", info={})
    for f in (tmp_path / "s1").iterdir():
        assert f.read_bytes() == (tmp_path / "s2" / f.name).read_bytes()
    a, b = make_doorway(seed=1), make_doorway(seed=2)
    assert a.meta.width != b.meta.width
    train, test = make_world_set("train"), make_world_set("test")
    assert not {w.meta.seed for w in train} & {w.meta.seed for w in test}


def test_the_splits_share_no_world_and_the_benchmark_spans_every_door_type():
    """train, val (chosen on), test (reported on) and benchmark (the headline) are disjoint (a world
    is a pure function of its seed); the benchmark's 100 doorways take every door type in turn,
    0.80-0.85 m wide."""
    from gapperc.world.world import DOOR_TYPES

    sets = {n: make_world_set(n) for n in ("train", "val", "test", "benchmark")}
    assert [len(sets[n]) for n in sets] == [98, 30, 30, 100]
    names = list(sets)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not {w.meta.seed for w in sets[a]} & {w.meta.seed for w in sets[b]}, (a, b)
    bench = sets["benchmark"]
    assert [w.meta.door_type for w in bench] == [DOOR_TYPES[i % len(DOOR_TYPES)] for i in range(100)]
    assert all(0.80 <= w.meta.width <= 0.85 for w in bench)


def test_user_mesh_with_minimal_sidecar_is_a_world(tmp_path, smoke_worlds):
    w = smoke_worlds[0]
    w.mesh.export(tmp_path / "lab.obj")
    side = {"mesh": "lab.obj", "gap": {"centre": list(w.meta.gap_centre), "normal": [1, 0, 0], "width": w.meta.width},
            "wall_thickness": w.meta.wall_thickness}
    (tmp_path / "lab.json").write_text(json.dumps(side))
    u = load_world(tmp_path / "lab.obj")
    assert u.meta.width == w.meta.width and len(u.mesh.faces) == len(w.mesh.faces)
    np.testing.assert_allclose(u.meta.markers, w.meta.markers, atol=1e-6)


def test_sidecar_that_disagrees_with_its_mesh(tmp_path, smoke_worlds):
    save_world_set(smoke_worlds[:1], tmp_path / "s", info={})
    side = tmp_path / "s" / "smoke_000.json"
    doc = json.loads(side.read_text())
    doc.pop("mesh_sha256")
    doc["gap"]["width"] += 0.05
    side.write_text(json.dumps(doc))
    with pytest.raises(WorldError, match="measures"):
        load_world(side)
    (tmp_path / "s" / "smoke_000.ply").write_bytes(b"ply\nnot really")
    with pytest.raises(WorldError, match="does not load"):
        load_world(side)


def test_impossible_configs():
    with pytest.raises(ConfigError):
        DoorwayConfig(width=(0.9, 0.8))
    with pytest.raises(ConfigError):
        DoorwayConfig(width=(-0.1, 0.8))
    with pytest.raises(ConfigError):
        make_doorway(seed=0, door_type="revolving")


def test_cli_bad_input_one_line_exit_2_no_files(tmp_path):
    for args in (["--set", "nope"], ["--width-min", "0.9", "--width-max", "0.8"],
                 ["--width-min", "0", "--width-max", "0"]):
        r = cli("make-world", "--out", str(tmp_path / "o"), *args)
        assert r.returncode == 2, r
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
        assert not (tmp_path / "o").exists()
    (tmp_path / "bad.ply").write_bytes(b"garbage")
    (tmp_path / "bad.json").write_text(json.dumps({"mesh": "bad.ply",
                                                   "gap": {"centre": [0, 0, 0], "normal": [1, 0, 0], "width": 1}}))
    r = cli("render-grid", str(tmp_path / "bad.json"), "--out", str(tmp_path / "g.png"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "g.png").exists()


def test_cli_make_world_set(tmp_path):
    r = cli("make-world", "--set", "smoke", "--out", str(tmp_path / "w"))
    assert r.returncode == 0, r.stderr
    assert len(load_world_set(tmp_path / "w")) == 3
    r = cli("make-world", "--set", "smoke", "--out", str(tmp_path / "w"))
    assert r.returncode == 2  # refuses to overwrite without --overwrite


def test_world_sets_taken_together_in_order(tmp_path, smoke_worlds):
    """``train,train_building``: every command's world-set option takes several, a folder among them."""
    from gapperc.world import world_set

    save_world_set(smoke_worlds[:2], tmp_path / "two", info={"set": "two"})
    got = world_set(f"smoke, {tmp_path / 'two'}")
    assert [w.name for w in got] == [w.name for w in smoke_worlds] + [w.name for w in smoke_worlds[:2]]
    assert np.array_equal(got[3].mesh.faces, smoke_worlds[0].mesh.faces)
    with pytest.raises(WorldError, match="nowhere"):
        world_set("smoke,nowhere")

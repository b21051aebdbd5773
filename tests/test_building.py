"""The ``building`` world set: door stops, architraves, a leaf bolted shut and obstacles beside the
opening, each where its parameters say, measured with rays cast across the doorway (open3d); the
paper's worlds unchanged; the privileged behaviour gets through."""
from __future__ import annotations

import numpy as np
import pytest

from gapperc.world import DoorwayConfig, make_doorway, make_world_set
from gapperc.world.io import mesh_digest
from gapperc.world.measure import raycasting_scene

ALL = DoorwayConfig(leaf_angle_deg=(60.0, 150.0), side_obstacle_p=1.0, architrave_p=1.0, one_leaf_shut_p=1.0)


def cast(world, origins, directions) -> np.ndarray:
    """Distances to the first hit of rays (n, 3) from ``origins`` along unit ``directions``."""
    import open3d as o3d

    rays = np.hstack([np.asarray(origins, np.float32), np.asarray(directions, np.float32)])
    return raycasting_scene(world).cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()


def clear_span(world, x: float, y: float, z: float = 1.0) -> tuple[float, float]:
    """From (x, y, z), the free span along y: how far to the first surface towards -y and +y."""
    d = cast(world, [(x, y, z), (x, y, z)], [(0, -1, 0), (0, 1, 0)])
    return y - float(d[0]), y + float(d[1])


def test_worlds_without_building_features_keep_every_draw():
    for seed in range(6):
        plain = make_doorway(DoorwayConfig(), seed=seed)
        off = make_doorway(DoorwayConfig(side_obstacle_p=0.0, architrave_p=0.0, one_leaf_shut_p=0.0), seed=seed)
        assert mesh_digest(plain.mesh) == mesh_digest(off.mesh) and plain.meta == off.meta


@pytest.mark.parametrize("door_type", ["plain", "double"])
def test_door_stops_leave_the_clear_width_and_architraves_stand_proud(door_type):
    """Level with the stops the opening is ``width`` clear (a double door with a leaf shut: twice
    that, the whole opening); mid-wall it is wider by the stops; the architrave stands proud."""
    w = make_doorway(ALL, seed=3, door_type=door_type)
    m = w.meta
    p, t, yc = m.params, m.wall_thickness, m.gap_centre[1]
    halves = 2 if "shut_leaf" in p else 1
    lo, hi = clear_span(w, t / 2 - 0.015, yc)  # level with the stops, behind where a leaf closes
    assert hi - lo == pytest.approx(halves * m.width, abs=2e-3)
    lo_mid, hi_mid = clear_span(w, 0.0, yc)  # mid-wall: the stops are not there
    assert hi_mid - lo_mid == pytest.approx(p["hole_width"], abs=2e-3)
    assert p["hole_width"] == pytest.approx(halves * m.width + 2 * p["door_stop"])
    face = cast(w, [(-1.0, hi_mid + 0.03, 1.0)], [(1, 0, 0)])[0]  # onto the left architrave
    assert 1.0 - face == pytest.approx(t / 2 + p["architrave"], abs=2e-3)


def test_a_leaf_bolted_shut_blocks_its_half_and_the_gap_is_the_other():
    """The narrowest clear width of the open half, from the shut leaf's free edge to the stop on the
    far jamb, is ``width``, and the gap's centre is its middle."""
    w = make_doorway(ALL, seed=3, door_type="double")
    m, p = w.meta, w.meta.params
    t, yc = m.wall_thickness, m.gap_centre[1]
    towards = 1.0 if p["shut_leaf"] == "left" else -1.0  # the shut leaf's side (left: +y)
    to_leaf = cast(w, [(t / 2 + 0.02, yc, 1.0)], [(0, towards, 0)])[0]  # in the leaf's thickness
    to_stop = cast(w, [(t / 2 - 0.015, yc, 1.0)], [(0, -towards, 0)])[0]  # level with the stops
    assert to_leaf + to_stop == pytest.approx(m.width, abs=2e-3)
    assert to_leaf == pytest.approx(to_stop, abs=2e-3)
    shut = next(part for part in w.parts if part.name == f"leaf_{p['shut_leaf']}")
    assert shut.kind == "wall"  # bolted: the physics cannot push it
    other = next(part for part in w.parts if part.name != shut.name and part.name.startswith("leaf_"))
    assert other.kind == "leaf"


def test_a_frame_and_a_door_stop_each_leave_at_least_the_width_and_one_of_them_exactly_it():
    """A frame door with door stops: the frame narrows the opening at the entrance face, the stops
    behind, at two depths. A body driven through must clear both, so the narrower of the two spans is
    ``width`` and the other is no narrower (the hole was once wider by both, 2-4 cm too wide)."""
    frames = [make_doorway(ALL, seed=s, door_type="frame") for s in range(3, 8)]
    for w in frames:
        m, p = w.meta, w.meta.params
        t, yc = m.wall_thickness, m.gap_centre[1]
        lo, hi = clear_span(w, -t / 2 + 0.02, yc)  # through the frame, at the entrance face
        at_frame = hi - lo
        lo, hi = clear_span(w, t / 2 - 0.015, yc)  # level with the stops
        at_stop = hi - lo
        assert min(at_frame, at_stop) == pytest.approx(m.width, abs=2e-3), w.name
        assert at_frame == pytest.approx(p["hole_width"] - 2 * p["protrusion"], abs=2e-3)
        assert at_stop == pytest.approx(p["hole_width"] - 2 * p["door_stop"], abs=2e-3)
    assert any(w.meta.params["protrusion"] > w.meta.params["door_stop"] for w in frames)


def test_a_saved_building_set_loads_back_with_the_widths_it_was_made_with(tmp_path):
    """Written by ``make-world`` and read back, every feature of the building sets passes the load's
    width check (the mesh measured): a frame with door stops, a leaf bolted shut (beyond the wall's
    face), leaves ajar across the opening (they swing, so they do not count), architraves, a side
    obstacle."""
    from gapperc.world.io import load_worlds, save_world_set

    worlds = make_world_set("building")[:10] + make_world_set("val_ajar")[:4]
    kinds = {k for w in worlds for k in w.meta.params}
    assert {"protrusion", "door_stop", "shut_leaf", "side_obstacle", "leaf_angle", "leaf_angles"} <= kinds
    back = load_worlds(save_world_set(worlds, tmp_path / "b", info={}))
    assert [w.name for w in back] == [w.name for w in worlds]
    assert [w.meta.width for w in back] == pytest.approx([w.meta.width for w in worlds], abs=1e-9)


def test_the_side_obstacle_stands_its_gap_beside_the_opening_against_the_face():
    w = make_doorway(ALL, seed=5, door_type="plain")
    m, s = w.meta, w.meta.params["side_obstacle"]
    x = -m.wall_thickness / 2 - s["depth"] / 2  # before the wall, through the obstacle's depth
    lo, hi = clear_span(w, x, m.gap_centre[1], z=0.3)
    edge = m.params["hole_width"] / 2 + 0.07 + s["gap"]  # the opening's edge, the architrave, then the gap
    assert (hi if s["side"] == "left" else -lo) - (m.gap_centre[1] if s["side"] == "left" else -m.gap_centre[1]) \
        == pytest.approx(edge, abs=3e-3)
    front = cast(w, [(-3.0, m.gap_centre[1] + (1 if s["side"] == "left" else -1) * (edge + 0.05), 0.3)],
                 [(1, 0, 0)])[0]
    assert -3.0 + front == pytest.approx(-m.wall_thickness / 2 - s["depth"], abs=2e-3)


@pytest.mark.slow
def test_the_building_set_has_every_feature_and_its_doorways_are_certified_passable():
    from gapperc.sim.passability import certify

    worlds = make_world_set("building")
    assert len(worlds) == 100 and {w.meta.door_type for w in worlds} == {"plain", "single", "double", "frame",
                                                                          "threshold"}
    params = [w.meta.params for w in worlds]
    assert all(any(k in p for p in params) for k in ("door_stop", "shut_leaf", "side_obstacle"))
    assert any(w.meta.door_type == "single" and w.meta.params["leaf_angle"] < np.pi / 2 for w in worlds)
    assert all(0.80 <= w.meta.width <= 0.85 and w.meta.passable for w in worlds)
    assert all(certify(w) for w in worlds[:10])
    assert not certify(make_doorway(DoorwayConfig(width=(0.74, 0.74)), seed=1, door_type="plain"))


def test_the_ajar_sets_open_each_leaf_60_to_90_degrees_single_and_double_in_turn():
    """``train_ajar`` and ``val_ajar``: every leaf that is not bolted shut stands 60-90° from closed,
    measured from its triangles: the angle between its axis, from its hinge end (the end nearer the
    wall) to its free end, and the wall's direction towards the opening it closes. Their streams share
    no world with the building sets, and the privileged manoeuvre passes them."""
    from gapperc.sim.passability import certify

    sets = {n: make_world_set(n) for n in ("train_ajar", "val_ajar", "train_building", "val_building", "building")}
    assert [w.meta.door_type for w in sets["val_ajar"]] == ["single", "double"] * 15
    names = list(sets)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not {w.meta.seed for w in sets[a]} & {w.meta.seed for w in sets[b]}, (a, b)
    for w in sets["val_ajar"] + sets["train_ajar"][:20]:
        angles = leaf_angles_deg(w)
        assert angles and all(60.0 - 0.5 <= a <= 90.0 + 0.5 for a in angles), (w.name, angles)
    singles = [w for w in sets["building"] if w.meta.door_type == "single"]  # leaves open 60-150°
    measured = [leaf_angles_deg(w)[0] for w in singles]
    np.testing.assert_allclose(measured, [np.degrees(w.meta.params["leaf_angle"]) for w in singles], atol=0.5)
    assert min(measured) < 90 < max(measured)
    assert all(certify(w) for w in sets["val_ajar"][:6])


def leaf_angles_deg(world) -> list[float]:
    """How far each leaf of ``world`` is open from closed, degrees, from its triangles alone."""
    n = np.asarray(world.meta.normal)[:2]
    tangent, centre = np.array([-n[1], n[0]]), np.asarray(world.meta.gap_centre)[:2]
    out = []
    for p in (p for p in world.parts if p.kind == "leaf"):
        xy = world.mesh.vertices[np.unique(world.mesh.faces[p.faces[0]:p.faces[0] + p.faces[1]])][:, :2]
        axis = np.linalg.svd(xy - xy.mean(axis=0))[2][0]
        t = (xy - xy.mean(axis=0)) @ axis
        ends = [xy[t < t.min() + 0.05].mean(axis=0), xy[t > t.max() - 0.05].mean(axis=0)]
        hinge, free = sorted(ends, key=lambda e: abs(float((e - centre) @ n)))
        closed = -np.sign(float((hinge - centre) @ tangent)) * tangent
        d = (free - hinge) / np.linalg.norm(free - hinge)
        out.append(float(np.degrees(np.arccos(np.clip(d @ closed, -1.0, 1.0)))))
    return out


@pytest.mark.slow
def test_every_building_type_world_is_marked_passable_exactly_where_the_privileged_manoeuvre_passes():
    """#35's contract: every world is certified passable, or marked impassable (``sets.UNCERTIFIED``),
    in every set with the building's features, under today's physics."""
    from gapperc.sim.passability import attempt_gap, certify_start

    for name in ("building", "train_building", "val_building", "train_ajar", "val_ajar"):
        worlds = make_world_set(name)
        passed = [attempt_gap(w, start=certify_start(w)).success for w in worlds]
        assert passed == [w.meta.passable for w in worlds], (name, [w.name for w, p in zip(worlds, passed)
                                                                     if p != w.meta.passable])

"""The sort-and-pack scene spawns patterned parts itself (cells/sortpack_sim.yaml `scene.patterned`):
each part with its library pattern cut into the named face, its grasp frame at its pick station,
and the label file the tree reads; the layout's collision geometry is exact (pybullet's ~1 mm
margin removed), the decaking layout keeps pybullet's."""
import json
import math

import numpy as np
import pybullet as p
import pytest
import trimesh

import workpieces
from drivers.types import Pose
from sim_drivers.scene import SceneConfig, part_body
from tactile.augment import Placement, augment, grasp_frame, placement
from tactile.patterns import PatternParams, generate

LIB = generate(PatternParams(size=30), seed=0)


def _mesh(name):
    return trimesh.load(workpieces.get(name).mesh_path, force="mesh")


def test_grasp_frame_of_the_cube_is_its_part_frame_and_the_stairs_is_turned():
    _, pl = augment(_mesh("cube"), LIB.triangles_mm(3), face="-x")
    assert np.allclose(grasp_frame(_mesh("cube"), pl), np.eye(4), atol=1e-9)
    stairs = _mesh("stairs")
    _, pl = augment(stairs, LIB.triangles_mm(3), face="-y", offset_mm=15.4)
    g = grasp_frame(stairs, pl)
    assert np.allclose(g[:3, 0], (0, 1, 0), atol=1e-9)      # x = the -y face's inward normal
    assert g[:3, 3] == pytest.approx((0.0154, 0.0, 0.0), abs=1e-6)   # below the tall step
    # the pattern centre is over the grasp frame's origin, 3.5 mm below the 30 mm top
    c = pl.matrix() @ np.array([2.5, 2.5, 0.0, 1.0])
    assert c[:3] == pytest.approx((0.0154, -0.01015, 0.0265), abs=1e-5)


def test_placement_in_another_frame_maps_the_same_points():
    _, pl = augment(_mesh("stairs"), LIB.triangles_mm(4), face="-y", offset_mm=15.4)
    g = grasp_frame(_mesh("stairs"), pl)
    q = pl.in_frame(g)
    pt = np.array([1.0, 4.0, 0.5, 1.0])
    assert g @ q.matrix() @ pt == pytest.approx(pl.matrix() @ pt, abs=1e-12)
    assert Placement.from_dict(q.to_dict()) == q


def test_stairs_face_without_offset_has_no_surface_at_the_pattern_height():
    # centred on the long side the pattern would sit over the 20 mm middle step, above it: why
    # the stairs' pattern is offset onto the tall step
    with pytest.raises(ValueError, match="no surface"):
        placement(_mesh("stairs"), "-y")


def test_margin_per_layout():
    assert SceneConfig(layout="decaking").margin_m() is None
    assert SceneConfig(layout="sortpack").margin_m() == pytest.approx(1e-5)
    assert SceneConfig(layout="sortpack", collision_margin_mm="pybullet").margin_m() is None
    with pytest.raises(Exception):
        SceneConfig(collision_margin_mm=-1.0)


@pytest.mark.parametrize("margin, width_mm", [(None, 32.2), (1e-5, 30.2)])
def test_exact_geometry_removes_the_margin(margin, width_mm):
    cid = p.connect(p.DIRECT)
    try:
        b = part_body(cid, workpieces.get("cube"), Pose((0, 0, 0)), mass=0.028, margin=margin)
        z = 0.015
        h = p.rayTestBatch([(-0.1, 0, z), (0.1, 0, z)], [(0.1, 0, z), (-0.1, 0, z)], physicsClientId=cid)
        assert h[0][0] == b and h[1][0] == b
        assert (h[1][3][0] - h[0][3][0]) * 1e3 == pytest.approx(width_mm, abs=0.02)
        # the part frame is where it was asked to be, whichever link frame pybullet keeps
        pos, q = p.getBasePositionAndOrientation(b, physicsClientId=cid)
        assert pos[2] == pytest.approx(0.0151, abs=1e-9)
    finally:
        p.disconnect(cid)


def test_sortpack_scene_spawns_patterned_parts_and_writes_labels(tmp_path):
    import yaml

    from cell.clock import SimClock
    from sim_drivers.world import SimWorld

    cell = yaml.safe_load(open("cells/sortpack_sim.yaml"))
    world_cfg = dict(cell["world"])
    scene = dict(world_cfg["scene"])
    # without the cell's seeded jitter each grasp frame is exactly at its station
    parts = [dict(it, jitter_mm=0.0, jitter_deg=0.0) for it in scene["patterned"]["parts"]]
    scene["patterned"] = dict(scene["patterned"], labels_file=str(tmp_path / "labels.json"),
                              library_size=900, parts=parts)
    world_cfg["scene"] = scene
    w = SimWorld(world_cfg, SimClock(), seed=0, stations=cell["stations"])
    try:
        sc = w.scene
        assert set(sc.parts) == {"cube_0", "cylinder_0", "stairs_0"}
        labels = json.loads((tmp_path / "labels.json").read_text())["labels"]
        by_part = {e["part"]: e for e in labels}
        assert {e["pattern_id"] for e in labels} == {7, 311, 862}
        for e in labels:
            part = sc.parts[e["part_id"]]
            st = cell["stations"][e["station"]]
            t = part.pose().as_matrix() @ np.asarray(e["grasp_frame"])
            assert t[:2, 3] == pytest.approx(st["position"][:2], abs=1e-6)   # grasp frame at it
            assert math.degrees(math.atan2(t[1, 0], t[0, 0])) == pytest.approx(st["rpy_deg"][2], abs=1e-6)
            assert sc.locate(part) == "table"
        assert by_part["stairs"]["placement"]["face"] == "-y"
        # the shadow boxes' holes are exact: a 30.2 mm cube fits the 31.6 mm hole with 0.7 mm
        box = sc.stations["box_cube"]
        hole = box.poses["hole"].position
        cube = part_body(w.client, workpieces.get("cube"), Pose((hole[0], hole[1], hole[2] - 0.02)),
                         mass=0.0, margin=1e-5)
        d = min(c[8] for c in p.getClosestPoints(cube, box.bodies[0], 0.01, physicsClientId=w.client))
        assert d == pytest.approx(0.0007, abs=5e-5)
    finally:
        w.close()


def test_the_cell_scene_moves_the_parts_by_the_seed_within_their_jitter(tmp_path):
    """cells/sortpack_sim.yaml: each grasp frame within jitter_mm (X, Y) and jitter_deg (yaw) of
    its station, different for another seed (the camera has to find them)."""
    import yaml

    from cell.clock import SimClock
    from sim_drivers.world import SimWorld

    cell = yaml.safe_load(open("cells/sortpack_sim.yaml"))
    items = {it["part"]: it for it in cell["world"]["scene"]["patterned"]["parts"]}
    frames = {}
    for seed in (0, 1):
        world_cfg = dict(cell["world"])
        scene = dict(world_cfg["scene"])
        scene["patterned"] = dict(scene["patterned"], labels_file=str(tmp_path / f"l{seed}.json"),
                                  library_size=900)
        world_cfg["scene"] = scene
        w = SimWorld(world_cfg, SimClock(), seed=seed, stations=cell["stations"])
        try:
            for e in w.scene.labels:
                it = items[e["part"]]
                st = cell["stations"][it["at"]]
                t = w.scene.parts[e["part_id"]].pose().as_matrix() @ np.asarray(e["grasp_frame"])
                d = t[:2, 3] - np.asarray(st["position"][:2])
                assert np.all(np.abs(d) <= it["jitter_mm"] / 1e3 + 1e-9), e["part"]
                dyaw = math.degrees(math.atan2(t[1, 0], t[0, 0])) - st["rpy_deg"][2]
                assert abs((dyaw + 180) % 360 - 180) <= it["jitter_deg"] + 1e-6, e["part"]
                frames[(seed, e["part"])] = t[:2, 3]
        finally:
            w.close()
    for name in items:
        assert np.linalg.norm(frames[(0, name)] - frames[(1, name)]) > 1e-4, name

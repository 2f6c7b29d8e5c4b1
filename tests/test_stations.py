"""Stations and scene: builders in any client, config validation, pile spawning, part location
ground truth, brushing removes powder through the physics contacts, the flipper flips."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pybullet as p
import pytest
from pydantic import ValidationError

from drivers.types import Pose
from sim_drivers import stations as st
from sim_drivers.scene import SceneConfig, build_scene, build_stations
from test_stations_fakeworld import FakeWorld


def _bench_flip():
    """bench/flip.py loaded by path: putting bench/ on sys.path would shadow packages (bench has
    its own planning.py etc.)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "bench" / "flip.py"
    spec = importlib.util.spec_from_file_location("bench_flip", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod

ONLY_BRUSH = {"origin_bin": None, "flipper": None, "destination_bin": None, "reject_bin": None,
              "table": None}


def test_station_builders_take_a_client_and_a_pose():
    """Planning rebuilds the same collision geometry in its own client."""
    a, b = p.connect(p.DIRECT), p.connect(p.DIRECT)
    try:
        pose = Pose.from_xyz_rpy(0.1, 0.4, 0.0, 0, 0, math.radians(90))
        ia = st.brush_station(a, pose)
        ib = st.brush_station(b, pose)
        for ba, bb in zip(ia.bodies, ib.bodies):
            assert np.allclose(p.getAABB(ba, physicsClientId=a), p.getAABB(bb, physicsClientId=b))
        # rotated 90 deg: the 340 x 220 mm area now spans 220 mm along x
        reg = ia.regions["area"]
        assert reg.hi[0] - reg.lo[0] == pytest.approx(0.22, abs=1e-6)
        assert reg.hi[1] - reg.lo[1] == pytest.approx(0.34, abs=1e-6)
        assert ia.params["tip_z"] == pytest.approx(0.06)  # BrushParams defaults: 30 + 30 mm
    finally:
        p.disconnect(a)
        p.disconnect(b)


def test_scene_config_rejects_unknown_keys_with_a_clear_message():
    with pytest.raises(ValidationError, match="brushh"):
        SceneConfig.model_validate({"stations": {"brushh": {"position": [0, 0, 0]}}})
    with pytest.raises(ValidationError, match="greater than 0"):
        SceneConfig.model_validate({"powder": {"preston_k": -1}})


def test_build_stations_for_planning_client_matches_scene():
    cid = p.connect(p.DIRECT)
    try:
        infos = build_stations(cid, SceneConfig())
        assert {"table", "origin_bin", "brush", "flipper", "destination_bin", "reject_bin"} <= set(infos)
        sp = build_stations(cid, SceneConfig(layout="sortpack", parts={"cube": 1}))
        assert {"box_cube", "box_cylinder", "box_stairs"} <= set(sp)
        assert sp["box_cube"].params["hole_size_m"] == pytest.approx([0.0316, 0.0316])
    finally:
        p.disconnect(cid)


def test_pile_spawns_in_the_origin_bin_seeded_and_stations_exported():
    poses = []
    for _ in range(2):
        w = FakeWorld(seed=11)
        try:
            sc = build_scene(w, {"parts": {"insole": 3}})
            assert set(sc.locations().values()) == {"origin_bin"}
            poses.append([sc.parts[k].pose().position for k in sorted(sc.parts)])
            cfg = sc.stations_config()
            assert cfg["brush"]["size"][:2] == pytest.approx([0.34, 0.22])
            assert "drop" in cfg["flipper"]["poses"] and "area" in cfg["flipper"]["regions"]
            # the names the decaking tree uses, tool-down at the entrance
            assert cfg["flipper_entrance"]["position"] == pytest.approx(
                list(sc.stations["flipper"].poses["drop"].position))
            assert cfg["flipper_entrance"]["rpy_deg"][0] == 180.0
            assert cfg["flipper_exit"]["size"] == pytest.approx(cfg["flipper"]["size"])
            assert w.stations["flipper_exit"] == cfg["flipper_exit"]     # pushed into world.stations
            # parts carry powder and their pybullet mass is clean + powder
            for part in sc.parts.values():
                m = p.getDynamicsInfo(part.body, -1, physicsClientId=w.client)[0]
                assert m == pytest.approx(part.mass()) and 0.045 <= m <= 0.050
        finally:
            w.close()
    assert np.allclose(poses[0], poses[1])       # same seed, same pile


def test_brushing_through_physics_contacts_removes_powder_and_tracks_mass():
    w = FakeWorld(seed=1)
    try:
        sc = build_scene(w, {"parts": {"insole": 1}, "stations": ONLY_BRUSH, "spawn": {"into": "brush"}})
        part = next(iter(sc.parts.values()))
        bed = sc.stations["brush"].params["bed_body"]
        pos, q = p.getBasePositionAndOrientation(part.body, physicsClientId=w.client)
        cons = p.createConstraint(part.body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
                                  childFrameOrientation=q, physicsClientId=w.client)
        part.wake()          # the settled pile sleeps; a world-anchored constraint does not wake it
        # without motion there is no sliding, so no removal
        w.run(0.3)
        assert part.powder.report()["powder_removed_g"] == pytest.approx(0.0, abs=1e-6)
        z, target, work = pos[2], 10.0, 0.0
        for i in range(int(2.0 / w.dt_phys)):
            f = sum(c[9] for c in p.getContactPoints(bodyA=bed, bodyB=part.body, physicsClientId=w.client))
            z -= 2e-6 * (target - f)                     # a tiny force loop on the constraint height
            a = i * w.dt_phys * math.pi
            p.changeConstraint(cons, [pos[0] + 0.03 * math.cos(a), pos[1] + 0.03 * math.sin(a), z],
                               jointChildFrameOrientation=q, maxForce=300, physicsClientId=w.client)
            lin, _ = p.getBaseVelocity(part.body, physicsClientId=w.client)
            work += f * np.linalg.norm(lin[:2]) * w.dt_phys
            w.substep()
        rep = part.powder.report()
        assert rep["removed_bottom_g"] > 0.3 and rep["removed_top_g"] == 0.0
        # Preston: removed ~ k * integral(F v dt) (cell speeds include the small rotation)
        expect = sc.cfg.powder.preston_k * work * 1e3
        assert rep["powder_removed_g"] == pytest.approx(expect, rel=0.35)
        m = p.getDynamicsInfo(part.body, -1, physicsClientId=w.client)[0]
        assert m == pytest.approx(part.mass(), abs=1.5e-4)
        assert sc.locate(part) == "brush"
    finally:
        w.close()


def test_dropped_insole_comes_out_flipped():
    flip_trial = _bench_flip().flip_trial

    for seed in (3, 4):
        res = flip_trial(seed)
        assert res["in_tray"], res
        assert res["flipped"], res


def test_same_seed_same_powder_and_sortpack_layout_on_the_table():
    masses = []
    for _ in range(2):
        w = FakeWorld(seed=5)
        try:
            sc = build_scene(w, {"parts": {"insole": 2}})
            masses.append(np.concatenate([pt.powder.mass for pt in sc.parts.values()]))
        finally:
            w.close()
    assert np.array_equal(masses[0], masses[1])
    w = FakeWorld(seed=5)
    try:
        sc = build_scene(w, {"layout": "sortpack", "parts": {"cube": 1, "cylinder": 1, "stairs": 1}})
        assert set(sc.locations().values()) == {"table"}
        assert all(pt.powder is None for pt in sc.parts.values())     # chapter-6 parts are clean
        assert {"box_cube", "box_cylinder", "box_stairs"} <= set(sc.stations)
    finally:
        w.close()


def test_flipper_chute_region_spans_the_station():
    """A part sliding through the flipper at a run's end is in the flipper (accounting), not lost:
    the `chute` region covers the entrance, the drop between the chutes and the tray."""
    c = p.connect(p.DIRECT)
    try:
        info = st.flipping_station(c, Pose.from_xyz_rpy(-0.3, 0.36, 0.0, 0, 0, math.radians(180)))
        chute, entrance, tray = (info.regions[k] for k in ("chute", "entrance", "area"))
        for reg in (entrance, tray):
            assert chute.contains(tuple((np.asarray(reg.lo) + reg.hi) / 2))
        lo, hi = np.asarray(chute.lo), np.asarray(chute.hi)
        boxes = np.array([p.getAABB(b, physicsClientId=c) for b in info.bodies])  # chutes, tray
        lo_b, hi_b = boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)
        # inside the station's own bounding box (not a catch-all volume)
        assert np.all(lo >= lo_b - 0.02) and np.all(hi[:2] <= hi_b[:2] + 0.02)
        assert not chute.contains((lo[0] - 0.05, (lo[1] + hi[1]) / 2, 0.1))
    finally:
        p.disconnect(c)

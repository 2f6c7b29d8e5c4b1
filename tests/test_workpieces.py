"""Workpiece generation: dimensions, masses, watertight meshes, loadable convex pieces."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

import workpieces


def test_names_and_unknown_name_message():
    names = workpieces.names()
    for n in ("insole", "pump_base_housing", "pump_top_cover", "pump_vane", "cube", "cylinder",
              "stairs", "shadow_box_cube", "shadow_box_cube_tight", "shadow_box_cylinder",
              "shadow_box_stairs"):
        assert n in names
    with pytest.raises(KeyError, match="known: "):
        workpieces.get("teapot")


def test_insole_dimensions_mass_and_curvature():
    m = workpieces.get("insole")
    assert 0.245 <= m.dims[0] <= 0.255          # ~250 mm long
    assert 0.08 <= m.dims[1] <= 0.10
    assert abs(m.mass_kg - 0.022) < 1e-4          # Table 3.2 clean insole
    mesh = trimesh.load(m.mesh_path)
    assert mesh.is_watertight
    assert abs(mesh.volume * m.density_kg_m3 - m.mass_kg) < 1e-5
    # not a flat plate: the top surface rises at the heel cup / arch by several mm
    assert m.dims[2] > 0.006
    # density stays close to PA12 (the thickness was scaled, not the density)
    assert abs(m.density_kg_m3 - workpieces.PA12_DENSITY_KG_M3) < 1.0


@pytest.mark.parametrize("name,dims_mm", [("cube", (30.2, 30.2, 30.2)),
                                          ("cylinder", (30.2, 30.2, 30.2)),
                                          ("stairs", (46.2, 20.3, None))])
def test_chapter6_parts(name, dims_mm):
    m = workpieces.get(name)
    for got, want in zip(m.dims, dims_mm):
        if want is not None:
            assert got == pytest.approx(want * 1e-3, abs=2e-4)
    assert m.mass_kg == pytest.approx(m.volume_m3 * 1010.0, rel=1e-6)


def test_cube_mass_is_solid_pa12():
    m = workpieces.get("cube")
    assert m.mass_kg == pytest.approx(0.0302 ** 3 * 1010.0, rel=1e-3)


@pytest.mark.parametrize("name,size_mm", [("shadow_box_cube", (31.6, 31.6)),
                                          ("shadow_box_cube_tight", (30.7, 30.7)),
                                          ("shadow_box_cylinder", (31.5, 31.5)),
                                          ("shadow_box_stairs", (48.5, 22.3))])
def test_shadow_box_holes_are_clear_in_collision_geometry(name, size_mm):
    """No collision piece may intrude into the nominal hole (tight clearances must survive)."""
    m = workpieces.get(name)
    assert m.static and len(m.holes) == 1
    h = m.holes[0]
    assert h.size == pytest.approx((size_mm[0] * 1e-3, size_mm[1] * 1e-3))
    # sample points inside the nominal hole (just inside its boundary) above the floor
    rng = np.random.default_rng(0)
    cx, cy, ztop = h.center
    pts = []
    for _ in range(400):
        if h.kind == "round":
            a = rng.uniform(0, 2 * math.pi)
            r = h.size[0] / 2 * rng.uniform(0.0, 0.999)
            pts.append((cx + r * math.cos(a), cy + r * math.sin(a), ztop - rng.uniform(0.001, h.depth - 0.001)))
        else:
            pts.append((cx + h.size[0] / 2 * rng.uniform(-0.999, 0.999),
                        cy + h.size[1] / 2 * rng.uniform(-0.999, 0.999),
                        ztop - rng.uniform(0.001, h.depth - 0.001)))
    pts = np.array(pts)
    for p in m.collision_paths:
        piece = trimesh.load(p, force="mesh")
        assert piece.is_convex
        assert not piece.contains(pts).any(), f"{p.name} intrudes into the hole"
    # and a point in the wall is covered by some piece
    wall = np.array([[cx + h.size[0] / 2 + 0.005, cy, ztop - 0.005]])
    assert any(trimesh.load(p, force="mesh").contains(wall).any() for p in m.collision_paths)


@pytest.mark.parametrize("name", ["pump_base_housing", "pump_top_cover", "pump_vane", "insole"])
def test_concave_parts_have_several_convex_pieces_covering_the_mesh(name):
    m = workpieces.get(name)
    assert len(m.collision_paths) >= 3
    mesh = trimesh.load(m.mesh_path)
    pieces = [trimesh.load(p, force="mesh") for p in m.collision_paths]
    lo = np.min([pc.bounds[0] for pc in pieces], axis=0)
    hi = np.max([pc.bounds[1] for pc in pieces], axis=0)
    # the union of pieces spans the part's bounding box within a few mm
    assert np.all(np.abs(lo - mesh.bounds[0]) < 0.004)
    assert np.all(np.abs(hi - mesh.bounds[1]) < 0.004)
    # and the pieces' total volume is not wildly off the solid's (VHACD approximates)
    vol = sum(pc.volume for pc in pieces)
    assert 0.6 * mesh.volume < vol < 3.0 * mesh.volume


def test_collision_pieces_load_in_pybullet_and_part_rests_on_plane():
    import pybullet as p

    m = workpieces.get("insole")
    cid = p.connect(p.DIRECT)
    try:
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        p.createMultiBody(0, plane, physicsClientId=cid)
        col = p.createCollisionShapeArray([p.GEOM_MESH] * len(m.collision_paths),
                                          fileNames=[str(f) for f in m.collision_paths],
                                          physicsClientId=cid)
        assert col >= 0
        body = p.createMultiBody(m.mass_kg, col, basePosition=(0, 0, 0.05),
                                 baseInertialFramePosition=m.com, physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        for _ in range(480):
            p.stepSimulation(physicsClientId=cid)
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        assert 0.0 <= pos[2] < 0.01            # resting on the plane, frame origin at the bottom
        up = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)[:, 2]
        assert up[2] > 0.95                     # stays right side up
    finally:
        p.disconnect(cid)


@pytest.mark.parametrize("name", workpieces.names())
def test_collision_geometry_covers_the_part_in_pybullet(name):
    """pybullet keeps at most 16 children per compound: every piece must be there, and a grid of
    downward rays over the footprint hits the collision body wherever it hits the visual mesh."""
    import pybullet as p

    from drivers.types import Pose
    from sim_drivers.scene import part_body

    m = workpieces.get(name)
    assert len(m.collision_paths) <= 16
    cid = p.connect(p.DIRECT)
    try:
        body = part_body(cid, m, Pose((0, 0, 0)), mass=0.0)
        assert len(p.getCollisionShapeData(body, -1, physicsClientId=cid)) == len(m.collision_paths)
        mesh = trimesh.load(m.mesh_path)
        lo, hi = mesh.bounds
        xs = np.linspace(lo[0], hi[0], 21)[1:-1]
        ys = np.linspace(lo[1], hi[1], 9)[1:-1]
        starts = np.array([(x, y, hi[2] + 0.05) for x in xs for y in ys])
        dirs = np.tile([0.0, 0.0, -1.0], (len(starts), 1))
        on_mesh = mesh.ray.intersects_any(starts, dirs)
        hits = p.rayTestBatch(starts.tolist(), (starts + dirs * (hi[2] + 0.1)).tolist(),
                              physicsClientId=cid)
        on_col = np.array([h[0] == body for h in hits])
        assert on_col[on_mesh].mean() > 0.97
    finally:
        p.disconnect(cid)


def test_the_cache_is_keyed_by_the_generator_libraries(monkeypatch) -> None:
    """Files generated with other versions of the geometry libraries are not reused (a manifold3d
    release rounded the insole differently in the 7th digit: enough to change a seeded run)."""
    import workpieces as wp

    real = wp.cache_dir()
    version = wp.metadata.version
    wp._source_hash.cache_clear()
    monkeypatch.setattr(wp.metadata, "version",
                        lambda lib: "0.0.1" if lib == "manifold3d" else version(lib))
    try:
        assert wp.cache_dir() != real
    finally:
        monkeypatch.undo()
        wp._source_hash.cache_clear()
    assert wp.cache_dir() == real

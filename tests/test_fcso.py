"""FCSO unit tests: config errors, set-operator filter, RLES, pads, sampler, the bunny run."""
from __future__ import annotations

import numpy as np
import pytest

manifold3d = pytest.importorskip("manifold3d")
pytest.importorskip("open3d")

from design import config, parts, pipeline, quality, setops  # noqa: E402
from design.sampler import PadGrid  # noqa: E402

MM = 1e-3
L, W, T, D = 20 * MM, 20 * MM, 5 * MM, 4 * MM


def test_config_errors_name_file_and_line():
    text = "parts:\n  - name: b\n    source: bunny\nsample:\n  length_mm: -1\n  bogus: 3\n"
    with pytest.raises(config.ConfigError) as e:
        config.parse(text, "f.yaml")
    msg = str(e.value)
    assert "f.yaml:5: sample.length_mm" in msg
    assert "f.yaml:6: sample.bogus: unknown key" in msg


def test_config_d_must_be_below_t():
    with pytest.raises(config.ConfigError, match="penetration_mm"):
        config.parse("parts: [{name: a, source: bunny}]\nsample: {thickness_mm: 3, penetration_mm: 4}\n")


def test_config_yaml_syntax_error_has_line():
    with pytest.raises(config.ConfigError, match=r"x.yaml:\d: YAML syntax error"):
        config.parse("parts:\n  - [unclosed\n", "x.yaml")


def _grid():
    return PadGrid.make(L, W, 0.5 * MM)


def test_flat_face_is_bad_and_gives_flat_pad():
    S = setops.sample_box(L, W, T)
    slab = setops.box(np.array([-L, -T - 0.01, -0.01]), np.array([L, -T + D, W + 0.01]))
    inter = slab ^ S
    g = _grid()
    h = np.full((len(g.z), len(g.x)), D)
    geo = setops.label_geometry(inter, h, h > 0, g.x, g.z, L, W, T, D, 0.1, 10.0)
    assert not geo.good and geo.ratio < 0.01
    pad, d_b = setops.fingerpad([geo], L, W, T, D, 1.5)
    assert pad.volume() == pytest.approx(L * W * (T - D), rel=1e-6)  # case 2: T - D thick


def test_groove_is_good_and_carved():
    # a flat face with a V groove 2 mm deep running along z: R > th, d_n = 2 mm
    S = setops.sample_box(L, W, T)
    tri = manifold3d.CrossSection([[(-3 * MM, -T + D + 1e-4), (0, -T + D - 2 * MM), (3 * MM, -T + D + 1e-4)]])
    groove = manifold3d.Manifold.extrude(tri, W + 2 * MM).translate((0, 0, -MM))
    slab = setops.box(np.array([-L, -T - 0.01, -0.01]), np.array([L, -T + D, W + 0.01])) - groove
    inter = slab ^ S
    g = _grid()
    X = g.x[None, :].repeat(len(g.z), 0)
    h = np.where(np.abs(X) < 3 * MM, D - 2 * MM * (1 - np.abs(X) / (3 * MM)), D)
    geo = setops.label_geometry(inter, h, h > 0, g.x, g.z, L, W, T, D, 0.01, 10.0)
    assert geo.good and geo.depth == pytest.approx(2 * MM, abs=0.3 * MM)
    pad, _ = setops.fingerpad([geo], L, W, T, D, 1.5)
    # the pad gains a ridge that fills the groove: more volume than the flat T - D pad
    assert pad.volume() > L * W * (T - D) + 0.5 * 6 * MM * 2 * MM * W * 0.8


def test_mixed_case_adds_block_with_d_b():
    S = setops.sample_box(L, W, T)
    good = setops.Geometry(setops.box(np.array([-L / 2, -T, 0]), np.array([0, -T + D, W])) ^ S,
                           0.5, 1 * MM, 1 * MM, True, "")
    bad = setops.Geometry(setops.box(np.array([-L / 2, -T, 0]), np.array([L / 2, -T + D, W])) ^ S,
                          0.0, 0.0, 0.0, False, "")
    pad, d_b = setops.fingerpad([good, bad], L, W, T, D, 1.5)
    assert d_b == pytest.approx(1.5 * MM)
    # B's face lies at D - d_B: the right half keeps (T - (D - d_B)) of material
    right = pad ^ setops.box(np.array([0, -T, 0]), np.array([L / 2, 0, W]))
    assert right.volume() == pytest.approx(L / 2 * W * (T - (D - d_b)), rel=1e-4)


def test_rles_flat_vs_varied():
    flat = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    assert quality.rles(flat) == pytest.approx(np.sqrt(2), abs=0.01)
    rng = np.random.default_rng(0)
    v = rng.normal(size=(400, 3))
    assert quality.rles(v) < 0.4
    cone = np.array([[np.cos(a), np.sin(a) * np.sin(b), np.sin(a) * np.cos(b)]
                     for a in np.radians([0, 20, 40]) for b in np.linspace(0, 2 * np.pi, 12)])
    r = quality.rles(np.vstack([cone, -cone]))
    assert quality.rles(flat) > r > 0.5  # more spread -> smaller RLES


def test_volume_ratio():
    b = setops.box(np.zeros(3), np.ones(3) * MM)
    assert setops.volume_ratio(b) == pytest.approx(0.0, abs=1e-6)
    wedge = manifold3d.Manifold.extrude(manifold3d.CrossSection([[(0, 0), (MM, 0), (0, MM)]]), MM)
    assert setops.volume_ratio(wedge) == pytest.approx(0.5, abs=1e-4)


def test_generated_parts_dimensions():
    c = parts.intricate_cube()
    assert c.is_volume and np.allclose(c.extents, 30 * MM, atol=1e-6)
    l = parts.l_shape()
    assert l.is_volume and np.allclose(sorted(l.extents), sorted([116 * MM, 60 * MM, 36 * MM]), atol=1e-6)
    b = parts.bunny()
    assert np.allclose(sorted(b.extents), sorted([65 * MM, 50 * MM, 65 * MM]), atol=1e-6)


def test_bunny_pipeline_table_and_watertight_fingers(tmp_path):
    cfg = config.load("design/configs/bunny.yaml")
    cfg.output.dir = str(tmp_path)
    cfg.output.renders = False
    res = pipeline.run(cfg)
    n1, n2 = (len(p.kept) for p in res.poses)
    assert res.n_candidates == n1 * n2 >= 1
    qs = [c.Q for c in res.candidates]
    assert res.best.Q == max(qs)
    assert all(c.Q == pytest.approx(min(c.E)) for c in res.candidates)
    assert all(c.ok for c in res.checks.values())
    import trimesh
    f = trimesh.load(tmp_path / "finger_left.stl")
    assert f.is_watertight and len(f.split(only_watertight=False)) == 1
    assert (tmp_path / "table.txt").read_text().count("\n") >= res.n_candidates + 1


def test_unknown_pose_index_is_clear():
    cfg = config.parse("parts: [{name: c, source: intricate_cube, poses: {indices: [0, 9]}}]\n")
    with pytest.raises(pipeline.FCSOError, match="out of range"):
        pipeline.run(cfg, write=False)


def test_cli_bad_config_exit_code(tmp_path, capsys):
    from design import cli
    p = tmp_path / "bad.yaml"
    p.write_text("parts:\n  - name: x\n    source: bunny\n    poses: {count: 0}\n")
    assert cli.main([str(p)]) == 2
    err = capsys.readouterr().err
    assert "bad.yaml:4" in err and "Traceback" not in err


def test_octree_pieces_do_not_bridge_gaps_and_keep_volume():
    import trimesh
    from design import grasp_test as gt
    two = setops.box(np.zeros(3), np.array([10, 10, 10]) * MM) + setops.box(
        np.array([0, 0, 10]) * MM, np.array([3, 10, 20]) * MM)   # an L, non-convex
    two = two + setops.box(np.array([20, 0, 0]) * MM, np.array([25, 10, 10]) * MM)  # apart
    mesh = setops.to_trimesh(two)
    pieces = gt.octree_pieces(mesh, min_cell=1e-3, max_dev=1e-6)
    vol = sum(trimesh.convex.convex_hull(p).volume for p in pieces)
    assert vol == pytest.approx(two.volume(), rel=0.02)
    gap = np.array([[15 * MM, 5 * MM, 5 * MM], [8 * MM, 5 * MM, 15 * MM]])  # air points
    assert not any(trimesh.convex.convex_hull(p).contains(gap).any() for p in pieces)


def test_rig_fingers_are_synchronised():
    pytest.importorskip("pybullet")
    import pybullet as pb
    from design import grasp_test as gt
    finger = gt.flat_pad_finger(parts.flat_finger(), L, W, T, D)
    part = parts.intricate_cube()
    part.apply_translation([0.2, 0, 0.015])  # far away: the fingers close on nothing
    sim = gt.Sim(gt.Plan(part, np.zeros(3), 0, {-1: finger, 1: finger}), gt.RigSpec())
    try:
        sim.palm_at(np.array([0, 0, 0.2]))
        pb.setJointMotorControlArray(sim.gripper, [0], pb.POSITION_CONTROL, targetPositions=[0.015],
                                     forces=[20], physicsClientId=sim.cid)
        pb.setJointMotorControlArray(sim.gripper, [1], pb.VELOCITY_CONTROL, targetVelocities=[0],
                                     forces=[0], physicsClientId=sim.cid)
        sim.step(240)
        q0, q1 = sim.closure()
        assert q0 == pytest.approx(0.015, abs=1e-3) and q1 == pytest.approx(q0, abs=2e-4)
    finally:
        sim.close()


def test_convex_pieces_are_exact_for_a_countersunk_block():
    from design import convex
    s = 10 * MM
    body = setops.box(np.zeros(3), np.array([s, s, s]))
    pit = manifold3d.Manifold.cylinder(4 * MM + 1e-4, 2 * MM, 6 * MM, 4).translate((s / 2, s / 2, s - 4 * MM))
    solid = body - pit
    pieces = convex.convex_pieces(solid, tol=2e-5)
    import trimesh
    hulls = [trimesh.convex.convex_hull(p) for p in pieces]
    # a partition: the volumes add up, and no hull reaches into the countersink
    assert sum(h.volume for h in hulls) == pytest.approx(solid.volume(), rel=1e-4)
    air = np.array([[s / 2, s / 2, s - 1 * MM], [s / 2 + 3.5 * MM, s / 2, s - 0.3 * MM]])
    assert not any(h.contains(air).any() for h in hulls)
    for h in hulls:  # the hulls are the pieces: the decomposition is exact to 1e-4 of volume
        assert convex.concavity(h.vertices, h.faces)[0] < 1e-9


def _cube_plan(flat: bool):
    from design import grasp_test as gt
    cfg = config.load("design/configs/cube.yaml")
    cfg.output.renders = False
    res = pipeline.run(cfg, write=False)
    pair = res.poses[0].kept[res.best.choice[0]]
    return gt.plan_from_result(res, 0, flat), cfg.gripper.opening_mm * MM / 2 - pair.width / 2


def test_rig_margins_and_part_placement_are_honoured():
    """pybullet keeps a 1 mm margin on multibody links and resets bodies by their COM: the rig
    must undo both (the flat pad touches at the designed closure, the part lies where placed)."""
    pytest.importorskip("pybullet")
    import pybullet as pb
    from design import grasp_test as gt
    plan, q_design = _cube_plan(flat=True)
    sim = gt.Sim(plan, gt.RigSpec(margin=1e-5))
    try:
        sim.place_part(0.0, np.zeros(3))
        p, R = sim.part_pose()
        assert np.allclose(p, 0, atol=1e-9) and R.magnitude() < 1e-9
        pb.resetBasePositionAndOrientation(sim.gripper, (plan.centre + [0, 0, sim.rig.palm_height]).tolist(),
                                           sim.palm_orn, physicsClientId=sim.cid)
        sim.set_closure(q_design - 0.5 * MM)
        assert sim.finger_gap() == pytest.approx(0.5 * MM, abs=0.05 * MM)
    finally:
        sim.close()


def test_fcso_pad_seats_at_the_designed_closure():
    """The exact convex pieces let the carved pad reach its designed seat in the countersink
    (the octree hulls of the first rig overlapped it by 1.6 mm there)."""
    pytest.importorskip("pybullet")
    import pybullet as pb
    from design import grasp_test as gt
    plan, q_design = _cube_plan(flat=False)
    sim = gt.Sim(plan, gt.RigSpec(margin=1e-5))
    try:
        sim.place_part(0.0, np.zeros(3))
        pb.resetBasePositionAndOrientation(sim.gripper, (plan.centre + [0, 0, sim.rig.palm_height]).tolist(),
                                           sim.palm_orn, physicsClientId=sim.cid)
        sim.set_closure(q_design - 0.3 * MM)
        assert sim.finger_gap() > 0  # walls and base still apart 0.3 mm before the seat
        sim.set_closure(q_design + 0.1 * MM)
        assert sim.finger_gap() < 0
    finally:
        sim.close()


def test_flat_fingers_hold_by_coulomb_friction():
    """Flat pads slip when the push exceeds mu * 2 * grip force (Bullet multiplies the two
    bodies' coefficients, so the rig must give the part 1 and the pads mu)."""
    pytest.importorskip("pybullet")
    from design import grasp_test as gt
    plan, _ = _cube_plan(flat=True)
    rig = gt.RigSpec(dt=1 / 240, solver_iterations=60)  # friction capacity needs no fine step
    st = gt.stability_test(plan, rig, max_force=20.0, ramp_s=1.0, yaws=(0.0,), lift=0.02)
    coulomb = rig.mu * 2 * rig.grip_force  # 12 N
    assert st.slipped == [True]
    assert 0.7 * coulomb < st.holding_force_n < 1.3 * coulomb

"""Collision model, planner and timing on the decaking cell (cells/sim.yaml)."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from cell.cellconfig import load_cell_config
from drivers.errors import DriverError
from drivers.types import Pose
from planning.cell_moves import INSOLE_HALF, decaking_moves
from planning.collision import CollisionModel
from planning.errors import GoalInCollision, IKFailed, StartInCollision
from planning.planner import Planner, PlanningConfig
from planning.timing import time_parametrize

MARGIN = 0.01


@pytest.fixture(scope="module")
def cell():
    return load_cell_config("cells/sim.yaml", check_adapters=False)


@pytest.fixture(scope="module")
def model(cell):
    m = CollisionModel(cell.world, margin=MARGIN)
    yield m
    m.close()


@pytest.fixture(scope="module")
def planner(model):
    return Planner(model, PlanningConfig(margin_m=MARGIN, time_limit_s=5.0))


@pytest.fixture
def empty_hand(model):
    model.detach()
    yield model
    model.detach()


def _moves(cell):
    return {m.name: m for m in decaking_moves(cell.stations)}


def _limits_ok(planner, timed):
    t, P, V, A = timed.times, timed.positions, timed.velocities, timed.accelerations
    assert np.all(P >= planner.lower - 1e-9) and np.all(P <= planner.upper + 1e-9)
    dt = np.diff(t)
    assert np.all(dt > 0)
    fd_v = np.abs(np.diff(P, axis=0)) / dt[:, None]
    assert np.all(fd_v <= planner.vmax * 1.001), "finite-difference speed above a joint limit"
    assert np.all(np.abs(V) <= planner.vmax * 1.001)
    assert np.all(np.abs(A) <= planner.amax * 1.001)
    jerk = np.abs(np.diff(A, axis=0)) / dt[:, None]
    assert np.all(jerk <= planner.jmax * 1.02), "jerk above the limit"


def _fine_clear(model, P, step=0.0025):
    """Independent re-check of every executed segment at a quarter of the planner's resolution.
    The planner keeps the full margin at the configurations it checked; between two of them the
    clearance may dip by what the arm sweeps in one step, so here: never closer than half the
    margin, and never in contact."""
    for a, b in zip(P[:-1], P[1:]):
        n = max(1, int(np.ceil(np.max(np.abs(b - a)) / step)))
        for s in np.linspace(0.0, 1.0, n + 1):
            hit = model.check(a + s * (b - a))
            assert hit is None or hit.distance > MARGIN / 2, f"collision {hit} at s={s:.3f}"


def test_grown_shapes_agree_with_closest_points(cell, empty_hand):
    """The one-pass broad-phase check must find every pair pybullet's exact closest-point query
    finds within the margin on the plain (not grown) geometry."""
    plain = CollisionModel(cell.world, margin=0.0)
    rng = np.random.default_rng(3)
    missed = 0
    try:
        for q in rng.uniform(plain.spec.lower, plain.spec.upper, (150, 6)):
            plain.set_joints(q)
            exact = False
            for body, name in plain.obstacles.items():
                for c in p.getClosestPoints(plain.arm, body, MARGIN, physicsClientId=plain.client):
                    if not (name == "table" and c[3] == -1):
                        exact = True
            for a, b in empty_hand._self_pairs:
                if p.getClosestPoints(plain.arm, plain.arm, 2 * MARGIN, linkIndexA=a, linkIndexB=b,
                                      physicsClientId=plain.client):
                    exact = True
            if exact and empty_hand.check(q) is None:
                missed += 1
    finally:
        plain.close()
    assert missed == 0


def test_carry_to_brush_is_collision_free_within_limits(cell, model, planner):
    moves = _moves(cell)
    q_pick = planner.ik(moves["pick_0"].goal, model.home)
    model.attach_box("part", INSOLE_HALF)
    try:
        goal = moves["brush_0"].goal
        move = planner.plan_move(q_pick, goal, retreat=0.06)
        _fine_clear(model, move.timed.positions)
    finally:
        model.detach()
    _limits_ok(planner, move.timed)
    end = model.kinematics.fk(move.timed.positions[-1])
    assert np.linalg.norm(end[:3, 3] - goal[:3, 3]) < 1e-3
    cos = (np.trace(end[:3, :3].T @ goal[:3, :3]) - 1.0) / 2.0
    assert np.arccos(np.clip(cos, -1.0, 1.0)) < 2e-3  # orientation within 2 mrad
    assert np.allclose(move.timed.velocities[-1], 0.0, atol=1e-6)


def test_blocked_straight_move_is_planned_around(cell, model, planner, empty_hand):
    """Pick in the origin bin -> flipper exit tray: the straight joint line sweeps through the
    flipper; the planner must go around it."""
    moves = _moves(cell)
    q_a = planner.ik(moves["pick_0"].goal, model.home)
    q_b = planner.ik(moves["flipper_exit_0"].goal, q_a)
    straight_clear = model.segment_clear(q_a, q_b, 0.01)[0]
    assert not straight_clear
    rrt_only = Planner(model, PlanningConfig(margin_m=MARGIN, time_limit_s=5.0, via_heights_m=[]))
    for pl, how in ((planner, ("lift_over", "rrt_connect", "reused")),
                    (rrt_only, ("rrt_connect",)),
                    (rrt_only, ("reused",))):  # the same move again: the earlier path, re-checked
        move = pl.plan_move(q_a, q_b, goal_is_pose=False)
        assert move.method in how
        _fine_clear(model, move.timed.positions)
        _limits_ok(pl, move.timed)
        assert np.max(np.abs(move.timed.positions[-1] - q_b)) < 1e-6


def test_goal_inside_bin_wall_fails_with_the_wall_named(cell, model, planner, empty_hand):
    ob = cell.stations["origin_bin"]
    inner_x = 0.30  # world.scene origin_bin inner_mm[0]
    wall = Pose.from_xyz_rpy(ob.position[0] + inner_x / 2 + 0.004, ob.position[1], 0.05,
                             np.pi, 0.0, 0.0).as_matrix()
    with pytest.raises(GoalInCollision) as err:
        planner.plan_move(model.home, wall)
    assert "origin_bin" in str(err.value) and "goal" in str(err.value)
    assert isinstance(err.value, DriverError)


def test_start_in_collision_and_unreachable_goal(cell, model, planner, empty_hand):
    bad = planner.ik(Pose.from_xyz_rpy(0.36, -0.18, -0.01, np.pi, 0, 0).as_matrix(), model.home)
    with pytest.raises(StartInCollision) as err:
        planner.plan_move(bad, model.home, goal_is_pose=False)
    assert "origin_bin" in str(err.value) or "table" in str(err.value)
    with pytest.raises(IKFailed) as err:
        planner.plan_move(model.home, Pose.from_xyz_rpy(1.5, 0, 0.3, np.pi, 0, 0).as_matrix())
    assert "reach" in str(err.value)


def test_rest_to_rest_timing_stays_on_the_segments(planner):
    W = np.array([[0, 0, 0, 0, 0, 0], [1.0, 0.5, 0, 0, 0, 0], [2.0, -0.5, 0.8, 0, 0, 0]], float)  # joint 1 keeps going
    timed = time_parametrize(W, planner.vmax, planner.amax, planner.jmax, blend=False)
    _limits_ok(planner, timed)
    assert not timed.blended
    # every sample lies on one of the two straight segments
    for q in timed.positions:
        on = []
        for a, b in zip(W[:-1], W[1:]):
            d = b - a
            s = np.clip((q - a) @ d / (d @ d), 0, 1)
            on.append(np.linalg.norm(a + s * d - q))
        assert min(on) < 1e-6
    blended = time_parametrize(W, planner.vmax, planner.amax, planner.jmax, blend=True)
    _limits_ok(planner, blended)
    assert blended.blended and blended.duration < timed.duration


def test_rounded_corners_keep_the_limits_and_save_time(planner):
    """A lift (shoulder and elbow), a swing (base) and a descent: stopped at both corners, then
    rounded (blend_corners): every sample within the joint limits, the ends exact and at rest,
    faster; a turn that does not fit (collision, TCP cap) keeps its stop."""
    W = np.array([[0, 0, 0, 0, 0, 0], [0, -0.3, 0.4, 0, 0, 0], [1.5, -0.3, 0.4, 0, 0, 0],
                  [1.5, 0, 0, 0, 0, 0]], float)
    kw = dict(blend=True, lower=planner.lower, upper=planner.upper, corners="rest")
    stopped = time_parametrize(W, planner.vmax, planner.amax, planner.jmax, **kw)
    offered = []

    def fits(P, V, A):
        offered.append(len(P))
        return True
    rounded = time_parametrize(W, planner.vmax, planner.amax, planner.jmax, corner_fits=fits, **kw)
    refused = time_parametrize(W, planner.vmax, planner.amax, planner.jmax,
                               corner_fits=lambda P, V, A: False, **kw)
    for timed in (stopped, rounded, refused):
        _limits_ok(planner, timed)
        assert np.allclose(timed.positions[0], W[0]) and np.allclose(timed.positions[-1], W[-1])
        assert np.allclose(timed.velocities[-1], 0.0, atol=1e-6)
    assert offered
    assert rounded.duration < stopped.duration - 0.2, (rounded.duration, stopped.duration)
    assert refused.duration == pytest.approx(stopped.duration)
    # the stopped timing passes both corners at rest, the rounded one never stops on the way
    def slowest_between_ramps(timed):
        speed = np.max(np.abs(timed.velocities), axis=1)
        moving = np.flatnonzero(speed > 0.3)
        return float(np.min(speed[moving[0]:moving[-1] + 1]))
    assert slowest_between_ramps(stopped) < 1e-9
    assert slowest_between_ramps(rounded) > 0.05
    # inside the corner: never further from the polyline than the corner cut
    assert max(_off_path(q, W) for q in rounded.positions) < 0.35


def _off_path(q, W):
    """Joint-space distance of q from the polyline W."""
    W = np.asarray(W, float)
    a, d = W[:-1], np.diff(W, axis=0)
    s = np.clip(np.einsum("ij,ij->i", q - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-18), 0, 1)
    return float(np.min(np.linalg.norm(a + s[:, None] * d - q, axis=1)))


def test_rounded_planned_moves_are_clear_and_not_slower(cell, model):
    """The cell's moves planned with and without rounded corners: the rounded ones are clear at
    a quarter of the resolution, within the limits and the TCP cap, and none is slower."""
    plain = Planner(model, PlanningConfig(margin_m=MARGIN, time_limit_s=5.0, blend_stops=False),
                    max_tcp_speed=cell.safety.max_tcp_speed)
    rounded = Planner(model, PlanningConfig(margin_m=MARGIN, time_limit_s=5.0, blend_stops=True),
                      max_tcp_speed=cell.safety.max_tcp_speed)
    q = np.asarray(model.home, float)
    total = {"plain": 0.0, "rounded": 0.0}
    try:
        for mv in decaking_moves(cell.stations)[:7]:
            if mv.holding:
                model.attach_box("part", INSOLE_HALF)
            else:
                model.detach()
            a = plain.plan_move(q, mv.goal, retreat=mv.retreat, approach=mv.approach)
            hit = model.check(a.path[0])   # a part just picked lies on its support (plan_move)
            touching = {frozenset((hit.a, hit.b))} if hit is not None and "held part" in str(hit) else None
            b = rounded.time(a.path, touching)
            # the turns leave the checked path: re-check them (the rest is the plain path, whose
            # ends may lie within the line margin of a station)
            off = np.array([_off_path(q, a.timed.positions) > 1e-4 for q in b.positions])
            for i in np.flatnonzero(off[1:] | off[:-1]):
                _fine_clear(model, b.positions[i:i + 2])
            _limits_ok(rounded, b)
            assert float(np.max(rounded.tcp_speed(b))) <= rounded.max_tcp_speed + 1e-6
            assert b.duration <= a.timed.duration + 1e-6, mv.name
            total["plain"] += a.timed.duration
            total["rounded"] += b.duration
            q = a.timed.positions[-1]
    finally:
        model.detach()
    assert total["rounded"] < total["plain"] - 0.3, total


def test_planner_service_from_cell_config(cell):
    """`planning:` absent or disabled -> no service (straight moves stay); a bad key -> a clear
    message naming the key; enabled -> plans on its worker thread."""
    from types import SimpleNamespace

    from cell.context import RunContext
    from planning.service import planner_service

    def ctx(planning):
        return RunContext({}, clock=None, config=SimpleNamespace(world=cell.world, planning=planning))

    assert planner_service(ctx(None)) is None
    assert planner_service(ctx({"enabled": False})) is None
    with pytest.raises(DriverError) as err:
        planner_service(ctx({"margin": 0.01}))
    assert "planning.margin" in str(err.value)
    c = ctx({"margin_m": 0.01})
    svc = planner_service(c)
    try:
        assert planner_service(c) is svc
        fut = svc.submit(svc.model.home, _moves(cell)["pick_0"].goal, approach=0.06)
        move = fut.result(timeout=30)
        assert move.method.endswith("approach") and move.timed.duration > 0
    finally:
        svc.close()


def test_batched_tcp_speed_matches_the_jacobian(model, planner):
    from planning.timing import TimedPath

    rng = np.random.default_rng(4)
    Q = rng.uniform(model.spec.lower, model.spec.upper, (40, 6))
    V = rng.normal(size=(40, 6))
    ref = [np.linalg.norm(model.kinematics.jacobian(q)[0][:3] @ v) for q, v in zip(Q, V)]
    timed = TimedPath(np.arange(40.0), Q, V, np.zeros_like(V), blended=False)
    assert np.allclose(planner.tcp_speed(timed), ref, atol=1e-12)


def test_bad_planning_section_is_reported_with_file_and_line(tmp_path):
    from pathlib import Path

    from cell.cellconfig import check_cell_config

    text = Path("cells/sim.yaml").read_text()
    assert "planning:\n  enabled: true\n" in text
    bad = text.replace("planning:\n  enabled: true\n",
                       "planning:\n  margin_m: 0.01\n  time_limt_s: 2\n  resolution_rad: -1\n")
    path = tmp_path / "cell.yaml"
    path.write_text(bad)
    _, problems = check_cell_config(path, check_adapters=False)
    msgs = {p.message: p.src.line for p in problems.items}
    assert any("time_limt_s" in m and "time_limit_s" in m for m in msgs)
    assert any("resolution_rad" in m and "greater than 0" in m for m in msgs)
    assert all(line > 0 for line in msgs.values())


def test_thinned_cartesian_line_stays_on_the_line_and_is_faster(planner, empty_hand):
    """An approach line cut into 5 mm steps is timed through every vertex at zero acceleration;
    thin_line keeps only the chords a straight joint move can take within 0.5 mm of the line."""
    from behaviors.common import tool_down
    goal = tool_down((0.36, -0.18, 0.05), 0.3).as_matrix()
    above = goal.copy()
    above[2, 3] += 0.06
    q_above = planner.ik(above, np.radians([-30, 20, 90, 0, 70, 0]))
    line = planner.cartesian_line(q_above, goal, "approach")
    thin = planner.thin_line(line)
    assert 2 <= len(thin) < len(line) // 3
    assert np.allclose(thin[0], line[0]) and np.allclose(thin[-1], line[-1])
    # the executed chords (dense samples) stay within the tolerance of the straight TCP line
    a, b = planner.kin.fk(line[0])[:3, 3], planner.kin.fk(line[-1])[:3, 3]
    u = (b - a) / np.linalg.norm(b - a)
    for q0, q1 in zip(thin[:-1], thin[1:]):
        for s in np.linspace(0, 1, 21):
            x = planner.kin.fk(q0 + s * (q1 - q0))[:3, 3] - a
            assert np.linalg.norm(x - np.dot(x, u) * u) <= 0.0005 + 1e-6
    slow, fast = planner.time(line), planner.time(thin)
    _limits_ok(planner, fast)
    assert fast.duration < 0.75 * slow.duration


def test_station_lines_keep_the_line_margin_not_the_free_move_margin(model, empty_hand):
    """A pick point beside the exit tray's wall: the cup's straight descent passes 8 mm from the
    flipper, inside the free moves' 10 mm margin; the line is checked at line_margin_m (4 mm) and
    starts higher where its top would be too near (planning/planner.py _approach)."""
    from behaviors.common import tool_down
    goal = tool_down((0.054, 0.391, 0.059), 1.57).as_matrix()
    q = np.asarray(model.home, float)
    strict = Planner(model, PlanningConfig(margin_m=MARGIN, line_margin_m=MARGIN))
    with pytest.raises(GoalInCollision):
        strict.plan_move(q, goal, approach=0.03)
    r = Planner(model, PlanningConfig(margin_m=MARGIN)).plan_move(q, goal, approach=0.03)
    assert "approach" in r.method
    with model.reduced_margin(0.004):                  # the line's end holds the line margin
        model.check(q)                                 # (fresh contacts: see docs/planning.md)
        assert model.check(r.path[-1]) is None


def test_a_wrist_near_its_limit_is_unwound_on_the_way_to_the_goal(cell, model, planner, empty_hand):
    """IK follows its seed: a goal planned from a wrist already near -360 deg stays there, and the
    force path that starts at it cannot move (seed 4 of the 3-part bench). The planner's goal
    turns J6 a turn back; the same pose."""
    lo, hi = planner.lower, planner.upper
    assert hi[5] - lo[5] > 2 * np.pi    # the VS060's J6 turns +-360 deg
    q = np.array([0.3, 0.9, 1.4, 0.1, -0.6, np.radians(-350.0)])
    un = planner.wrist_unwound(q)
    assert un[5] == pytest.approx(q[5] + 2 * np.pi) and np.allclose(un[:5], q[:5])
    assert np.allclose(model.kinematics.fk(un), model.kinematics.fk(q), atol=1e-9)
    mid = np.array([0.3, 0.9, 1.4, 0.1, -0.6, np.radians(-200.0)])
    assert np.allclose(planner.wrist_unwound(mid), mid)      # far enough from the limit: as it is
    goal = model.kinematics.fk(q)
    start = q.copy()
    start[0] += 0.3
    move = planner.plan_move(start, goal)
    end = move.timed.positions[-1]
    assert np.degrees(min(end[5] - lo[5], hi[5] - end[5])) > 60.0
    assert np.allclose(model.kinematics.fk(end)[:3, 3], goal[:3, 3], atol=1e-3)
    _limits_ok(planner, move.timed)

"""sim.arm against the Arm interface contract, on a real pybullet world (headless)."""
from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from cell.clock import SimClock
from drivers.errors import InvalidCommand, ProtectiveStop, SafetyLimit
from drivers.registry import CellResources, create_device
from drivers.types import JobState, JointTrajectory, Pose
from sim_drivers.robots import Kinematics, chain, ik, urdf_path

DOWN = (1.0, 0.0, 0.0, 0.0)  # tool z pointing down (180 deg about x)
SAFETY = {"max_tcp_speed": 1.0, "max_contact_force": 150.0,
          "workspace_min": [-0.8, -0.8, -0.05], "workspace_max": [0.8, 0.8, 1.2]}


def make_cell(world: dict | None = None, safety: dict | None = None, seed: int = 3):
    cfg = {"tick_hz": 50, "seed": seed, "world": {"physics_hz": 250, "scene": None, **(world or {})},
           "safety": SAFETY if safety is None else safety}
    clock = SimClock()
    res = CellResources(clock, cfg, seed)
    arm = create_device("arm", "sim.arm", {}, res)
    return clock, res, arm, res.get("sim_world")


def run(clock, job, t_max=10.0, each=None):
    t0 = clock.now()
    while job.poll() is JobState.RUNNING and clock.now() - t0 < t_max:
        clock.wait_tick(0.02)
        if each is not None:
            each()
    return job


def add_box(world, center, half, mass=0.0, rpy=(0, 0, 0)):
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=world.client)
    return p.createMultiBody(mass, col, basePosition=center,
                             baseOrientation=p.getQuaternionFromEuler(rpy), physicsClientId=world.client)


@pytest.fixture
def cell():
    clock, res, arm, world = make_cell()
    yield clock, arm, world
    res.close()


@pytest.mark.parametrize("model", ["vs060", "ur5e"])
def test_numpy_fk_matches_pybullet(model):
    cid = p.connect(p.DIRECT)
    try:
        body = p.loadURDF(str(urdf_path(model)), useFixedBase=True, physicsClientId=cid)
        kin = Kinematics(model)
        rng = np.random.default_rng(0)
        spec = chain(model)
        flange = p.getNumJoints(body, physicsClientId=cid) - 1
        for _ in range(5):
            q = rng.uniform(np.maximum(spec.lower, -3), np.minimum(spec.upper, 3))
            for j, v in enumerate(q):
                p.resetJointState(body, j, v, physicsClientId=cid)
            ls = p.getLinkState(body, flange, computeForwardKinematics=True, physicsClientId=cid)
            T = kin.fk(q)
            assert np.allclose(ls[4], T[:3, 3], atol=1e-6)
            R = np.array(p.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
            assert np.allclose(R, T[:3, :3], atol=1e-5)
    finally:
        p.disconnect(cid)


def test_published_dimensions():
    # VS060: 605 mm from the shoulder to the wrist centre when stretched; UR5e: 0.425 + 0.3922
    vs = Kinematics("vs060")
    frames, _ = vs.frames(np.zeros(6))
    assert math.isclose(frames[4][2, 3] - frames[1][2, 3], 0.305 + 0.300, abs_tol=1e-9)
    ur = Kinematics("ur5e")
    frames, _ = ur.frames(np.zeros(6))
    assert math.isclose(np.linalg.norm(frames[3][:3, 3] - frames[1][:3, 3]), 0.425 + 0.3922, abs_tol=1e-9)
    assert math.degrees(chain("vs060").joints[0].upper) == pytest.approx(170.0)
    assert math.degrees(chain("ur5e").joints[2].upper) == pytest.approx(180.0)


@pytest.mark.parametrize("model", ["vs060", "ur5e"])
def test_ik_round_trip_and_unreachable(model):
    spec = chain(model)
    kin = Kinematics(model)
    q = np.asarray(spec.home) + 0.2
    T = kin.fk(q)
    sol = ik(model, T, seed=spec.home)
    assert sol is not None
    assert np.allclose(kin.fk(sol), T, atol=1e-4)
    far = Pose((2.0, 0.0, 0.3), DOWN)
    assert ik(model, far, seed=spec.home) is None


def test_move_joints_reaches_target_and_respects_speed(cell):
    clock, arm, world = cell
    q0 = np.array(arm.state().joint_positions)
    q1 = q0 + np.array([0.8, 0.3, -0.3, 0.6, 0.3, 1.0])
    speeds = []
    job = run(clock, arm.move_joints(q1, speed=1.5, accel=4.0),
              each=lambda: speeds.append(np.abs(arm.state().joint_velocities)))
    assert job.state is JobState.SUCCEEDED, job.error
    assert np.max(np.abs(np.array(arm.state().joint_positions) - q1)) < 2e-3
    assert np.max(speeds) <= 1.5 * 1.05  # never above the commanded joint speed
    # the largest move (1.0 rad at 1.5 rad/s, 4 rad/s^2) needs at least 1.0/1.5 + 1.5/4 s
    assert clock.now() >= 1.0 / 1.5 + 1.5 / 4.0 - 0.05


def test_move_linear_stays_on_line_and_speed(cell):
    clock, arm, world = cell
    run(clock, arm.move_joints(arm.inverse_kinematics(Pose((0.35, -0.1, 0.30), DOWN)), 2.0, 5.0))
    a = np.array(arm.state().tcp_pose.position)
    b = np.array([0.35, 0.15, 0.20])
    dev, vmax = [], []

    def sample():
        s = arm.state()
        x = np.array(s.tcp_pose.position)
        u = (b - a) / np.linalg.norm(b - a)
        dev.append(np.linalg.norm((x - a) - ((x - a) @ u) * u))
        vmax.append(s.tcp_speed)

    job = run(clock, arm.move_linear(Pose(tuple(b), DOWN), speed=0.2, accel=1.0), each=sample)
    assert job.state is JobState.SUCCEEDED, job.error
    assert np.linalg.norm(np.array(arm.state().tcp_pose.position) - b) < 1e-3
    assert max(dev) < 2e-3
    assert max(vmax) < 0.2 * 1.1


def test_unreachable_and_unsafe_commands_fail_typed(cell):
    clock, arm, world = cell
    job = arm.move_linear(Pose((0.5, 0.0, 1.0), DOWN), 0.2, 1.0)  # beyond reach
    assert job.state is JobState.FAILED and isinstance(job.error, InvalidCommand)
    job = arm.move_linear(Pose((0.3, 0.0, 0.3), DOWN), 2.0, 1.0)  # above max_tcp_speed
    assert job.state is JobState.FAILED and isinstance(job.error, SafetyLimit)
    job = arm.move_linear(Pose((0.3, 0.0, -0.2), DOWN), 0.2, 1.0)  # below the workspace box
    assert job.state is JobState.FAILED and isinstance(job.error, SafetyLimit)
    q = np.array(arm.state().joint_positions)
    fast = JointTrajectory(np.array([0.0, 0.1]), np.stack([q, q + np.array([1.0, 0, 0, 0, 0, 0])]))
    job = arm.execute_trajectory(fast)
    assert job.state is JobState.FAILED and isinstance(job.error, InvalidCommand)


def test_execute_trajectory_follows(cell):
    clock, arm, world = cell
    q = np.array(arm.state().joint_positions)
    t = np.linspace(0.0, 2.0, 41)
    P = q + np.outer(0.5 * (1 - np.cos(np.pi * t / 2.0)), [0.4, 0.2, -0.2, 0.0, 0.2, 0.5])
    job = run(clock, arm.execute_trajectory(JointTrajectory(t, P)))
    assert job.state is JobState.SUCCEEDED, job.error
    assert np.max(np.abs(np.array(arm.state().joint_positions) - P[-1])) < 2e-3


def _above_table(clock, arm, world, z=0.08):
    add_box(world, [0.35, 0.05, -0.01], [0.2, 0.2, 0.01])  # table top at z = 0
    run(clock, arm.move_joints(arm.inverse_kinematics(Pose((0.35, 0.05, z), DOWN)), 2.0, 5.0))


@pytest.mark.parametrize("threshold", [5.0, 15.0])
def test_guarded_move_stops_within_threshold(cell, threshold):
    clock, arm, world = cell
    _above_table(clock, arm, world)
    job = run(clock, arm.guarded_move([0, 0, -1], speed=0.02, max_distance=0.12,
                                      force_threshold=threshold))
    assert job.state is JobState.SUCCEEDED, job.error
    res = job.result
    assert res.contact
    # cup lip reaches the table after ~80 mm; it stops a few mm of bellows later
    assert 0.075 < res.travelled < 0.08 + threshold / 1500 + 0.005
    for _ in range(10):
        clock.wait_tick(0.02)
    f = world.contact_force()  # true force once settled
    # stated overshoot: k * v * (sample + v / 2a) ~ 0.2 N at 20 mm/s, plus noise and the
    # bellows' own weight: allow 1.5 N
    assert threshold - 1.0 < f < threshold + 1.5
    assert arm.state().tcp_speed < 1e-3


def test_guarded_move_without_contact(cell):
    clock, arm, world = cell
    run(clock, arm.move_joints(arm.inverse_kinematics(Pose((0.35, 0.05, 0.3), DOWN)), 2.0, 5.0))
    z0 = arm.state().tcp_pose.position[2]
    job = run(clock, arm.guarded_move([0, 0, -1], 0.05, 0.05, 5.0))
    assert job.state is JobState.SUCCEEDED and not job.result.contact
    assert job.result.travelled == pytest.approx(0.05, abs=1e-3)
    assert z0 - arm.state().tcp_pose.position[2] == pytest.approx(0.05, abs=1.5e-3)


def test_force_path_regulates_and_detects_lost_contact(cell):
    clock, arm, world = cell
    _above_table(clock, arm, world)
    run(clock, arm.guarded_move([0, 0, -1], 0.02, 0.12, 4.0))
    path = np.array([[0.38, 0.05], [0.38, 0.08], [0.35, 0.08]])
    job = run(clock, arm.force_path(path, normal_force=8.0, speed=0.02, time_limit=6.0))
    assert job.state is JobState.SUCCEEDED, job.error
    r = job.result
    assert r["mean_force_n"] == pytest.approx(8.0, abs=0.8)
    assert r["contact_fraction"] > 0.9
    assert r["path_length_m"] == pytest.approx(0.09, abs=2e-3)
    # off the table edge (table spans x 0.15..0.55): contact is lost and the job fails
    off = np.array([[0.70, 0.08]])
    job = run(clock, arm.force_path(off, normal_force=8.0, speed=0.05, time_limit=10.0, max_depth=0.05))
    assert job.state is JobState.FAILED
    assert "contact" in str(job.error) or isinstance(job.error, SafetyLimit)


def test_protective_stop_latches_until_reset(cell):
    clock, arm, world = cell
    _above_table(clock, arm, world, z=0.05)
    # a linear move 3 cm into the table: the bellows bottoms out and the force exceeds 150 N
    job = run(clock, arm.move_linear(Pose((0.35, 0.05, -0.0), DOWN), 0.05, 0.5))
    job = run(clock, arm.move_linear(Pose((0.35, 0.05, -0.03), DOWN), 0.05, 0.5))
    assert job.state is JobState.FAILED and isinstance(job.error, ProtectiveStop)
    assert arm.state().protective_stop
    nxt = arm.move_joints(arm.state().joint_positions, 1.0, 1.0)
    assert nxt.state is JobState.FAILED and isinstance(nxt.error, ProtectiveStop)
    for _ in range(5):
        clock.wait_tick(0.02)
        assert arm.state().protective_stop  # latched
    assert world.contact_force() < 150  # the arm stopped and holds; the cause is gone
    arm.reset_protective_stop()
    assert not arm.state().protective_stop
    up = run(clock, arm.move_linear(Pose((0.35, 0.05, 0.05), DOWN), 0.05, 0.5))
    assert up.state is JobState.SUCCEEDED, up.error


def test_cancel_stops_within_a_tick(cell):
    clock, arm, world = cell
    q0 = np.array(arm.state().joint_positions)
    job = arm.move_joints(q0 + np.array([1.5, 0, 0, 0, 0, 0]), 2.0, 6.0)
    for _ in range(20):
        clock.wait_tick(0.02)
        job.poll()
    assert abs(arm.state().joint_velocities[0]) > 1.0
    job.cancel()
    assert job.state is JobState.CANCELLED
    clock.wait_tick(0.02)
    clock.wait_tick(0.02)  # one tick to brake, one for the servo to settle
    assert np.max(np.abs(arm.state().joint_velocities)) < 0.05
    q_stop = np.array(arm.state().joint_positions)
    for _ in range(10):
        clock.wait_tick(0.02)
    assert np.max(np.abs(np.array(arm.state().joint_positions) - q_stop)) < 5e-3


def test_estop_input_trips_protective_stop():
    clock, res, arm, world = make_cell()
    try:
        io = create_device("io", "sim.io", {}, res)
        job = arm.move_joints(np.array(arm.state().joint_positions) + 0.5, 1.0, 2.0)
        clock.wait_tick(0.02)
        io.simulate_input("estop", True)
        clock.wait_tick(0.02)
        assert job.poll() is JobState.FAILED and isinstance(job.error, ProtectiveStop)
        assert io.read("estop")
        with pytest.raises(ProtectiveStop):
            arm.reset_protective_stop()
        io.simulate_input("estop", False)
        clock.wait_tick(0.02)
        arm.reset_protective_stop()
        assert not arm.state().protective_stop
    finally:
        res.close()


def _trajectory(seed: int) -> tuple[np.ndarray, np.ndarray]:
    clock, res, arm, world = make_cell(seed=seed)
    try:
        ft = create_device("ft", "sim.ft", {}, res)
        _above_table(clock, arm, world)
        qs = []
        run(clock, arm.guarded_move([0, 0, -1], 0.03, 0.12, 6.0),
            each=lambda: qs.append(arm.state().joint_positions))
        f = np.array([w.as_array() for w in ft.samples_since(0.0)])
        return np.array(qs), f
    finally:
        res.close()


def test_same_seed_same_trajectory():
    q1, f1 = _trajectory(7)
    q2, f2 = _trajectory(7)
    q3, f3 = _trajectory(8)
    assert np.array_equal(q1, q2) and np.array_equal(f1, f2)
    assert not np.array_equal(f1, f3)  # the noise streams come from the seed


def test_joint_move_is_slowed_to_the_tcp_speed_limit():
    clock, res, arm, world = make_cell(safety={**SAFETY, "max_tcp_speed": 0.4})
    try:
        q0 = np.array(arm.state().joint_positions)
        speeds = []
        job = run(clock, arm.move_joints(q0 + np.array([1.5, -0.3, 0.3, 0, 0, 0]), 3.0, 8.0),
                  each=lambda: speeds.append(arm.state().tcp_speed))
        assert job.state is JobState.SUCCEEDED, job.error
        assert 0.25 < max(speeds) <= 0.4 * 1.05  # slowed to the limit, not far below it
    finally:
        res.close()


def test_world_time_follows_the_clock_at_240hz():
    from sim_drivers.world import SimWorld

    clock = SimClock()
    clock.wait_tick(0.5)  # the clock may run before the world exists
    world = SimWorld({"physics_hz": 240, "scene": None}, clock, seed=0)
    try:
        seen = []
        world.add_controller(lambda w, dt: seen.append(dt))
        for _ in range(50):  # 4.8 physics steps per 20 ms tick
            clock.wait_tick(0.02)
        assert abs(world.time - 1.0) <= 0.5 / 240
        assert len(seen) == world.substeps == 240
        assert set(seen) == {1.0 / 240}
    finally:
        world.close()

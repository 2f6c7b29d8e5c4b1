"""The simulation-speed shortcuts (issue 3) give the same numbers as the plain computation:
fixed bodies asleep still carry what lands on them, the lazily evaluated F/T sensor is
bit-identical to sampling every step, the fast Pose conversion equals Pose.from_matrix, and the
kinematics memo hands out fresh arrays. Timing itself is in bench/simcell.py --decaking."""
from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from cell.clock import SimClock
from drivers.registry import CellResources, create_device
from drivers.types import Pose
from sim_drivers.devices.arm import pose_from_matrix
from sim_drivers.robots import Kinematics, transform
from sim_drivers.world import SimWorld


def _world(seed: int = 3) -> tuple[SimClock, SimWorld]:
    clock = SimClock()
    return clock, SimWorld({"physics_hz": 250, "scene": None}, clock, seed=seed)


def _box(world: SimWorld, mass: float, pos, half) -> int:
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=world.client)
    return p.createMultiBody(mass, col, basePosition=pos, physicsClientId=world.client)


def test_sleeping_fixed_bodies_still_carry_falling_and_resting_parts():
    clock, world = _world()
    try:
        table = _box(world, 0.0, [0.6, 0.0, 0.10], [0.1, 0.1, 0.01])       # top at z = 0.11
        assert world.sleep_static_bodies() >= 2                              # floor + table
        part = _box(world, 0.2, [0.6, 0.0, 0.20], [0.02, 0.02, 0.02])
        for _ in range(150):                                                 # 3 s: falls, rests
            clock.wait_tick(0.02)
        z = p.getBasePositionAndOrientation(part, physicsClientId=world.client)[0][2]
        assert z == pytest.approx(0.13, abs=0.003)                           # on the table top
        # it sleeps on the sleeping table; a second part dropped on it wakes it: both carried
        p.changeDynamics(part, -1, activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING,
                         physicsClientId=world.client)
        p.changeDynamics(part, -1, activationState=p.ACTIVATION_STATE_SLEEP,
                         physicsClientId=world.client)
        for _ in range(25):
            clock.wait_tick(0.02)
        top = _box(world, 0.2, [0.6, 0.0, 0.25], [0.02, 0.02, 0.02])
        for _ in range(100):
            clock.wait_tick(0.02)
        z1 = p.getBasePositionAndOrientation(part, physicsClientId=world.client)[0][2]
        z2 = p.getBasePositionAndOrientation(top, physicsClientId=world.client)[0][2]
        assert z1 == pytest.approx(0.13, abs=0.003) and z2 == pytest.approx(0.17, abs=0.004)
        assert table in [p.getBodyUniqueId(i, physicsClientId=world.client)
                         for i in range(p.getNumBodies(physicsClientId=world.client))]
    finally:
        world.close()


def _reference_ft(world: SimWorld, raws: list, faults: list) -> tuple[list, np.ndarray]:
    """The sensor as it was computed before (one step at a time), replayed on recorded reactions."""
    n = world.config.noise
    rng = world.child_rng("ft")
    sigma = np.array([n.ft_force_sigma] * 3 + [n.ft_torque_sigma] * 3)
    walk = np.array([n.ft_bias_walk_force] * 3 + [n.ft_bias_walk_torque] * 3)
    alpha = 1.0 - math.exp(-2 * math.pi * n.ft_filter_hz * world.dt_phys)
    bias, filtered, out = np.zeros(6), None, []
    for (t, raw), (offset, dropout) in zip(raws, faults):
        x = -np.asarray(raw, dtype=float)
        filtered = x if filtered is None else filtered + alpha * (x - filtered)
        bias += walk * math.sqrt(world.dt_phys) * rng.standard_normal(6)
        noisy = filtered + bias + sigma * rng.standard_normal(6)
        if offset is not None:
            noisy = noisy + np.asarray(offset, dtype=float)
        if not dropout:
            out.append((t, noisy))
    return out, bias


def test_lazy_ft_samples_are_bit_identical_to_per_step_sampling():
    clock = SimClock()
    cfg = {"tick_hz": 50, "seed": 11, "world": {"physics_hz": 250, "scene": None},
           "safety": {"max_tcp_speed": 1.0, "max_contact_force": 150.0}}
    res = CellResources(clock, cfg, 11)
    try:
        arm = create_device("arm", "sim.arm", {}, res)
        ft = create_device("ft", "sim.ft", {}, res)
        world = res.get("sim_world")
        raws, faults = [], []

        def record(w, dt):  # registered after the sensor: sees the same reaction it recorded
            raws.append((w.time, p.getJointState(w.arm_body, w.ft_joint, physicsClientId=w.client)[2]))
            faults.append((w.faults.get("ft_offset"), bool(w.faults.get("ft_dropout"))))
        world.add_monitor(record)
        q = np.asarray(arm.joint_limits()[0]) * 0.0 + np.asarray(world.home)
        job = arm.move_joints(q + np.array([0.3, -0.2, 0.2, 0.0, 0.3, 0.5]), speed=1.0, accel=3.0)
        seen = []
        for k in range(120):  # reads at irregular times, faults switched between ticks
            if k == 40:
                world.faults["ft_offset"] = [1.0, -2.0, 0.5, 0.0, 0.01, 0.0]
            if k == 60:
                world.faults["ft_dropout"] = True
            if k == 70:
                world.faults.pop("ft_dropout")
            clock.wait_tick(0.02)
            if k % 7 == 0:
                seen.append((ft.sensor.latest_stamp, ft.sensor.latest.copy()))
        job.poll()
        ref, ref_bias = _reference_ft(world, raws, faults)
        got = list(ft.sensor.buffer)
        assert len(got) == ft.sensor.buffer.maxlen or len(got) == len(ref)
        tail = ref[-len(got):]
        assert [t for t, _ in got] == [t for t, _ in tail]
        assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(got, tail))
        assert np.array_equal(ft.sensor.bias, ref_bias)
        ref_at = dict((t, s) for t, s in ref)
        assert all(np.array_equal(s, ref_at[t]) for t, s in seen)
        # the dropout window left a 10-tick hole in the stream
        stamps = [t for t, _ in ref]
        assert max(np.diff(stamps)) == pytest.approx(0.2 + world.dt_phys, abs=1e-9)
    finally:
        res.close()


def test_pose_from_matrix_equals_pose_from_matrix_bit_for_bit():
    kin = Kinematics("vs060", tool=transform((0.0, 0.01, 0.2), (0.1, 0.2, 0.3)),
                     base=transform((0.1, -0.2, 0.0), (0.0, 0.0, 1.0)))
    rng = np.random.default_rng(4)
    for _ in range(500):
        T = kin.fk(rng.uniform(kin.lower, kin.upper))
        assert pose_from_matrix(T) == Pose.from_matrix(T)
    skew = np.eye(4)
    skew[:3, :3] = [[1.0, 1e-4, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]  # not orthogonal
    assert pose_from_matrix(skew) == Pose.from_matrix(skew)


def test_kinematics_memo_hands_out_fresh_arrays():
    kin = Kinematics("ur5e")
    q = np.array([0.1, -1.2, 1.0, -0.5, -1.5, 0.3])
    T1 = kin.fk(q)
    T1[0, 3] = 99.0                                   # a caller changing its copy
    T2 = kin.fk(q.copy())
    assert T2[0, 3] != 99.0
    assert np.array_equal(T2, Kinematics("ur5e").fk(q))
    J, tcp = kin.jacobian(q)
    assert np.array_equal(tcp, T2)
    q2 = q + 1e-3
    assert not np.array_equal(kin.fk(q2), T2)
    assert np.array_equal(kin.fk(q), T2)


def _chain_reference(kin: Kinematics, q):
    """The chain as it was computed before (every origin and axis product done)."""
    from sim_drivers.robots import _axis_rotation

    R, t = kin._R0.copy(), kin._t0.copy()
    P, Z = [], []
    for Ro, to, axis, qi in zip(kin._oR, kin._ot, kin._axes, q):
        t = t + R @ to
        R = R @ Ro
        P.append(t)
        Z.append(R @ axis)
        R = R @ _axis_rotation(axis, float(qi))
    T = np.eye(4)
    T[:3, :3] = R @ kin._eR
    T[:3, 3] = t + R @ kin._et
    return np.array(P), np.array(Z), T


@pytest.mark.parametrize("model", ["vs060", "ur5e"])
def test_chain_shortcuts_are_bit_identical(model):
    kin = Kinematics(model, tool=transform((0.0, 0.0, 0.18), (0.0, 0.1, 0.0)),
                     base=transform((0.2, 0.1, 0.0), (0.0, 0.0, 0.4)))
    rng = np.random.default_rng(9)
    for _ in range(300):
        q = rng.uniform(kin.lower, kin.upper)
        ref = _chain_reference(kin, q)
        got = kin._chain_compute(q)
        assert all(np.array_equal(a, b) for a, b in zip(ref, got))


@pytest.mark.filterwarnings("ignore:invalid value encountered")
def test_solve_equals_numpy_linalg_solve_bit_for_bit():
    from sim_drivers.robots import solve

    rng = np.random.default_rng(5)
    for _ in range(2000):
        J = rng.standard_normal((6, 6))
        e = rng.standard_normal(6)
        A = J @ J.T + 1e-6 * np.eye(6)
        assert np.array_equal(solve(A, e), np.linalg.solve(A, e))
    with pytest.raises(np.linalg.LinAlgError):   # singular: raises as np.linalg.solve does
        solve(np.zeros((6, 6)), np.ones(6))


def test_link_pose_equals_the_matrix_built_from_pybullet():
    clock = SimClock()
    res = CellResources(clock, {"tick_hz": 50, "seed": 2, "world": {"physics_hz": 250, "scene": None}}, 2)
    try:
        create_device("arm", "sim.arm", {}, res)
        world = res.get("sim_world")
        for _ in range(5):
            clock.wait_tick(0.02)
        for link in (world.tool_link, world.cup_link, world.arm_joints[2]):
            ls = p.getLinkState(world.arm_body, link, computeForwardKinematics=True,
                                physicsClientId=world.client)
            ref = np.eye(4)
            ref[:3, :3] = np.array(p.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
            ref[:3, 3] = ls[4]
            assert np.array_equal(world.link_pose(link), ref)
    finally:
        res.close()


def _idle_run(skip: bool) -> list:
    """An arm holding still for 2 s, its setpoint sent every step (skip=False) or only when it
    changes (skip=True, as SimWorld.set_joint_targets does): joint states after each tick."""
    clock = SimClock()
    res = CellResources(clock, {"tick_hz": 50, "seed": 4, "world": {"physics_hz": 250, "scene": None}}, 4)
    try:
        arm = create_device("arm", "sim.arm", {}, res)
        world = res.get("sim_world")
        if not skip:
            world.add_controller(lambda w, dt: setattr(w, "_sent_targets", None))  # forget: resend
        q = np.asarray(world.home) + np.array([0.2, -0.1, 0.1, 0.0, 0.2, 0.3])
        job = arm.move_joints(q, speed=1.0, accel=3.0)
        out = []
        for _ in range(150):   # the move (~1 s), then still: the same setpoint every step
            clock.wait_tick(0.02)
            out.append(p.getJointStates(world.arm_body, world.arm_joints, physicsClientId=world.client))
        assert job.poll().value == "succeeded"
        return out
    finally:
        res.close()


def test_unchanged_servo_setpoint_not_resent_gives_the_same_motion():
    assert _idle_run(skip=True) == _idle_run(skip=False)


def test_arm_heartbeat_leaves_the_encoder_noise_stream_as_state_does():
    def arm_with_noise():
        clock = SimClock()
        cfg = {"tick_hz": 50, "seed": 6,
               "world": {"physics_hz": 250, "scene": None, "noise": {"joint_encoder_sigma": 1e-4}}}
        res = CellResources(clock, cfg, 6)
        return res, create_device("arm", "sim.arm", {}, res)

    res_a, a = arm_with_noise()
    res_b, b = arm_with_noise()
    try:
        for _ in range(3):
            a.state()
            b.heartbeat()
        assert a.state() == b.state()
    finally:
        res_a.close()
        res_b.close()


def test_safety_supervisor_reads_the_arm_through_its_heartbeat():
    from drivers.safety import SafetySupervisor

    class Arm:
        kind = "arm"

        def __init__(self):
            self.beats = self.states = 0

        def heartbeat(self):
            self.beats += 1

        def state(self):
            self.states += 1

        def stop(self):
            pass

    class Dead(Arm):
        def heartbeat(self):
            from drivers.errors import DeviceTimeout
            raise DeviceTimeout("no answer", device="arm")

    sup = SafetySupervisor({})
    arm = Arm()
    sup.wrap("arm", arm)
    sup.pre_tick()
    assert (arm.beats, arm.states) == (1, 0)
    sup2 = SafetySupervisor({})
    sup2.wrap("arm", Dead())
    sup2.pre_tick()
    assert any(t["what"] == "device_lost" for t in sup2.trips)


def test_rotvec_in_floats_equals_the_numpy_form():
    from scipy.spatial.transform import Rotation

    from sim_drivers.robots import rotvec

    def reference(R):
        c = max(-1.0, min(1.0, (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2.0))
        w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        angle = math.acos(c)
        if angle < 1e-6:
            return 0.5 * w
        if angle > math.pi - 1e-4:
            return Rotation.from_matrix(R).as_rotvec()
        return w * (angle / (2.0 * math.sin(angle)))

    rng = np.random.default_rng(8)
    for scale in (1e-8, 1e-3, 0.5, 3.0, math.pi - 1e-5):
        for _ in range(200):
            v = rng.standard_normal(3)
            R = Rotation.from_rotvec(scale * v / np.linalg.norm(v)).as_matrix()
            assert np.array_equal(rotvec(R), reference(R))


def _sensor_model_reference(cam, z, grey):
    """The camera noise model as written before (stacked HxWx3 arrays, np.cross, norms)."""
    o, k, rng = cam.options, cam._k, cam._rng
    h, w = z.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    x = (u - k.cx) * z / k.fx
    y = (v - k.cy) * z / k.fy
    pts = np.stack([x, y, z], axis=2)
    du = np.zeros_like(pts)
    dv = np.zeros_like(pts)
    du[:, 1:-1] = pts[:, 2:] - pts[:, :-2]
    dv[1:-1, :] = pts[2:, :] - pts[:-2, :]
    n = np.cross(du, dv)
    nn = np.linalg.norm(n, axis=2)
    ray = pts / np.maximum(np.linalg.norm(pts, axis=2, keepdims=True), 1e-9)
    cos_inc = np.abs(np.sum(n * ray, axis=2)) / np.maximum(nn, 1e-12)
    grazing = cos_inc < math.sin(math.radians(o.grazing_limit_deg))
    zp = np.nan_to_num(z, nan=o.far)
    jump = np.zeros_like(z, bool)
    dz_u = np.abs(np.diff(zp, axis=1)) > o.edge_jump
    dz_v = np.abs(np.diff(zp, axis=0)) > o.edge_jump
    jump[:, 1:] |= dz_u
    jump[:, :-1] |= dz_u
    jump[1:, :] |= dz_v
    jump[:-1, :] |= dz_v
    missing = (grazing & (nn > 0)) | jump | (rng.random(z.shape) < o.dropout)
    missing |= (z < o.min_range) | (z > o.max_range)
    sigma = z ** 2 * o.disparity_sigma_px / (k.fx * o.baseline)
    zn = z + rng.normal(size=z.shape).astype(np.float32) * np.nan_to_num(sigma)
    zn = np.where(missing | ~np.isfinite(z), np.nan, zn)
    g = grey + rng.normal(scale=o.grey_sigma, size=grey.shape) if o.grey_sigma > 0 else grey
    return zn.astype(np.float32), g


def test_camera_noise_model_is_bit_identical_to_the_stacked_form():
    from sim_drivers.devices.camera import SimDepthCamera

    clock, world = _world(seed=5)
    try:
        _box(world, 0.0, [0.42, 0.07, 0.02], [0.4, 0.3, 0.02])                    # a floor
        _box(world, 0.0, [0.35, 0.0, 0.08], [0.05, 0.04, 0.04])                   # steps, edges
        _box(world, 0.0, [0.5, 0.15, 0.1], [0.03, 0.06, 0.08])
        tilted = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.06, 0.06, 0.01],
                                        physicsClientId=world.client)
        p.createMultiBody(0.0, tilted, basePosition=[0.3, 0.2, 0.1],
                          baseOrientation=p.getQuaternionFromEuler([1.2, 0.3, 0.0]),
                          physicsClientId=world.client)                           # grazing faces
        cam = SimDepthCamera.on_world(world, SimDepthCamera.Options(noise=False))
        clean = cam.render()
        z = clean.depth.astype(np.float32)
        grey = clean.image.astype(np.float32)
        assert np.isnan(z).sum() < z.size and np.isfinite(z).sum() > 1000
        for seed in (1, 2):
            cam._rng = np.random.default_rng(seed)
            got = cam._sensor_model(z, grey)
            cam._rng = np.random.default_rng(seed)
            ref = _sensor_model_reference(cam, z, grey)
            assert np.array_equal(got[0], ref[0], equal_nan=True)
            assert np.array_equal(got[1], ref[1])
            assert np.isnan(got[0]).sum() > np.isnan(z).sum()     # the model did drop pixels
    finally:
        world.close()

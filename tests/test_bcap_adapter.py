"""DensoArm against the b-CAP emulator over loopback: motions, slave mode, S_EXECUTING, faults and
hostile replies. Every test is bounded (pytest-timeout is not installed: each wait has a deadline
and `run()` raises if a job does not finish)."""
import struct
import time

import numpy as np
import pytest

from drivers.denso import bcap
from drivers.denso.adapter import DensoArm, DensoOptions
from drivers.errors import (DeviceFault, DeviceTimeout, Disconnected, InvalidCommand,
                            ProtectiveStop, ProtocolError)
from drivers.types import JobState, JointTrajectory
from sim_drivers.emulators.bcap_emulator import BCAPEmulator
from sim_drivers.emulators.kinematic_arm import KinematicArm
from sim_drivers.emulators.realtime import RealTimeDriver


class Rig:
    def __init__(self, **opts):
        self.arm = KinematicArm(surface_z=0.10)
        self.drv = RealTimeDriver(250)
        self.drv.add_stepper(self.arm.step)
        self.drv.start()
        self.emu = BCAPEmulator(self.arm, self.drv.lock, executing_interval=0.05)
        o = dict(host=self.emu.host, port=self.emu.port, timeout_s=0.6,
                 joint_lower_deg=[-360] * 6, joint_upper_deg=[360] * 6)
        o.update(opts)
        self.denso = DensoArm("denso", DensoOptions(**o))
        self.denso.connect()

    def close(self):
        self.emu.faults.clear()
        self.emu.reply_filter = None
        try:
            self.denso.close()
        finally:
            self.emu.close()
            self.drv.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def run(job, limit=5.0):
    t = time.monotonic()
    while job.poll() is JobState.RUNNING:
        assert time.monotonic() - t < limit, f"{job} still running after {limit} s"
        time.sleep(0.005)
    return job


def test_session_and_state(rig):
    s = rig.denso.state()
    assert np.allclose(s.joint_positions, rig.arm.q, atol=1e-9)
    assert s.tcp_pose.distance_to(rig.arm.tcp_pose()) < 1e-6
    assert rig.emu.taken_by is not None and rig.emu.motor_on


def test_move_joints_and_linear(rig):
    q0 = np.array(rig.denso.state().joint_positions)
    job = run(rig.denso.move_joints(q0 + 0.1, 1.0, 1.0))
    assert job.state is JobState.SUCCEEDED, job.error
    assert np.allclose(rig.arm.q, q0 + 0.1, atol=1e-6)
    target = rig.denso.state().tcp_pose.translated(0.03, 0.0, -0.02)
    job = run(rig.denso.move_linear(target, 0.2, 1.0))
    assert job.state is JobState.SUCCEEDED, job.error
    assert rig.arm.tcp_pose().distance_to(target) < 1e-4


def test_blocking_move_reads_s_executing():
    r = Rig(move_next=False)
    try:
        q0 = np.array(r.denso.state().joint_positions)
        sent = []
        r.emu.reply_filter = lambda b: (sent.append(struct.unpack_from("<i", b, 9)[0]) or b)
        job = run(r.denso.move_joints(q0 + 0.15, 0.5, 1.0))  # 0.3 s: several keep-alives
        assert job.state is JobState.SUCCEEDED, job.error
        assert sent.count(bcap.S_EXECUTING) >= 2
    finally:
        r.close()


def test_slave_mode_trajectory(rig):
    q0 = np.array(rig.denso.state().joint_positions)
    traj = JointTrajectory(np.array([0.0, 0.3]), np.vstack([q0, q0 - 0.05]))
    job = run(rig.denso.execute_trajectory(traj))
    assert job.state is JobState.SUCCEEDED, job.error
    assert job.cycles >= int(0.3 / 0.008) - 1
    assert np.allclose(rig.arm.q, q0 - 0.05, atol=1e-3)
    assert rig.emu.slave_mode == 0  # left slave mode


def test_cancel_halts_the_arm(rig):
    q0 = np.array(rig.denso.state().joint_positions)
    job = rig.denso.move_joints(q0 + 1.0, 0.2, 1.0)
    time.sleep(0.15)
    job.cancel()
    assert job.state is JobState.CANCELLED
    q1 = rig.arm.q.copy()
    time.sleep(0.1)
    assert np.allclose(rig.arm.q, q1) and not np.allclose(q1, q0 + 1.0)


def test_kinematics_round_trip_through_controller(rig):
    q = np.array(rig.denso.state().joint_positions) + 0.05
    p = rig.denso.forward_kinematics(q)
    q2 = rig.denso.inverse_kinematics(p, q)
    assert np.allclose(q2, q, atol=1e-4)


def test_guarded_move_needs_a_force_sensor(rig):
    job = rig.denso.guarded_move([0, 0, -1], 0.05, 0.1, 10.0)
    assert job.state is JobState.FAILED and isinstance(job.error, InvalidCommand)


def test_guarded_move_with_force_sensor(rig):
    class FT:
        def wrench(self):
            with rig.drv.lock:
                return rig.arm.tcp_wrench()
    rig.denso.attach_force_sensor(FT())
    job = run(rig.denso.guarded_move([0, 0, -1], 0.2, 0.6, 15.0), limit=10)
    assert job.state is JobState.SUCCEEDED, job.error
    assert job.result.contact and job.result.wrench.force[2] >= 15.0
    assert rig.arm.tcp_pose().position[2] < 0.10


def test_stop_from_inside_the_force_loop_ends_the_stream(rig):
    # the F/T the loop reads is wrapped by the safety supervisor, which stops every arm when
    # the reading is too high: that stop comes from the stream's own thread
    calls = {"n": 0}

    class FT:
        def wrench(self):
            calls["n"] += 1
            if calls["n"] == 5:
                rig.denso.stop()
            with rig.drv.lock:
                return rig.arm.tcp_wrench()
    rig.denso.attach_force_sensor(FT())
    job = rig.denso.guarded_move([0, 0, -1], 0.05, 0.2, 50.0)
    run(job, limit=10)
    assert job.state is not JobState.SUCCEEDED
    job._thread.join(2.0)
    assert not job._thread.is_alive() and calls["n"] < 8


def test_device_fault_code_is_typed(rig):
    rig.emu.faults.fault_code = 0x83204071
    with pytest.raises(DeviceFault) as e:
        rig.denso.state()
    assert e.value.code == "0x83204071" and e.value.device == "denso"


def test_delay_becomes_timeout_within_deadline(rig):
    rig.emu.faults.delay_s = 1.5
    t = time.monotonic()
    with pytest.raises(DeviceTimeout):
        rig.denso.state()
    assert time.monotonic() - t < 0.6 * 2 + 0.3  # CurPos + CurJnt deadlines at most
    rig.emu.faults.delay_s = 0.0
    time.sleep(1.5)  # let the late reply go out, then a fresh session works
    assert rig.denso.state() is not None  # reconnect: new TCP session, TakeArm, Motor


def test_silent_device_times_out(rig):
    rig.emu.faults.silent = True
    with pytest.raises(DeviceTimeout):
        rig.denso.state()


def test_corrupt_reply_is_protocol_error(rig):
    rig.emu.faults.corrupt = 1
    with pytest.raises((ProtocolError, DeviceTimeout)):
        rig.denso.state()
    assert rig.denso.state() is not None  # next call reconnects


def test_drop_connection_then_reconnect(rig):
    rig.emu.faults.drop()
    time.sleep(0.05)
    with pytest.raises(Disconnected):
        rig.denso.state()
    assert rig.denso.state() is not None


def _set_len(b, n):
    return b[:1] + struct.pack("<I", n) + b[5:]


@pytest.mark.parametrize("filt, err", [
    (lambda b: b[:12], DeviceTimeout),                          # short packet: the rest never comes
    (lambda b: _set_len(b, 7), ProtocolError),                  # length below the minimum
    (lambda b: _set_len(b, 1 << 30), ProtocolError),            # absurd length
    (lambda b: b[:-1] + b"\x00", ProtocolError),                # no EOT
    (lambda b: b"\x7f" + b[1:], ProtocolError),                 # no SOH
    (lambda b: b[:19] + struct.pack("<H", 0x99) + b[21:] if len(b) > 21 else b[:19] + b"\x99\x00",
     (ProtocolError, DeviceTimeout)),                           # unknown VARIANT type
    (lambda b: b[:5] + struct.pack("<H", 999) + b[7:], ProtocolError),  # never our serial
])
def test_hostile_replies_give_typed_errors(rig, filt, err):
    if filt.__code__.co_consts and 999 in filt.__code__.co_consts:
        rig.denso.client.max_stale = 0
    rig.emu.reply_filter = filt
    t = time.monotonic()
    with pytest.raises(err):
        rig.denso.state()
    assert time.monotonic() - t < 1.5
    rig.emu.reply_filter = None
    assert rig.denso.state() is not None  # and the adapter recovers


def test_arm_taken_by_another_client_is_a_fault(rig):
    other = bcap.BCAPClient(rig.emu.host, rig.emu.port, 0.3)
    other.connect()
    try:
        other.service_start()
        h = other.controller_connect("", "CaoProv.DENSO.VRC", "localhost", "")
        r = other.controller_getrobot(h, "Arm")
        with pytest.raises(DeviceFault):
            other.robot_execute(r, "TakeArm", [0, 0])
        with pytest.raises(DeviceFault):
            other.robot_move(r, 1, "@P J(0, 0, 0, 0, 0, 0)", "NEXT")
    finally:
        other.close()


def test_force_path_in_slave_mode(rig):
    class FT:
        def wrench(self):
            with rig.drv.lock:
                return rig.arm.tcp_wrench()
    rig.denso.attach_force_sensor(FT())
    job = run(rig.denso.guarded_move([0, 0, -1], 0.2, 0.6, 3.0), limit=10)
    assert job.state is JobState.SUCCEEDED and job.result.contact, job.error
    x, y, _ = rig.denso.state().tcp_pose.position
    wp = np.array([[x + 0.02, y], [x + 0.02, y + 0.02]])
    job = run(rig.denso.force_path(wp, 10.0, 0.05, 3.0), limit=10)
    assert job.state is JobState.SUCCEEDED, job.error
    st = job.result
    assert st["path_length_m"] == pytest.approx(0.04, abs=2e-3)
    assert 5.0 < st["mean_force_n"] < 15.0 and st["contact_fraction"] > 0.8
    assert not rig.denso.force_path(wp, 500.0, 0.05, 3.0).error is None


def test_protective_stop_is_typed_latched_and_cleared():
    r = Rig(max_contact_force=500.0)
    try:
        r.arm.max_contact_force = 30.0  # the robot trips well below the adapter's limit

        class FT:
            def wrench(self):
                with r.drv.lock:
                    return r.arm.tcp_wrench()
        r.denso.attach_force_sensor(FT())
        job = run(r.denso.guarded_move([0, 0, -1], 0.25, 0.6, 100.0), limit=10)
        assert job.state is JobState.FAILED and isinstance(job.error, ProtectiveStop), job.error
        assert r.denso.state().protective_stop
        q = r.denso.state().joint_positions
        job = run(r.denso.move_joints(q, 1.0, 1.0))
        assert isinstance(job.error, ProtectiveStop)
        r.arm.surface_z = None  # cause removed
        r.denso.reset_protective_stop()
        assert not r.denso.state().protective_stop and not r.arm.state().protective_stop
        job = run(r.denso.move_joints(np.array(q) + 0.02, 1.0, 1.0))
        assert job.state is JobState.SUCCEEDED, job.error
    finally:
        r.close()


@pytest.mark.parametrize("fmt", [4, None])
def test_state_during_a_stream_comes_from_the_slvmove_replies(fmt):
    """slvRecvFormat 4 (P + J): each slvMove reply carries the pose and the joints, and state()
    answers from the newest one while the stream runs -- no CurPos/CurJnt on the link between
    two set-points. Without the format (None) state() reads over b-CAP as before."""
    r = Rig(slave_recv_format=fmt)
    try:
        calls = []
        real = r.emu._execute
        r.emu._execute = lambda cid, cmd, param: (calls.append(cmd.lower()),
                                                  real(cid, cmd, param))[1]
        q0 = np.array(r.denso.state().joint_positions)
        # 1 s of stream (was 0.5 s: 4 samples instead of >= 5 when the 2 cores were shared with
        # two benches during a CI run)
        traj = JointTrajectory(np.array([0.0, 1.0]), np.vstack([q0, q0 + 0.1]))
        job = r.denso.execute_trajectory(traj)
        time.sleep(0.1)
        t_end = time.monotonic() + 0.1
        while time.monotonic() < t_end:  # reads racing the stream's appends: no error
            r.denso.state()
        seen = []
        while job.poll() is JobState.RUNNING and r.denso._streaming.is_set():
            n = len(calls)
            s = r.denso.state()
            if r.denso._streaming.is_set():
                seen.append((s, np.array(r.arm.q), calls[n:], float(r.arm.qd[0])))
            time.sleep(0.02)
        run(job)
        assert job.state is JobState.SUCCEEDED, job.error
        assert len(seen) >= 5
        if fmt is None:
            assert any("curjnt" in c for _, _, c, _ in seen)
            assert r.denso.slave_state_reads == 0
            return
        assert "slvrecvformat" in calls and r.emu.slave_recv_format == 4
        assert r.denso.slave_state_reads >= len(seen)
        for s, q_true, c, _ in seen:
            assert "curpos" not in c and "curjnt" not in c, c
            # a cycle or two behind the arm at most (< 0.5 rad/s * 20 ms)
            assert np.max(np.abs(np.array(s.joint_positions) - q_true)) < 0.01
        # velocities (differenced replies) agree with the motion between the first and the last
        a, b = seen[0][0], seen[-1][0]
        mean_v = (b.joint_positions[0] - a.joint_positions[0]) / (b.stamp - a.stamp)
        reported = np.mean([s.joint_velocities[0] for s, *_ in seen])
        assert mean_v > 0.1 and abs(reported - mean_v) < 0.3 * mean_v, (reported, mean_v)
        # after the stream: over b-CAP again, where the arm really stopped
        n = r.denso.bcap_state_reads
        s = r.denso.state()
        assert r.denso.bcap_state_reads == n + 1
        assert np.allclose(s.joint_positions, q0 + 0.1, atol=1e-3)
    finally:
        r.close()


def test_rt_priority_puts_the_stream_thread_in_sched_fifo_or_says_why():
    import os
    r = Rig(rt_priority=5)
    try:
        q0 = np.array(r.denso.state().joint_positions)
        traj = JointTrajectory(np.array([0.0, 0.2]), np.vstack([q0, q0 + 0.02]))
        job = r.denso.execute_trajectory(traj)
        tid = job._thread.native_id
        policy = os.sched_getscheduler(tid) if job._thread.is_alive() else None
        run(job)
        assert job.state is JobState.SUCCEEDED, job.error
        if r.denso.stream_rt_error is None:
            assert policy in (os.SCHED_FIFO, None)
        else:
            assert "SCHED_FIFO refused" in r.denso.stream_rt_error
    finally:
        r.close()

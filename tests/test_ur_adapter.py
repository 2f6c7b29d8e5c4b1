"""URArm against the UR controller emulator over loopback (RTDE + program upload + dashboard):
motions through our register protocol, the halt contract, protective stop, watchdog, faults."""
import time

import numpy as np
import pytest

from drivers.errors import (DeviceFault, DeviceTimeout, Disconnected, InvalidCommand,
                            ProtectiveStop, ProtocolError, SafetyLimit)
from drivers.types import JobState, JointTrajectory
from drivers.ur import urscript as us
from drivers.ur.adapter import URArm, UROptions
from sim_drivers.emulators.kinematic_arm import KinematicArm
from sim_drivers.emulators.realtime import RealTimeDriver
from sim_drivers.emulators.ur_emulator import URControllerEmulator

SURFACE_Z = 0.10


class Rig:
    def __init__(self, arm_kw=None, emu_kw=None, **opts):
        self.arm = KinematicArm(surface_z=SURFACE_Z, **(arm_kw or {}))
        self.drv = RealTimeDriver(250)
        self.drv.add_stepper(self.arm.step)
        self.drv.start()
        self.emu = URControllerEmulator(self.arm, self.drv.lock, spin_s=0.0, **(emu_kw or {}))
        o = dict(host="127.0.0.1", rtde_port=self.emu.rtde_port,
                 dashboard_port=self.emu.dashboard_port, script_port=self.emu.script_port,
                 ack_timeout_s=0.5, stream_timeout_s=0.3)
        o.update(opts)
        self.ur = URArm("ur", UROptions(**o))
        self.ur.connect()

    def close(self):
        self.emu.faults.clear()
        self.emu.reply_filter = None
        try:
            self.ur.close()
        finally:
            self.emu.close()
            self.drv.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def run(job, limit=6.0):
    t = time.monotonic()
    while job.poll() is JobState.RUNNING:
        assert time.monotonic() - t < limit, f"{job} still running after {limit} s"
        time.sleep(0.005)
    return job


def wait_for(cond, limit=1.0):
    t = time.monotonic()
    while not cond():
        assert time.monotonic() - t < limit
        time.sleep(0.005)


def test_connect_powers_up_and_runs_our_program(rig):
    assert rig.emu.robot_mode == 7 and rig.emu.program_running
    assert us.parse_header(rig.emu.programs_received[-1]) == us.PROGRAM_VERSION
    s = rig.ur.state()
    assert np.allclose(s.joint_positions, rig.arm.q, atol=1e-6)
    assert s.tcp_pose.distance_to(rig.arm.tcp_pose()) < 1e-4 and not s.protective_stop


def test_move_joints_and_linear(rig):
    q0 = np.array(rig.ur.state().joint_positions)
    job = run(rig.ur.move_joints(q0 + 0.1, 1.0, 2.0))
    assert job.state is JobState.SUCCEEDED, job.error
    assert np.allclose(rig.arm.q, q0 + 0.1, atol=1e-6)
    target = rig.ur.state().tcp_pose.translated(0.04, -0.02, 0.0)
    job = run(rig.ur.move_linear(target, 0.25, 1.0))
    assert job.state is JobState.SUCCEEDED, job.error
    assert rig.arm.tcp_pose().distance_to(target) < 1e-4


def test_guarded_move_contact_and_no_contact(rig):
    job = run(rig.ur.guarded_move([0, 0, -1], 0.25, 0.05, 10.0))
    assert job.state is JobState.SUCCEEDED and not job.result.contact
    assert job.result.travelled == pytest.approx(0.05, abs=1e-3)
    job = run(rig.ur.guarded_move([0, 0, -1], 0.25, 0.6, 15.0), limit=10)
    assert job.state is JobState.SUCCEEDED, job.error
    r = job.result
    assert r.contact and r.wrench.force[2] >= 15.0 and r.tcp_pose.position[2] < SURFACE_Z


def test_force_path_reports_statistics(rig):
    # first touch the surface, then brush a small square at 10 N
    run(rig.ur.guarded_move([0, 0, -1], 0.25, 0.6, 5.0), limit=10)
    x, y, _ = rig.ur.state().tcp_pose.position
    wp = np.array([[x + 0.01, y], [x + 0.01, y + 0.01], [x, y + 0.01], [x, y]])
    job = run(rig.ur.force_path(wp, 10.0, 0.05, 3.0), limit=10)
    assert job.state is JobState.SUCCEEDED, job.error
    st = job.result
    assert st["path_length_m"] == pytest.approx(0.04, abs=2e-3)
    assert 5.0 < st["mean_force_n"] < 15.0 and st["contact_fraction"] > 0.8


def test_force_path_uploads_many_points_in_chunks(rig):
    run(rig.ur.guarded_move([0, 0, -1], 0.25, 0.6, 5.0), limit=10)
    x, y, _ = rig.ur.state().tcp_pose.position
    wp = np.stack([x + 0.0005 * np.arange(1, 21), np.full(20, y)], axis=1)  # 3 chunks
    job = run(rig.ur.force_path(wp, 8.0, 0.05, 3.0), limit=10)
    assert job.state is JobState.SUCCEEDED, job.error
    assert len(rig.emu._path) == 20


def test_streamed_trajectory(rig):
    q0 = np.array(rig.ur.state().joint_positions)
    traj = JointTrajectory(np.array([0.0, 0.2, 0.4]), np.vstack([q0, q0 + 0.05, q0 + 0.1]))
    job = run(rig.ur.execute_trajectory(traj))
    assert job.state is JobState.SUCCEEDED, job.error
    assert job.sent > 20  # one servoJ set-point per received state package
    assert np.allclose(rig.arm.q, q0 + 0.1, atol=2e-3)


def test_cancel_stops_motion_before_returning(rig):
    q0 = np.array(rig.ur.state().joint_positions)
    job = rig.ur.move_joints(q0 + 1.0, 0.3, 1.0)
    time.sleep(0.2)
    job.cancel()
    assert job.state is JobState.CANCELLED
    assert float(np.max(np.abs(rig.ur.state().joint_velocities))) < 1e-3
    q1 = rig.arm.q.copy()
    time.sleep(0.1)
    assert np.allclose(rig.arm.q, q1) and not np.allclose(q1, q0 + 1.0, atol=1e-3)


def test_safety_limits_are_checked_before_sending(rig):
    p = rig.ur.state().tcp_pose
    assert isinstance(rig.ur.move_linear(p, 5.0, 1.0).error, SafetyLimit)
    assert isinstance(rig.ur.guarded_move([0, 0, -1], 0.1, 0.1, 500.0).error, SafetyLimit)
    assert isinstance(rig.ur.move_joints([9.0] * 6, 1.0, 1.0).error, InvalidCommand)
    assert isinstance(rig.ur.guarded_move([0, 0, 0], 0.1, 0.1, 5.0).error, InvalidCommand)


def test_protective_stop_is_typed_and_unlockable():
    r = Rig(arm_kw={"max_contact_force": 30.0}, max_contact_force=200.0)
    try:
        job = run(r.ur.guarded_move([0, 0, -1], 0.25, 0.6, 100.0), limit=10)
        assert job.state is JobState.FAILED
        assert isinstance(job.error, (ProtectiveStop, DeviceFault)), job.error
        wait_for(lambda: r.ur.state().protective_stop)
        assert isinstance(r.ur.move_joints(r.ur.state().joint_positions, 1, 1).error,
                          ProtectiveStop)
        r.arm.surface_z = None  # the cause is removed
        r.ur.reset_protective_stop()
        wait_for(lambda: not r.ur.state().protective_stop)
    finally:
        r.close()


def test_watchdog_stops_the_program_when_the_client_goes_silent(rig):
    rig.ur.client.on_data = None  # our input packages stop
    wait_for(lambda: not rig.emu.program_running, limit=1.0)
    # the package that carries the cleared magic register reaches the client a cycle later
    wait_for(lambda: rig.ur.client.latest[rig.ur._reg["magic"]] != us.MAGIC, limit=1.0)
    rig.ur.client.on_data = rig.ur._on_data
    job = rig.ur.move_joints(rig.ur.state().joint_positions, 1, 1)
    assert isinstance(job.error, DeviceFault) and "not running" in str(job.error)
    rig.ur.upload_program()  # recover
    assert run(rig.ur.move_joints(rig.ur.state().joint_positions, 1, 1)).state \
        is JobState.SUCCEEDED


def test_device_fault_code(rig):
    rig.emu.faults.fault_code = 7
    wait_for(lambda: rig.ur.client.latest["safety_status_bits"] & (1 << 9))
    job = rig.ur.move_joints(rig.ur.state().joint_positions, 1, 1)
    assert isinstance(job.error, DeviceFault) and job.error.code == 7


def test_unacknowledged_command_times_out(rig):
    rig.emu.stop_program()
    rig.emu.out_int[us.OUT_MAGIC] = us.MAGIC  # looks alive, never acknowledges
    time.sleep(0.02)
    t = time.monotonic()
    job = run(rig.ur.move_joints(rig.ur.state().joint_positions, 1, 1))
    assert isinstance(job.error, DeviceTimeout)
    assert time.monotonic() - t < 0.5 + 0.5


@pytest.mark.parametrize("fault, err", [
    ("silent", DeviceTimeout), ("drop", Disconnected), ("corrupt", ProtocolError),
    ("delay", DeviceTimeout),
])
def test_stream_faults_fail_running_jobs_then_reconnect(rig, fault, err):
    q0 = np.array(rig.ur.state().joint_positions)
    job = rig.ur.move_joints(q0 + 0.5, 0.2, 1.0)
    if fault == "silent":
        rig.emu.faults.silent = True
    elif fault == "drop":
        rig.emu.faults.drop()
    elif fault == "corrupt":
        rig.emu.faults.corrupt = 1
    else:
        rig.emu.faults.delay_s = 0.5
    run(job, limit=2.0)
    assert job.state is JobState.FAILED and isinstance(job.error, err), job.error
    rig.emu.faults.clear()
    time.sleep(0.6)
    rig.ur.reconnect()
    j = run(rig.ur.move_joints(q0, 1.0, 1.0))
    assert j.state is JobState.SUCCEEDED, j.error


def test_program_that_never_starts_is_a_timeout():
    r = Rig(upload_program=False)
    try:
        r.emu.robot_mode = 5  # brakes engaged: the controller will not run a program
        with pytest.raises(DeviceTimeout, match="control program"):
            r.ur.upload_program()
    finally:
        r.close()


def test_dashboard_replies(rig):
    d = rig.ur.dashboard
    assert d.greeting.startswith("Connected")
    assert d.robot_mode() == "RUNNING"
    assert d.program_state().startswith("PLAYING")
    assert d.command("bogus").startswith("could not understand")
    with pytest.raises(DeviceFault):
        d.unlock_protective_stop()  # no protective stop to unlock: the reply says so


def test_force_path_time_limit_is_enforced_by_the_client(rig):
    # the URScript program does not watch the clock of a force path: make the backing arm
    # ignore its time limit too, and the adapter must stop the path itself
    orig = rig.arm.force_path
    rig.arm.force_path = lambda wp, f, v, tl, md=0.02: orig(wp, f, v, 1e9, md)
    run(rig.ur.guarded_move([0, 0, -1], 0.25, 0.6, 5.0), limit=10)
    x, y, _ = rig.ur.state().tcp_pose.position
    t = time.monotonic()
    job = run(rig.ur.force_path(np.array([[x + 0.5, y]]), 8.0, 0.05, 0.3), limit=5)
    assert job.state is JobState.SUCCEEDED, job.error
    assert job.result["stopped_at_time_limit"] and job.result["path_length_m"] is None
    assert time.monotonic() - t < 0.3 + 0.5 + 1.0
    assert float(np.max(np.abs(rig.ur.state().joint_velocities))) < 1e-3


def test_upper_register_range():
    r = Rig(register_offset=24)
    try:
        assert r.emu.offset == 24 and r.emu.out_int[24 + us.OUT_MAGIC] == us.MAGIC
        assert r.emu.out_int[us.OUT_MAGIC] == 0  # the lower half is left alone
        q0 = np.array(r.ur.state().joint_positions)
        job = run(r.ur.move_joints(q0 + 0.05, 1.0, 2.0))
        assert job.state is JobState.SUCCEEDED, job.error
        assert r.emu.out_int[24 + us.OUT_ACK_SEQ] == r.emu.in_int[24 + us.IN_SEQ]
    finally:
        r.close()


def test_cb3_controller_gets_125_hz():
    r = Rig(emu_kw={"version": (3, 15, 7, 106331)})
    try:
        assert r.ur.client.frequency == 125.0
        n0 = r.ur.packages
        time.sleep(0.4)
        assert 20 < r.ur.packages - n0 < 80
        q0 = np.array(r.ur.state().joint_positions)
        assert run(r.ur.move_joints(q0 + 0.05, 1.0, 2.0)).state is JobState.SUCCEEDED
    finally:
        r.close()


def test_cell_emulate_serves_a_controller_the_adapter_can_drive():
    import re
    import subprocess
    import sys
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "emulate", "ur", "--rtde-port",
                             "0", "--dashboard-port", "0", "--script-port", "0", "--seconds", "8"],
                            stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        m = re.search(r"RTDE (\d+), dashboard (\d+), secondary \(script\) (\d+)", line)
        assert m, line
        ur = URArm("ur", UROptions(host="127.0.0.1", rtde_port=int(m[1]),
                                   dashboard_port=int(m[2]), script_port=int(m[3]),
                                   stream_timeout_s=0.5, ack_timeout_s=1.0, timeout_s=2.0))
        ur.connect()
        try:
            q0 = np.array(ur.state().joint_positions)
            assert run(ur.move_joints(q0 + 0.05, 1.0, 2.0)).state is JobState.SUCCEEDED
        finally:
            ur.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_speed_linear(rig):
    p0 = np.array(rig.ur.state().tcp_pose.position)
    job = run(rig.ur.speed_linear([0.05, 0.0, 0.0], 1.0, 0.2))
    assert job.state is JobState.SUCCEEDED, job.error
    d = np.array(rig.ur.state().tcp_pose.position) - p0
    assert d[0] == pytest.approx(0.01, abs=1e-3) and abs(d[1]) < 1e-4 and abs(d[2]) < 1e-4
    assert isinstance(rig.ur.speed_linear([5.0, 0, 0], 1.0, 0.1).error, SafetyLimit)

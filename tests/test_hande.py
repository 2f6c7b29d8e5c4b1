"""Robotiq Hand-E adapter (Modbus RTU over TCP) against its emulator and a hostile device."""
from __future__ import annotations

import socket
import threading
import time

import pytest

from bounds import time_bound

from drivers.errors import DeviceFault, DeviceTimeout, InvalidCommand, ProtocolError
from drivers.robotiq_hande import HandEOptions, RobotiqHandE
from drivers.types import JobState
from sim_drivers.emulators.hande_emulator import SimpleGripperBackend, hande_emulator


@pytest.fixture(autouse=True)
def _bounded():
    with time_bound(20):
        yield


def _run(job, timeout=3.0):
    end = time.monotonic() + timeout
    while job.poll() is JobState.RUNNING and time.monotonic() < end:
        time.sleep(0.01)
    return job.state


@pytest.fixture
def rig():
    backend = SimpleGripperBackend(object_width=None)
    emu = hande_emulator(backend, activation_s=0.1).start()
    g = RobotiqHandE("gripper", HandEOptions(transport="rtu_over_tcp", port=emu.port,
                                             timeout_s=0.2))
    g.connect()
    yield emu, g, backend
    g.close()
    emu.stop()


def test_activation_and_free_close(rig):
    emu, g, backend = rig
    assert g.read_status().gSTA == 3
    job = g.move_to(0.010, speed=0.15, force=40)
    assert _run(job) is JobState.SUCCEEDED
    r = job.result
    assert not r.object_detected and abs(r.width - 0.010) < 0.0005  # 0-255 counts ~0.2 mm
    assert abs(backend.state().width - 0.010) < 0.0005


def test_grasp_detects_object_and_reports_its_width(rig):
    emu, g, backend = rig
    backend.object_width = 0.022
    job = g.close_fingers(speed=0.1, force=80)
    assert _run(job) is JobState.SUCCEEDED
    assert job.result.object_detected and abs(job.result.width - 0.022) < 0.0005
    assert g.read_status().gOBJ == 2  # contact while closing
    job = g.open_fingers()
    assert _run(job) is JobState.SUCCEEDED and not job.result.object_detected


def test_commanded_speed_reaches_the_device(rig):
    emu, g, backend = rig
    t0 = time.monotonic()
    assert _run(g.move_to(0.03, speed=0.02)) is JobState.SUCCEEDED  # slowest: 20 mm / 20 mm/s
    slow = time.monotonic() - t0
    assert 0.95 < slow < 1.6
    t0 = time.monotonic()
    assert _run(g.move_to(0.05, speed=0.15)) is JobState.SUCCEEDED  # fastest: 20 mm / 150 mm/s
    assert time.monotonic() - t0 < 0.6


def test_cancel_stops_the_fingers(rig):
    emu, g, backend = rig
    job = g.move_to(0.0, speed=0.05)
    time.sleep(0.2)
    job.cancel()
    assert job.state is JobState.CANCELLED
    w = backend.state().width
    time.sleep(0.1)
    assert abs(backend.state().width - w) < 1e-6 and 0.02 < w < 0.05


def test_status_readable_with_fc03_too(rig):
    emu, g, backend = rig
    g.opts.status_function = 3
    assert g.read_status().gSTA == 3


def test_invalid_width_is_refused(rig):
    _, g, _ = rig
    with pytest.raises(InvalidCommand):
        g.move_to(0.07)
    with pytest.raises(InvalidCommand):
        g.move_to(0.01, force=500)


@pytest.mark.parametrize("code", [8, 14])
def test_device_fault_code_fails_the_job_and_reactivation_clears_high_faults(rig, code):
    emu, g, backend = rig
    emu.faults.fault_code = code
    job = g.move_to(0.02)
    assert _run(job) is JobState.FAILED
    assert isinstance(job.error, DeviceFault) and job.error.code == code
    assert g.state().fault
    if code >= 10:
        g.activate()  # rising edge on rACT clears faults >= 10
        assert g.read_status().gFLT == 0
        assert _run(g.move_to(0.02)) is JobState.SUCCEEDED


@pytest.mark.parametrize("fault,error", [("silent", DeviceTimeout), ("corrupt", ProtocolError),
                                         ("delay", DeviceTimeout)])
def test_link_faults_fail_the_job_within_deadline(rig, fault, error):
    emu, g, _ = rig
    job = g.move_to(0.03)
    if fault == "silent":
        emu.faults.silent = True
    elif fault == "corrupt":
        emu.faults.corrupt = -1
    else:
        emu.faults.delay_s = 0.5
    t0 = time.monotonic()
    _run(job)
    assert job.state is JobState.FAILED and isinstance(job.error, error)
    assert time.monotonic() - t0 < 0.6
    emu.faults.clear()
    time.sleep(0.5)
    assert g.state().width >= 0.0  # reconnected


def test_wrong_slave_address_times_out(rig):
    emu, _, _ = rig
    g2 = RobotiqHandE("g2", HandEOptions(transport="rtu_over_tcp", port=emu.port, device_id=3,
                                         timeout_s=0.2, activate_on_connect=False))
    with pytest.raises(DeviceTimeout):
        g2.connect()
    g2.close()


def test_activation_timeout_is_typed():
    emu = hande_emulator(activation_s=10.0).start()
    try:
        g = RobotiqHandE("g", HandEOptions(transport="rtu_over_tcp", port=emu.port,
                                           activation_timeout_s=0.3))
        with pytest.raises(DeviceTimeout):
            g.connect()
        g.close()
    finally:
        emu.stop()


def test_hostile_rtu_replies():
    """A 'device' answering with a CRC-less short frame, a wrong byte count or an unknown
    function code: typed errors, no hang."""
    replies = iter([b"\x09\x04", b"\x09\x04\x10\x00\x00", b"\x09\x44\x00\x00\x00",
                    b"\x09\x84\x03"])  # last: exception frame with a broken CRC
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(1)
    port = sock.getsockname()[1]
    stop = threading.Event()

    def serve():
        sock.settimeout(2)
        try:
            conn, _ = sock.accept()
        except OSError:
            return
        conn.settimeout(0.1)
        while not stop.is_set():
            try:
                data = conn.recv(256)
                if data:
                    conn.sendall(next(replies, b"\x00"))
                    continue
            except socket.timeout:
                continue
            except OSError:
                pass
            conn.close()  # the adapter hung up after an error: take its reconnect
            try:
                conn, _ = sock.accept()
                conn.settimeout(0.1)
            except OSError:
                return
        conn.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        g = RobotiqHandE("g", HandEOptions(transport="rtu_over_tcp", port=port, timeout_s=0.15,
                                           activate_on_connect=False))
        g.link.connect()
        for _ in range(4):
            t0 = time.monotonic()
            with pytest.raises((ProtocolError, DeviceTimeout)):
                g.read_status()
            assert time.monotonic() - t0 < 0.5
    finally:
        stop.set()
        sock.close()
        th.join(3)


def test_hil_adapter_emulator_and_pybullet_gripper_grasp_a_cube():
    """The whole hardware path: RobotiqHandE -> Modbus RTU over TCP -> Hand-E emulator -> the
    pybullet sim gripper, closing on a 30.2 mm cube. The world is stepped lock-step here, under
    the lock the emulator takes, between the adapter's polls (deterministic physics; the real-time
    stepping path is covered by the F/T HIL test)."""
    pb = pytest.importorskip("pybullet")
    from cell.clock import SimClock
    from drivers.registry import CellResources, create_device

    cfg = {"tick_hz": 50, "seed": 3, "world": {"physics_hz": 250, "scene": None, "arm": {
        "model": "ur5e", "tool": {"type": "gripper"}}},
        "safety": {"max_tcp_speed": 1.0, "max_contact_force": 150.0}}
    clock = SimClock()
    res = CellResources(clock, cfg, 3)
    lock = threading.RLock()

    def tick(n=1):
        for _ in range(n):
            with lock:
                clock.wait_tick(0.02)

    def run_sim(job, t_sim=5.0):
        t0 = clock.now()
        while job.poll() is JobState.RUNNING and clock.now() - t0 < t_sim:
            tick()
        return job.state

    try:
        arm = create_device("arm", "sim.arm", {}, res)
        sim_g = create_device("gripper", "sim.gripper", {}, res)
        world = res.get("sim_world")
        emu = hande_emulator(sim_g, lock=lock, activation_s=0.0).start()
        g = RobotiqHandE("gripper", HandEOptions(transport="rtu_over_tcp", port=emu.port,
                                                 move_timeout_s=15.0))
        try:
            g.connect()
            assert run_sim(g.move_to(0.05, speed=0.15)) is JobState.SUCCEEDED
            tick(5)
            tcp = arm.state().tcp_pose.position
            half = 0.0151
            cid = world.client
            table = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.1, 0.1, 0.01],
                                            physicsClientId=cid)
            pb.createMultiBody(0, table, basePosition=[tcp[0], tcp[1], tcp[2] - half - 0.0101],
                               physicsClientId=cid)
            cube = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[half] * 3,
                                           physicsClientId=cid)
            pb.createMultiBody(0.05, cube, basePosition=list(tcp), physicsClientId=cid)
            tick(5)
            # NB the sim gripper itself loses this cube for some commands (e.g. 50.08 and
            # 100.04 mm/s at 99.8 N, with no protocol in between): reported to the sim owner
            job = g.move_to(0.0, speed=0.04, force=100)
            assert run_sim(job) is JobState.SUCCEEDED, job.error
            with lock:
                sim_state = sim_g.state()
            assert sim_state.object_detected  # the sim closed on the cube
            # what came over the wire is what the simulated gripper reports (0-255 counts of a
            # 50 mm stroke: 0.2 mm resolution)
            assert job.result.object_detected
            assert job.result.width == pytest.approx(sim_state.width, abs=3e-4)
            assert job.result.width == pytest.approx(0.0302, abs=2e-3)
            assert g.read_status().gOBJ == 2  # contact while closing
            release = g.move_to(0.05, speed=0.15)
            assert run_sim(release) is JobState.SUCCEEDED
            assert release.result.width > job.result.width + 0.005  # the fingers let go
        finally:
            g.close()
            emu.stop()
    finally:
        res.close()

def test_serial_transport_through_a_pty():
    """transport: serial, as on the real RS-485 link: pyserial on a pseudo-terminal whose other
    end is bridged to the emulator's RTU stream (no RS-485 adapter needed)."""
    import os
    import select
    import tty

    emu = hande_emulator(activation_s=0.05).start()
    master, slave = os.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    path = os.ttyname(slave)
    sock = socket.create_connection(("127.0.0.1", emu.port))
    stop = threading.Event()

    def bridge():
        while not stop.is_set():
            r, _, _ = select.select([master, sock], [], [], 0.05)
            try:
                if master in r:
                    sock.sendall(os.read(master, 512))
                if sock in r:
                    data = sock.recv(512)
                    if not data:
                        return
                    os.write(master, data)
            except OSError:
                return

    th = threading.Thread(target=bridge, daemon=True)
    th.start()
    try:
        g = RobotiqHandE("gripper", HandEOptions(transport="serial", serial_port=path,
                                                 timeout_s=0.3))
        g.connect()
        assert g.read_status().gSTA == 3
        assert _run(g.move_to(0.02, speed=0.15)) is JobState.SUCCEEDED
        assert abs(g.state().width - 0.02) < 5e-4
        g.close()
    finally:
        stop.set()
        th.join(2)
        sock.close()
        os.close(master)
        os.close(slave)
        emu.stop()


def test_modbus_tcp_gateway_with_other_register_bases():
    """MBAP framing (a Modbus TCP gateway) with the map at 0x0000/0x0010, both configurable."""
    emu = hande_emulator(framing="socket", activation_s=0.05, out_base=0x0000,
                         in_base=0x0010).start()
    try:
        g = RobotiqHandE("g", HandEOptions(transport="tcp", port=emu.port, output_register=0,
                                           input_register=0x10))
        g.connect()
        assert _run(g.move_to(0.025)) is JobState.SUCCEEDED
        g.close()
        wrong = RobotiqHandE("g", HandEOptions(transport="tcp", port=emu.port))
        with pytest.raises(ProtocolError) as ei:
            wrong.connect()  # 0x07D0 does not exist there: Modbus exception 2
        assert ei.value.code == 2
        wrong.close()
    finally:
        emu.stop()

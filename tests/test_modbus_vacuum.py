"""Modbus TCP vacuum adapter against its emulator (pymodbus server) and against a hostile device."""
from __future__ import annotations

import socket
import struct
import threading
import time

import pytest

from bounds import time_bound

from drivers.errors import DeviceFault, DeviceTimeout, Disconnected, DriverError, ProtocolError
from drivers.modbus_vacuum import ModbusVacuum, ModbusVacuumOptions
from drivers.registry import create_device, CellResources
from sim_drivers.emulators.modbus_io_emulator import SimpleVacuumBackend, vacuum_emulator


@pytest.fixture(autouse=True)
def _bounded():
    """No test here may hang: a hang becomes a failure after 20 s."""
    with time_bound(20):
        yield


@pytest.fixture
def rig():
    backend = SimpleVacuumBackend(sealed=True)
    emu = vacuum_emulator(backend).start()
    vac = ModbusVacuum("vacuum", ModbusVacuumOptions(port=emu.port, timeout_s=0.2))
    vac.connect()
    yield emu, vac, backend
    vac.close()
    emu.stop()


def _wait(pred, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_vacuum_on_builds_seal_and_off_pulses_blowoff(rig):
    emu, vac, backend = rig
    assert vac.state().seal_ok is False
    vac.set_vacuum(True)
    assert backend.on is True
    assert _wait(lambda: vac.state().seal_ok)
    st = vac.state()
    assert st.on and 40.0 < st.vacuum_level <= 66.0  # pressure register scaled back to kPa
    vac.set_vacuum(False)
    assert vac.outputs_readback() == (False, True)  # blow-off pulse running
    assert _wait(lambda: vac.outputs_readback() == (False, False))
    assert _wait(lambda: vac.state().vacuum_level < 1.0)


def test_no_seal_when_part_missing(rig):
    emu, vac, backend = rig
    backend.sealed = False
    vac.set_vacuum(True)
    time.sleep(0.4)
    st = vac.state()
    assert not st.seal_ok and 3.0 < st.vacuum_level < 12.0


def test_custom_address_map_and_scaling():
    backend = SimpleVacuumBackend(sealed=True)
    emu = vacuum_emulator(backend, coil_vacuum=4, coil_blowoff=5, di_vacuum_switch=3,
                          ir_pressure=2, raw_zero=6553, raw_full_scale=32767,
                          kpa_full_scale=90.0).start()
    try:
        vac = ModbusVacuum("v", ModbusVacuumOptions(
            port=emu.port, coil_vacuum=4, coil_blowoff=5, di_vacuum_switch=3,
            pressure_register=2, pressure_raw_zero=6553, pressure_raw_full_scale=32767,
            pressure_kpa_full_scale=90.0))
        vac.connect()
        vac.set_vacuum(True)
        assert _wait(lambda: vac.state().seal_ok)
        assert abs(vac.state().vacuum_level - backend.state().vacuum_level) < 1.0
        vac.close()
    finally:
        emu.stop()


def test_registry_creates_adapter_with_validated_options():
    dev = create_device("vacuum", "modbus.vacuum", {"host": "127.0.0.1", "port": 1502},
                        CellResources(clock=None))
    assert isinstance(dev, ModbusVacuum) and dev.opts.port == 1502
    with pytest.raises(Exception):
        create_device("vacuum", "modbus.vacuum", {"prot": 502}, CellResources(clock=None))


@pytest.mark.parametrize("fault,error", [
    ("delay", DeviceTimeout), ("silent", DeviceTimeout), ("corrupt", ProtocolError),
    ("code", DeviceFault), ("drop", Disconnected)])
def test_emulator_faults_become_typed_errors_within_deadline_then_recover(rig, fault, error):
    emu, vac, _ = rig
    f = emu.faults
    if fault == "delay":
        f.delay_s = 0.6
    elif fault == "silent":
        f.silent = True
    elif fault == "corrupt":
        f.corrupt = 1
    elif fault == "code":
        f.fault_code = 4
    else:
        f.drop()
        time.sleep(0.05)
    t0 = time.monotonic()
    with pytest.raises(error) as ei:
        vac.state()
    assert time.monotonic() - t0 < 0.2 * 2 + 0.3  # one request deadline, never a hang
    assert ei.value.device == "vacuum"
    f.clear()
    time.sleep(0.7 if fault == "delay" else 0.0)
    vac.state()  # the adapter reconnects and works again


def test_illegal_address_is_a_protocol_error(rig):
    emu, vac, _ = rig
    with pytest.raises(ProtocolError) as ei:
        vac.link.read_bits(2, 500, 1)
    assert ei.value.code == 2


def test_emulator_gone_is_disconnected():
    emu = vacuum_emulator().start()
    vac = ModbusVacuum("v", ModbusVacuumOptions(port=emu.port, timeout_s=0.2,
                                                connect_timeout_s=0.3))
    vac.connect()
    emu.stop()
    with pytest.raises((Disconnected, DeviceTimeout)):
        vac.state()
    with pytest.raises(Disconnected):
        vac.connect()


# --- hostile device side: a raw socket that answers with broken Modbus TCP ----------------------
class HostileServer:
    def __init__(self, reply):
        self.reply = reply  # fn(request bytes) -> bytes | None (None: close the connection)
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(4)
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.stop = False
        self.t = threading.Thread(target=self.run, daemon=True)
        self.t.start()

    def run(self):
        while not self.stop:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                continue
            conn.settimeout(0.1)
            with conn:
                while not self.stop:
                    try:
                        req = conn.recv(260)
                    except socket.timeout:
                        continue
                    except OSError:
                        break
                    if not req:
                        break
                    out = self.reply(req)
                    if out is None:
                        break
                    conn.sendall(out)

    def close(self):
        self.stop = True
        self.t.join(2)
        self.sock.close()


def _mbap(req: bytes, pdu: bytes, length: int | None = None) -> bytes:
    tid = req[:2]
    return tid + b"\x00\x00" + struct.pack(">H", length if length is not None else len(pdu) + 1) \
        + req[6:7] + pdu


HOSTILE = {
    "short packet": (lambda r: r[:3], (ProtocolError,)),
    "length too long": (lambda r: _mbap(r, r[7:8] + b"\x02\x00\x01", length=40), (ProtocolError,)),
    "register count wrong": (lambda r: _mbap(r, r[7:8] + b"\x06\x00\x01\x00\x02\x00\x03"),
                             (ProtocolError,)),
    "unknown function code": (lambda r: _mbap(r, b"\x41\x00\x00"), (ProtocolError,)),
    "unknown exception code": (lambda r: _mbap(r, bytes([r[7] | 0x80, 0x55])), (DeviceFault,)),
    "wrong transaction id": (lambda r: b"\xff\xff" + _mbap(r, r[7:8] + b"\x02\x00\x01")[2:],
                             (ProtocolError, DeviceTimeout)),
    "hang up": (lambda r: None, (Disconnected, DeviceTimeout, ProtocolError)),
    "garbage": (lambda r: bytes(range(256)) * 2, (ProtocolError,)),
}


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_replies_give_typed_errors_fast(case):
    reply, errors = HOSTILE[case]
    srv = HostileServer(reply)
    try:
        vac = ModbusVacuum("v", ModbusVacuumOptions(port=srv.port, timeout_s=0.2))
        vac.link.connect()
        t0 = time.monotonic()
        with pytest.raises(errors):
            vac.link.read_registers(4, 0, 1)
        assert time.monotonic() - t0 < 0.6
        vac.link.close()
    finally:
        srv.close()


def test_all_errors_are_driver_errors():
    assert all(issubclass(e, DriverError) for e in (DeviceTimeout, ProtocolError, DeviceFault,
                                                    Disconnected))


def test_hil_adapter_emulator_and_pybullet_suction_pick_a_box():
    """ModbusVacuum -> Modbus TCP -> coupler emulator -> the pybullet suction cup: the seal
    builds, the box comes up with the cup, and switching off over the wire drops it. The world is
    stepped here under the same lock the emulator takes (lock-step, deterministic)."""
    pb = pytest.importorskip("pybullet")
    from cell.clock import SimClock
    from drivers.types import JobState, Pose

    down = (1.0, 0.0, 0.0, 0.0)
    cfg = {"tick_hz": 50, "seed": 5, "world": {"physics_hz": 250, "scene": None},
           "safety": {"max_tcp_speed": 1.0, "max_contact_force": 150.0}}
    clock = SimClock()
    res = CellResources(clock, cfg, 5)
    lock = threading.RLock()

    def ticks(n):
        for _ in range(n):
            with lock:
                clock.wait_tick(0.02)

    def run(job, t_max=10.0):
        t0 = clock.now()
        while job.poll() is JobState.RUNNING and clock.now() - t0 < t_max:
            ticks(1)
        return job

    try:
        arm = create_device("arm", "sim.arm", {}, res)
        sim_vac = create_device("vacuum", "sim.vacuum", {}, res)
        world = res.get("sim_world")
        cid = world.client
        tab = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.2, 0.2, 0.01], physicsClientId=cid)
        pb.createMultiBody(0, tab, basePosition=[0.35, 0.05, -0.01], physicsClientId=cid)
        bx = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.04, 0.03, 0.005],
                                     physicsClientId=cid)
        box = pb.createMultiBody(0.05, bx, basePosition=[0.35, 0.05, 0.005], physicsClientId=cid)
        ticks(5)
        run(arm.move_joints(arm.inverse_kinematics(Pose((0.35, 0.05, 0.10), down)), 2.0, 5.0))
        assert run(arm.guarded_move([0, 0, -1], 0.02, 0.12, 6.0)).result.contact

        emu = vacuum_emulator(sim_vac, lock=lock).start()
        vac = ModbusVacuum("vacuum", ModbusVacuumOptions(port=emu.port))
        try:
            vac.connect()
            assert not vac.state().seal_ok
            vac.set_vacuum(True)
            ticks(30)
            st = vac.state()
            with lock:
                sim_st = sim_vac.state()
            assert st.on and st.seal_ok and st.vacuum_level > 15.0
            # the 15-bit register quantises 100 kPa in 0.003 kPa steps; the sim adds read noise
            assert st.vacuum_level == pytest.approx(sim_st.vacuum_level, abs=2.0)
            run(arm.move_linear(Pose((0.35, 0.05, 0.15), down), 0.2, 1.0))
            ticks(10)
            z = pb.getBasePositionAndOrientation(box, physicsClientId=cid)[0][2]
            assert z > 0.12 and vac.state().seal_ok
            vac.set_vacuum(False)
            ticks(25)
            z = pb.getBasePositionAndOrientation(box, physicsClientId=cid)[0][2]
            assert z < 0.02 and not vac.state().seal_ok
        finally:
            vac.close()
            emu.stop()
    finally:
        res.close()


def test_cell_probe_reads_the_device_and_reports_errors_without_traceback(capsys):
    from drivers.probe import main

    emu = vacuum_emulator(SimpleVacuumBackend()).start()
    try:
        assert main(["modbus.vacuum", "-o", "host=127.0.0.1", "-o", f"port={emu.port}"]) == 0
        out = capsys.readouterr().out
        assert "vacuum on=False level=0.00 kPa seal_ok=False" in out
        emu.faults.fault_code = 4
        assert main(["modbus.vacuum", "-o", f"port={emu.port}"]) == 2
        assert "error: device_fault:" in capsys.readouterr().out
    finally:
        emu.stop()
    assert main(["modbus.vacuum", "-o", "prot=1"]) == 1
    assert "error: options: prot" in capsys.readouterr().out
    assert main(["no.such"]) == 1
    assert "unknown adapter" in capsys.readouterr().out

"""ATI F/T adapters: Net F/T (RDT/UDP, READCALINFO/TCP) and CAN OEM (python-can virtual bus)
against their emulators and against hostile devices."""
from __future__ import annotations

import itertools
import socket
import struct
import subprocess
import threading
import time

import numpy as np
import pytest

from bounds import time_bound

from drivers.ati_ft import (CALINFO, RECORD, AtiCanOptions, AtiCanSensor, NetFTOptions,
                            NetFTSensor)
from drivers.errors import DeviceFault, DeviceTimeout, ProtocolError
from sim_drivers.emulators.ati_ft_emulator import (AtiCanEmulator, NetFTEmulator,
                                                   SimpleFTBackend)

LOAD = (1.5, -2.0, -12.0, 0.12, -0.25, 0.03)
STALE = 0.25  # s
_chan = itertools.count()


@pytest.fixture(autouse=True)
def _bounded():
    with time_bound(20):
        yield


def _eventually(fn, timeout=1.0):
    end = time.monotonic() + timeout
    while True:
        try:
            return fn()
        except Exception:
            if time.monotonic() > end:
                raise
            time.sleep(0.01)


# --- Net F/T -------------------------------------------------------------------------------------
@pytest.fixture
def netft():
    backend = SimpleFTBackend(load=LOAD)
    emu = NetFTEmulator(backend, rate_hz=1000.0).start()
    # stale_after_s well above the 1 ms period: a starved thread on a loaded CI machine must not
    # read as a silent sensor; the fault tests wait longer than this
    s = NetFTSensor("ft", NetFTOptions(host="127.0.0.1", port=emu.port,
                                       calinfo_port=emu.calinfo_port, counts_source="tcp",
                                       stale_after_s=STALE, restart_after_s=1.0))
    s.connect()
    yield emu, s, backend
    s.close()
    emu.stop()


def test_netft_streams_scaled_wrench(netft):
    emu, s, _ = netft
    time.sleep(0.2)
    recent = s.samples_since(s.wrench().stamp - 0.1)
    mean = np.mean([w.as_array() for w in recent], axis=0)
    assert len(recent) > 50  # about 100 at 1 kHz
    assert np.allclose(mean, LOAD, atol=[0.02] * 3 + [0.001] * 3)
    assert s.stats()["missed"] == 0
    stamps = [w.stamp for w in recent]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))


def test_netft_calinfo_units_are_converted_to_si():
    backend = SimpleFTBackend(load=LOAD, noise=(0,) * 6)
    # device configured in lbf and lbf-in: counts are per lbf / per lbf-in
    emu = NetFTEmulator(backend, cpf=1_000_000, cpt=1_000_000, force_unit=1,
                        torque_unit=1).start()
    try:
        s = NetFTSensor("ft", NetFTOptions(host="127.0.0.1", port=emu.port,
                                           calinfo_port=emu.calinfo_port, counts_source="tcp"))
        s.connect()
        assert np.allclose(s.wrench().as_array(), LOAD, atol=1e-5)
        s.close()
    finally:
        emu.stop()


def test_netft_bias_is_device_side(netft):
    emu, s, _ = netft
    s.tare()
    # the bias command is one UDP datagram with no reply (RDT 0x0042): the emulator's thread
    # applies it when it reads it, which on a loaded machine can be after tare() returned
    assert _eventually(lambda: emu.bias.any() or 1 / 0)
    w = _eventually(lambda: s.wrench() if abs(s.wrench().force[2]) < 0.2 else 1 / 0)
    assert abs(w.force[2]) < 0.2


def test_netft_buffered_mode_multiple_records_per_datagram():
    emu = NetFTEmulator(SimpleFTBackend(load=LOAD), records_per_datagram=5).start()
    try:
        s = NetFTSensor("ft", NetFTOptions(host="127.0.0.1", port=emu.port, start_command=3))
        s.connect()
        time.sleep(0.2)
        assert s.stats()["received"] >= 100 and s.stats()["malformed"] == 0
        assert abs(s.wrench().force[2] - LOAD[2]) < 0.2
        s.close()
    finally:
        emu.stop()


@pytest.mark.parametrize("fault,error", [("silent", DeviceTimeout), ("corrupt", ProtocolError),
                                         ("code", DeviceFault), ("drop", DeviceTimeout),
                                         ("delay", DeviceTimeout)])
def test_netft_faults_typed_then_stream_recovers(netft, fault, error):
    emu, s, _ = netft
    f = emu.faults
    if fault == "silent":
        f.silent = True
    elif fault == "corrupt":
        f.corrupt = -1
    elif fault == "code":
        f.fault_code = 0x00020000
    elif fault == "drop":
        f.drop()
    else:
        f.delay_s = 2 * STALE
    time.sleep(STALE + 0.15)
    with pytest.raises(error):
        s.wrench()
    f.clear()
    _eventually(s.wrench, timeout=1.5)  # re-requested stream (drop) / healthy again


def test_netft_no_device_is_timeout():
    free = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()
    s = NetFTSensor("ft", NetFTOptions(host="127.0.0.1", port=port, timeout_s=0.2))
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        s.connect()
    assert time.monotonic() - t0 < 0.6


class HostileUDP:
    """A 'sensor' that answers every request with datagrams from `payloads` (cycled)."""

    def __init__(self, payloads):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.port = self.sock.getsockname()[1]
        self.payloads = itertools.cycle(payloads)
        self.stop = threading.Event()
        self.client = None
        self.t = threading.Thread(target=self.run, daemon=True)
        self.t.start()

    def run(self):
        while not self.stop.is_set():
            try:
                _, self.client = self.sock.recvfrom(64)
            except OSError:
                pass
            if self.client:
                try:
                    self.sock.sendto(next(self.payloads), self.client)
                except OSError:
                    pass

    def close(self):
        self.stop.set()
        self.t.join(2)
        self.sock.close()


GOOD = RECORD.pack(1, 1, 0, 0, 0, 0, 0, 0, 0)


@pytest.mark.parametrize("payloads", [
    [b""], [b"\x12"], [GOOD[:35]], [GOOD + b"\x00"], [b"\xff" * 1000],
], ids=["empty", "one byte", "short record", "record plus one", "garbage"])
def test_netft_hostile_datagrams(payloads):
    srv = HostileUDP(payloads)
    try:
        s = NetFTSensor("ft", NetFTOptions(host="127.0.0.1", port=srv.port, timeout_s=0.3))
        t0 = time.monotonic()
        with pytest.raises((ProtocolError, DeviceTimeout)):
            s.connect()
        assert time.monotonic() - t0 < 0.8
    finally:
        srv.close()


def test_netft_good_then_malformed_reports_protocol_error():
    seq = [RECORD.pack(i, i, 0, 1000, 0, 0, 0, 0, 0) for i in range(1, 4)] + [b"\x00" * 20] * 200
    srv = HostileUDP(seq)
    try:
        s = NetFTSensor("ft", NetFTOptions(host="127.0.0.1", port=srv.port, timeout_s=0.5,
                                           stale_after_s=0.05))
        s.connect()
        time.sleep(0.15)
        with pytest.raises(ProtocolError):
            s.wrench()
        s.close()
    finally:
        srv.close()


@pytest.mark.parametrize("reply,error", [
    (b"", ProtocolError), (CALINFO.pack(0x4321, 2, 3, 1, 1, 1, 1, 1, 1, 1, 1), ProtocolError),
    (CALINFO.pack(0x1234, 9, 3, 1, 1, 1, 1, 1, 1, 1, 1), ProtocolError),
    (CALINFO.pack(0x1234, 2, 3, 0, 1, 1, 1, 1, 1, 1, 1), ProtocolError),
    (None, DeviceTimeout)], ids=["empty", "bad header", "unknown unit", "zero cpf", "silent"])
def test_netft_hostile_calinfo(reply, error):
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(2)
    port = srv.getsockname()[1]

    def serve():
        try:
            conn, _ = srv.accept()
        except OSError:
            return
        with conn:
            conn.recv(20)
            if reply is None:
                time.sleep(0.5)
            else:
                conn.sendall(reply)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    s = NetFTSensor("ft", NetFTOptions(host="127.0.0.1", calinfo_port=port, timeout_s=0.2,
                                       counts_source="tcp"))
    with pytest.raises(error):
        s.read_calinfo()
    th.join(2)
    srv.close()


# --- CAN -----------------------------------------------------------------------------------------
@pytest.fixture
def atican():
    ch = f"ati-test-{next(_chan)}"
    backend = SimpleFTBackend(load=LOAD)
    emu = AtiCanEmulator(backend, channel=ch, drop_s=1.0).start()
    s = AtiCanSensor("ftcan", AtiCanOptions(interface="virtual", channel=ch, rate_hz=500,
                                            stale_after_s=STALE, reply_timeout_s=0.05))
    s.connect()
    yield emu, s, backend
    s.close()
    emu.stop()


def test_can_reads_matrix_counts_and_serial_then_streams(atican):
    emu, s, _ = atican
    assert s.serial == "FT-EMU01" and s.cpf == emu.cpf
    assert np.allclose(s.matrix, emu.matrix)
    time.sleep(0.15)
    recent = s.samples_since(s.wrench().stamp - 0.1)
    mean = np.mean([w.as_array() for w in recent], axis=0)
    # int16 gauges: resolution ~ range / 32767 (600 N -> 0.02 N)
    assert np.allclose(mean, LOAD, atol=[0.1] * 3 + [0.005] * 3)
    assert len(recent) >= 25


def test_can_tare_in_gauge_space(atican):
    emu, s, backend = atican
    s.tare()
    time.sleep(0.05)
    assert abs(s.wrench().force[2]) < 0.2
    backend.load = backend.load + np.array([0, 0, 5.0, 0, 0, 0])
    _eventually(lambda: None if abs(s.wrench().force[2] - 5.0) < 0.2 else 1 / 0)


def test_can_saturation_is_a_device_fault(atican):
    emu, s, backend = atican
    backend.load = np.array([0, 0, 5000.0, 0, 0, 0])
    time.sleep(0.1)
    with pytest.raises(DeviceFault):
        s.wrench()


@pytest.mark.parametrize("fault,error", [("silent", DeviceTimeout), ("corrupt", ProtocolError),
                                         ("code", DeviceFault), ("drop", DeviceTimeout),
                                         ("delay", DeviceTimeout)])
def test_can_faults_typed_then_recovers(atican, fault, error):
    emu, s, _ = atican
    f = emu.faults
    if fault == "silent":
        f.silent = True
    elif fault == "corrupt":
        f.corrupt = -1
    elif fault == "code":
        f.fault_code = 0x0100
    elif fault == "drop":
        f.drop()
    else:
        f.delay_s = 0.08  # longer than the reply timeout (50 ms): every READ_SG times out
    time.sleep(STALE + 0.15)
    with pytest.raises(error):
        s.wrench()
    f.clear()
    _eventually(s.wrench, timeout=1.5)


def test_can_no_board_times_out_at_connect():
    s = AtiCanSensor("ftcan", AtiCanOptions(interface="virtual", channel="nobody-here",
                                            connect_timeout_s=0.1))
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout):
        s.connect()
    assert time.monotonic() - t0 < 0.5


def test_can_hostile_board():
    """Counts per unit negative, then a singular matrix: typed ProtocolErrors at connect."""
    import can
    ch = f"ati-hostile-{next(_chan)}"
    bus = can.Bus(interface="virtual", channel=ch)
    mode = {"cpu": struct.pack(">ii", -5, 10)}
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            m = bus.recv(0.02)
            if m is None:
                continue
            op = m.arbitration_id & 0xF
            if op == 7:
                bus.send(can.Message(arbitration_id=0x207, data=mode["cpu"], is_extended_id=False))
            elif op == 5:
                bus.send(can.Message(arbitration_id=0x205, data=b"HOSTILE!", is_extended_id=False))
            elif op == 2:
                for _ in range(3):
                    bus.send(can.Message(arbitration_id=0x202, data=struct.pack(">ff", 1.0, 1.0),
                                         is_extended_id=False))
            elif op == 0xA:  # an opcode nobody asked for: must be ignored
                bus.send(can.Message(arbitration_id=0x20A, data=b"\x01", is_extended_id=False))

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        s = AtiCanSensor("ftcan", AtiCanOptions(interface="virtual", channel=ch,
                                                connect_timeout_s=0.2))
        with pytest.raises(ProtocolError, match="COUNTSPERU"):
            s.connect()
        mode["cpu"] = struct.pack(">ii", 1000, 1000)
        with pytest.raises(ProtocolError, match="singular"):
            s.connect()
    finally:
        stop.set()
        th.join(2)
        bus.shutdown()


def _vcan() -> str | None:
    try:
        out = subprocess.run(["ip", "-o", "link", "show", "type", "vcan"], capture_output=True,
                             text=True, timeout=2).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    for line in out.splitlines():
        name = line.split(":")[1].strip().split("@")[0]
        if "UP" in line or "UNKNOWN" in line:
            return name
    return None


@pytest.mark.skipif(_vcan() is None, reason="no Linux vcan interface up on this machine")
def test_can_over_linux_vcan():
    ch = _vcan()
    emu = AtiCanEmulator(SimpleFTBackend(load=LOAD), channel=ch, interface="socketcan").start()
    try:
        s = AtiCanSensor("ftcan", AtiCanOptions(interface="socketcan", channel=ch))
        s.connect()
        time.sleep(0.1)
        assert abs(s.wrench().force[2] - LOAD[2]) < 0.2
        s.close()
    finally:
        emu.stop()


def test_hil_netft_over_the_pybullet_wrist_sensor():
    """NetFTSensor -> RDT/UDP -> emulator -> the sim wrist sensor on a world stepped in real
    time: the adapter reads what the sim sensor reads (tool weight), and the sim's F/T dropout
    fault reaches the adapter as a silent stream."""
    pytest.importorskip("pybullet")
    from cell.clock import WallClock
    from drivers.registry import CellResources, create_device
    from sim_drivers.emulators.realtime import realtime_driver, sim_side_resources

    cfg = {"tick_hz": 50, "seed": 4, "world": {"physics_hz": 250, "scene": None},
           "safety": {"max_tcp_speed": 1.0, "max_contact_force": 150.0}}
    res = CellResources(WallClock(), cfg, 4)
    try:
        side = sim_side_resources(res, rate_hz=50.0)
        lock = realtime_driver(res).lock
        with lock:
            create_device("arm", "sim.arm", {}, side).connect()
            sim_ft = create_device("ft", "sim.ft", {}, side)
            sim_ft.connect()
            world = side.get("sim_world")
        time.sleep(0.3)
        emu = NetFTEmulator(sim_ft, lock=lock, rate_hz=500.0).start()
        s = NetFTSensor("ft", NetFTOptions(host="127.0.0.1", port=emu.port, rate_hz=500.0,
                                           stale_after_s=0.1))
        try:
            s.connect()
            time.sleep(0.3)
            got = np.mean([w.as_array() for w in s.samples_since(s.wrench().stamp - 0.2)],
                          axis=0)
            with lock:
                ref = np.mean([w.as_array() for w in sim_ft.samples_since(world.time - 0.2)],
                              axis=0)
            assert np.linalg.norm(ref[:3]) > 1.0  # the tool hangs on the sensor
            assert np.allclose(got, ref, atol=[0.3] * 3 + [0.03] * 3)
            with lock:
                world.faults["ft_dropout"] = True
            time.sleep(0.3)
            with pytest.raises(DeviceTimeout):
                s.wrench()
        finally:
            s.close()
            emu.stop()
    finally:
        res.close()


def test_rt_priority_puts_the_rdt_receiver_in_sched_fifo_or_says_why():
    """Opt-in real-time priority of the Net F/T receive thread (drivers/rt.py), as the UR and
    Denso adapters have: SCHED_FIFO where the OS allows it, else the reason in rt_error."""
    import os

    from drivers.ati_ft import NetFTOptions, NetFTSensor
    from sim_drivers.emulators.ati_ft_emulator import NetFTEmulator, SimpleFTBackend

    emu = NetFTEmulator(SimpleFTBackend(load=(0, 0, -10, 0, 0, 0)), rate_hz=500.0).start()
    s = NetFTSensor("ft", NetFTOptions(host="127.0.0.1", port=emu.port, rt_priority=5))
    try:
        s.connect()
        time.sleep(0.05)
        if s.rt_error is None:
            assert os.sched_getscheduler(s._thread.native_id) == os.SCHED_FIFO
        else:
            assert "SCHED_FIFO refused" in s.rt_error
        assert abs(s.wrench().force[2] + 10) < 0.5
    finally:
        s.close()
        emu.stop()
    plain = NetFTOptions()
    assert plain.rt_priority is None  # opt-in

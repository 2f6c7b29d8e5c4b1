"""Our RTDE client: negotiation and streaming against the UR emulator, and strict handling of a
hostile controller (a scripted raw server): every case a typed error, bounded in time."""
import socket
import struct
import threading
import time

import pytest

from drivers.errors import DeviceFault, DeviceTimeout, Disconnected, InvalidCommand, ProtocolError
from drivers.ur import rtde
from sim_drivers.emulators.kinematic_arm import KinematicArm
from sim_drivers.emulators.ur_emulator import URControllerEmulator

FIELDS = ["timestamp", "actual_q", "actual_TCP_pose", "robot_mode", "safety_status_bits",
          "output_int_register_3"]


@pytest.fixture
def emu():
    e = URControllerEmulator(KinematicArm(), powered=True)
    yield e
    e.close()


def client_for(e, **kw):
    c = rtde.RTDEClient("127.0.0.1", e.rtde_port, timeout=0.3, **kw)
    c.connect()
    return c


def test_negotiate_setup_stream_pause(emu):
    c = client_for(emu)
    try:
        c.negotiate()
        assert c.get_controller_version() == (5, 15, 0, 0)
        out = c.setup_outputs(FIELDS, 500.0)
        assert out.types == ["DOUBLE", "VECTOR6D", "VECTOR6D", "INT32", "UINT32", "INT32"]
        inp = c.setup_inputs(["input_int_register_0", "input_double_register_0"])
        c.start()
        time.sleep(0.3)
        n = c.stats.packages
        assert n > 50 and len(c.latest["actual_q"]) == 6
        c.send_inputs(inp, {"input_int_register_0": 42, "input_double_register_0": 1.5})
        t = time.monotonic()
        while emu.in_int[0] != 42 and time.monotonic() - t < 1.0:
            time.sleep(0.005)
        assert emu.in_int[0] == 42 and emu.in_double[0] == 1.5
        c.pause()
        time.sleep(0.05)
        n = c.stats.packages
        time.sleep(0.2)
        assert c.stats.packages <= n + 1 and c.error is None  # paused: no data, no timeout
        c.send_message("hello")
    finally:
        c.close()


def test_125_hz_recipe_is_decimated(emu):
    c = client_for(emu)
    try:
        c.negotiate()
        c.setup_outputs(["timestamp"], 125.0)
        c.start()
        time.sleep(0.4)
        c.pause()
        assert 20 < c.stats.packages < 80, c.stats.packages
    finally:
        c.close()


def test_unknown_field_is_invalid_command(emu):
    c = client_for(emu)
    try:
        c.negotiate()
        with pytest.raises(InvalidCommand, match="no_such_field"):
            c.setup_outputs(["timestamp", "no_such_field"], 500.0)
    finally:
        c.close()


@pytest.mark.parametrize("filt, err", [
    (lambda b: b[:2] + b"\x01" + b[3:], ProtocolError),                  # unknown type
    (lambda b: struct.pack(">H", 2) + b[2:], ProtocolError),             # size below 3
    (lambda b: struct.pack(">H", len(b) - 4) + b[2:-4] if b[2] == 85 else b, ProtocolError),
    (lambda b: b[:3] + b"\x09" + b[4:] if b[2] == 85 else b, ProtocolError),  # wrong recipe id
    (lambda b: b"" if b[2] == 85 else b, DeviceTimeout),                 # stream goes silent
])
def test_hostile_stream(emu, filt, err):
    c = client_for(emu, stream_timeout=0.1)
    try:
        c.negotiate()
        c.setup_outputs(FIELDS, 500.0)
        c.start()
        time.sleep(0.05)
        emu.reply_filter = filt
        t = time.monotonic()
        while c.error is None and time.monotonic() - t < 1.0:
            time.sleep(0.005)
        assert isinstance(c.error, err), c.error
        with pytest.raises(err):
            c.send_message("x")
    finally:
        emu.reply_filter = None
        c.close()


def test_dropped_connection_is_disconnected(emu):
    c = client_for(emu)
    try:
        c.negotiate()
        c.setup_outputs(FIELDS, 500.0)
        c.start()
        emu.faults.drop()
        t = time.monotonic()
        while c.error is None and time.monotonic() - t < 1.0:
            time.sleep(0.005)
        assert isinstance(c.error, Disconnected)
    finally:
        c.close()


def test_corrupted_frame_is_protocol_error(emu):
    c = client_for(emu)
    try:
        c.negotiate()
        c.setup_outputs(FIELDS, 500.0)
        c.start()
        emu.faults.corrupt = 1
        t = time.monotonic()
        while c.error is None and time.monotonic() - t < 1.0:
            time.sleep(0.005)
        assert isinstance(c.error, ProtocolError)
    finally:
        c.close()


class Scripted:
    """A raw TCP 'controller' that answers each request with the bytes a function returns."""

    def __init__(self, answer):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(1)
        self.port = self.sock.getsockname()[1]
        self.answer = answer
        self.t = threading.Thread(target=self.run, daemon=True)
        self.t.start()

    def run(self):
        self.sock.settimeout(2.0)
        try:
            conn, _ = self.sock.accept()
        except OSError:
            return
        conn.settimeout(2.0)
        try:
            while True:
                head = conn.recv(3)
                if len(head) < 3:
                    return
                size, ptype = struct.unpack(">HB", head)
                body = conn.recv(size - 3) if size > 3 else b""
                out = self.answer(ptype, body)
                if out:
                    conn.sendall(out)
        except OSError:
            return
        finally:
            conn.close()

    def close(self):
        self.sock.close()
        self.t.join(timeout=3)


def pkg(t, payload):
    return rtde.pack_package(t, payload)


@pytest.mark.parametrize("answer, call, err", [
    (lambda t, b: pkg(t, b"\x01\x01"), "negotiate", ProtocolError),        # 2 bytes, want 1
    (lambda t, b: pkg(t, b"\x00"), "negotiate", ProtocolError),            # refused
    (lambda t, b: pkg(t, b"\x01") if t == 86 else pkg(t, b"\x00" * 12), "version", ProtocolError),
    (lambda t, b: pkg(86, b"\x01") if t == 86 else pkg(83, b"\x01"), "version", ProtocolError),
    (lambda t, b: pkg(t, b"\x01") if t == 86 else None, "version", DeviceTimeout),
    (lambda t, b: pkg(t, b"\x01") if t == 86 else pkg(t, b"\x01DOUBLE"), "outputs", ProtocolError),
    (lambda t, b: pkg(t, b"\x01") if t == 86 else pkg(t, b"\x01DOUBLE,FLOAT128"), "outputs",
     ProtocolError),
    (lambda t, b: pkg(t, b"\x01") if t == 86 else pkg(t, b"\x01IN_USE"), "inputs", DeviceFault),
    (lambda t, b: pkg(t, b"\x01") if t == 86 else pkg(t, b"\x00INT32"), "inputs", ProtocolError),
    (lambda t, b: pkg(t, b"\x01") if t == 86 else b"\x00\x05M\x01", "version", DeviceTimeout),
])
def test_hostile_controller_replies(answer, call, err):
    srv = Scripted(answer)
    c = rtde.RTDEClient("127.0.0.1", srv.port, timeout=0.3)
    c.connect()
    t = time.monotonic()
    try:
        with pytest.raises(err):
            if call == "negotiate":
                c.negotiate()
            else:
                c.negotiate()
                if call == "version":
                    c.get_controller_version()
                elif call == "outputs":
                    c.setup_outputs(["timestamp", "actual_q"], 500.0)
                else:
                    c.setup_inputs(["input_int_register_0"])
        assert time.monotonic() - t < 1.0
    finally:
        c.close()
        srv.close()


def test_text_message_parsing():
    assert rtde.RTDEClient._text(b"\x02hi\x03src\x02") == (2, "src", "hi")
    with pytest.raises(ProtocolError):
        rtde.RTDEClient._text(b"\x09hi")


def test_connect_refused_is_disconnected():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    with pytest.raises(Disconnected):
        rtde.RTDEClient("127.0.0.1", port, timeout=0.3).connect()


def test_a_failing_callback_latches_an_error_instead_of_a_dead_reader(emu):
    c = client_for(emu)
    try:
        c.negotiate()
        c.setup_outputs(FIELDS, 500.0)

        def boom(data):
            raise KeyError("bug")
        c.on_data = boom
        c.start()
        t = time.monotonic()
        while c.error is None and time.monotonic() - t < 1.0:
            time.sleep(0.005)
        assert isinstance(c.error, ProtocolError) and "reader stopped" in str(c.error)
    finally:
        c.close()


def test_input_registers_belong_to_one_session(emu):
    a, b = client_for(emu), client_for(emu)
    try:
        a.negotiate()
        b.negotiate()
        a.setup_inputs(["input_int_register_5"])
        with pytest.raises(DeviceFault, match="in use"):
            b.setup_inputs(["input_int_register_5"])
        b.setup_inputs(["input_int_register_6"])  # another register is free
        a.close()
        time.sleep(0.3)  # the controller notices the session is gone and frees its registers
        c = client_for(emu)
        try:
            c.negotiate()
            c.setup_inputs(["input_int_register_5"])
        finally:
            c.close()
    finally:
        a.close()
        b.close()


def test_rt_priority_is_set_on_the_calling_thread_or_says_why_not():
    import os
    import threading

    from drivers.rt import set_thread_rt_priority

    assert set_thread_rt_priority(None) is None  # nothing asked, nothing done
    out = {}

    def worker():
        out["err"] = set_thread_rt_priority(1)
        if out["err"] is None and hasattr(os, "sched_getscheduler"):
            out["policy"] = os.sched_getscheduler(0)

    t = threading.Thread(target=worker)
    t.start()
    t.join(5)
    assert out["err"] is None or isinstance(out["err"], str)  # never raises
    if out["err"] is None:
        assert out["policy"] == os.SCHED_FIFO
        # and the GIL is handed over every 0.5 ms at most, so that thread gets it promptly
        import sys

        from drivers.rt import RT_SWITCH_INTERVAL_S
        assert sys.getswitchinterval() <= RT_SWITCH_INTERVAL_S + 1e-9
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # only that thread, not this one


class _StallingArm(KinematicArm):
    """state() blocks the controller cycle once for `stall_s` when armed."""

    def __init__(self):
        super().__init__()
        self.stall_s = 0.0

    def state(self):
        s, self.stall_s = self.stall_s, 0.0
        if s:
            time.sleep(s)
        return super().state()


@pytest.mark.parametrize("stall_s, bound, missed", [(0.02, 50, False), (0.06, 5, True)])
def test_a_late_cycle_is_caught_up_within_the_bound_and_skipped_beyond_it(stall_s, bound,
                                                                           missed):
    """A controller cycle woken a few periods late (the host took the CPU) still sends every
    cycle, late, each with its own timestamp: no gap for the client. Beyond `catch_up_cycles`
    periods the missed cycles are skipped and the client counts them by the timestamp."""
    arm = _StallingArm()
    e = URControllerEmulator(arm, powered=True, catch_up_cycles=bound)
    c = client_for(e)
    try:
        c.negotiate()
        c.setup_outputs(["timestamp"], 500.0)
        c.start()
        time.sleep(0.2)
        m0, late0, skip0 = c.stats.missed, e.late_cycles, e.skipped_cycles
        arm.stall_s = stall_s
        time.sleep(0.3)
        assert c.error is None
        assert e.late_cycles > late0  # the stall shows: cycles went out late
        if missed:
            assert e.skipped_cycles - skip0 >= 20 and c.stats.missed - m0 >= 20
        else:
            # 20 ms = 10 periods, inside a 50-period bound (wide, so that the test thread's
            # own scheduling on a loaded machine cannot reach it)
            assert e.skipped_cycles == skip0 and c.stats.missed == m0
    finally:
        c.close()
        e.close()

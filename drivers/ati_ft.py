"""ATI six-axis force/torque sensors: Net F/T (RDT over UDP, adapter "ati.netft") and the ATI CAN
OEM interface over python-can (adapter "ati.can").

Net F/T / Ethernet Axia, Raw Data Transfer (RDT), sources in shared/reference/protocols.md s. 3:
- UDP port 49152; the sensor answers to the sender ([AXIA81]).
- Request, 8 bytes big-endian `!HHI`: header 0x1234, command, sample count (0 = endless)
  ([AXIA82], NetFT). Commands: 0x0000 stop, 0x0002 start real-time streaming, 0x0003 start
  buffered streaming, 0x0042 set software bias (Net F/T manual p. 73 [NFT73]; the SCHUNK/Axia
  table disagrees on 0x0001/0x0002, so the start command is an option).
- Record, 36 bytes `!IIIiiiiii`: rdt_sequence, ft_sequence, status, Fx..Tz counts; in buffered
  mode one datagram carries several records. Status bits: 0x00020000 saturation or A/D error
  (pyNetFT `status.cpp`); which bits count as a fault is an option.
- Scaling: force = counts / cpf, torque = counts / cpt. cpf/cpt from the config, or read from the
  device over TCP port 49151 with READCALINFO (command byte 1 in a 20-byte request; reply: u16
  0x1234, u8 force unit, u8 torque unit, u32 cpf, u32 cpt, u16 scale factors x6 [AXIA75/76]).
  Unit codes 1-based per the Net F/T manual (force 1 lbf, 2 N, 3 klbf, 4 kN, 5 kg, 6 g; torque
  1 lbf-in, 2 lbf-ft, 3 N-m, 4 N-mm, 5 kg-cm, 6 kN-m); the Axia console counts from 0, so the
  base is an option (`unit_code_base`). The HTTP netftapi2.xml route (pyNetFT) is not
  implemented.

ATI CAN OEM, as implemented by KITrobotics/ati_force_torque (LGPLv3; protocol facts only):
- CAN id = (base << 4) | opcode, base 0x20 by default. READ_SG (0x0, DLC 0) is answered by two
  frames: id base|0 carries i16 status, sg0, sg2, sg4; id base|1 carries sg1, sg3, sg5 (big-endian
  int16). READ_MATRIX (0x2, data [row]) by 3 frames of 2 big-endian float32 each (id base|2);
  READ_SERIALNR (0x5) 8 ASCII bytes; READ_COUNTSPERU (0x7) i32 cpf, i32 cpt.
- F/T = M . sg / counts-per-unit, with M read row by row from the device at connect. There is no
  device-side bias in this command set: tare() is done here, in gauge space.
- UNVERIFIED: which status bits mean what (any bit in `fault_status_mask` is a fault), and the
  reply ids of READ_MATRIX / READ_COUNTSPERU (we take base|opcode, as for READ_SG).
The CAN OEM is request/response: the adapter polls READ_SG at `rate_hz` in its own thread.

Both adapters keep a time-stamped ring buffer (samples_since), never block longer than one request
deadline, and turn silence, malformed frames and status faults into typed errors when read.
"""
from __future__ import annotations

import collections
import socket
import struct
import threading
import time
from typing import Literal

import numpy as np
from pydantic import Field

from .errors import DeviceFault, DeviceTimeout, Disconnected, DriverError, ProtocolError
from .interfaces import DeviceOptions, ForceTorque
from .rt import set_thread_rt_priority
from .types import Wrench

RDT_HEADER = 0x1234
RDT_PORT = 49152
CALINFO_PORT = 49151
CMD_STOP, CMD_START_REALTIME, CMD_START_BUFFERED, CMD_BIAS = 0x0000, 0x0002, 0x0003, 0x0042
RECORD = struct.Struct("!IIIiiiiii")
REQUEST = struct.Struct("!HHI")
CALINFO = struct.Struct("!HBBII6H")

# unit code (1-based, Net F/T manual) -> factor to SI
FORCE_UNITS = {1: 4.4482216152605, 2: 1.0, 3: 4448.2216152605, 4: 1000.0, 5: 9.80665,
               6: 0.00980665}
TORQUE_UNITS = {1: 0.1129848290276167, 2: 1.3558179483314004, 3: 1.0, 4: 0.001,
                5: 0.0980665, 6: 1000.0}


class _SampleBuffer:
    """Ring buffer of tared wrenches plus the health of the stream (for typed errors on read)."""

    def __init__(self, seconds: float, rate_hz: float):
        self.buf: collections.deque[Wrench] = collections.deque(maxlen=int(seconds * rate_hz) + 16)
        self.lock = threading.Lock()
        self.last_good = -1.0  # monotonic time of the last valid sample
        self.bad_since_good = 0
        self.bad_reason = ""
        self.fault: DriverError | None = None
        self.received = 0
        self.malformed = 0
        self.missed = 0  # sequence gaps

    def add(self, w: Wrench) -> None:
        with self.lock:
            self.buf.append(w)
            self.last_good = time.monotonic()
            self.bad_since_good = 0
            self.received += 1

    def bad(self, reason: str) -> None:
        with self.lock:
            self.bad_since_good += 1
            self.malformed += 1
            self.bad_reason = reason

    def since(self, t: float) -> list[Wrench]:
        with self.lock:
            out = []
            for w in reversed(self.buf):
                if w.stamp <= t:
                    break
                out.append(w)
        out.reverse()
        return out


class _StreamingFT(ForceTorque):
    """What the two F/T adapters share: buffer, staleness and fault checks, tare in counts."""

    def __init__(self, name: str, opts, resources):
        super().__init__(name)
        self.opts = opts
        self.clock = getattr(resources, "clock", None)
        self.samples = _SampleBuffer(opts.buffer_s, opts.rate_hz)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.rt_error: str | None = None  # why the stream thread is not in SCHED_FIFO (if asked)

    def _rt(self) -> None:
        """In the stream thread: SCHED_FIFO at opts.rt_priority (opt-in; drivers/rt.py)."""
        self.rt_error = set_thread_rt_priority(getattr(self.opts, "rt_priority", None))

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic()

    def _check(self) -> None:
        s = self.samples
        if not self.connected:
            raise Disconnected("sensor not connected", self.name)
        if s.fault is not None:
            raise s.fault
        age = time.monotonic() - s.last_good if s.last_good >= 0 else float("inf")
        if age > self.opts.stale_after_s:
            if s.bad_since_good:
                raise ProtocolError(f"no valid sample for {min(age, 1e3) * 1e3:.0f} ms; "
                                    f"{s.bad_since_good} malformed: {s.bad_reason}", self.name)
            raise DeviceTimeout(f"no sample for {min(age, 1e3) * 1e3:.0f} ms (stream silent)",
                                self.name)

    def wrench(self) -> Wrench:
        self._check()
        with self.samples.lock:
            return self.samples.buf[-1]

    def samples_since(self, t: float) -> list[Wrench]:
        self._check()
        return self.samples.since(t)

    def stats(self) -> dict:
        s = self.samples
        return {"received": s.received, "malformed": s.malformed, "missed": s.missed}

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self.connected = False


# ---------------------------------------------------------------------------------------------
# Net F/T over UDP
# ---------------------------------------------------------------------------------------------
class NetFTOptions(DeviceOptions):
    host: str = "192.168.1.1"
    port: int = Field(RDT_PORT, ge=1, le=65535)
    calinfo_port: int = Field(CALINFO_PORT, ge=1, le=65535)
    counts_source: Literal["config", "tcp"] = Field(
        "config", description="cpf/cpt from here, or READCALINFO over TCP 49151")
    counts_per_force: float = Field(1_000_000.0, gt=0, description="counts per N (if config)")
    counts_per_torque: float = Field(1_000_000.0, gt=0, description="counts per N-m")
    unit_code_base: int = Field(1, ge=0, le=1, description="1: Net F/T manual; 0: Axia console")
    start_command: int = Field(CMD_START_REALTIME, ge=0, le=0xFFFF)
    bias_command: int = Field(CMD_BIAS, ge=0, le=0xFFFF)
    rate_hz: float = Field(1000.0, gt=0, description="configured RDT output rate (buffering)")
    buffer_s: float = Field(2.0, gt=0, le=60)
    stale_after_s: float = Field(0.05, gt=0, le=5, description="older latest sample: error")
    restart_after_s: float = Field(0.2, gt=0, description="re-request the stream when silent")
    timeout_s: float = Field(1.0, gt=0, le=10, description="connect: first sample / calinfo")
    fault_status_mask: int = Field(0x00020000, ge=0, le=0xFFFFFFFF)
    # SCHED_FIFO priority (drivers/rt.py) of the stream thread, as ur_rtde's rt_priority; None:
    # the default scheduler. Refused by the OS (no CAP_SYS_NICE): `rt_error` says why
    rt_priority: int | None = Field(None, ge=1, le=99)


class NetFTSensor(_StreamingFT):
    Options = NetFTOptions

    def __init__(self, name: str, options: NetFTOptions | None = None, resources=None):
        opts = options or NetFTOptions()
        super().__init__(name, opts, resources)
        self.cpf, self.cpt = opts.counts_per_force, opts.counts_per_torque
        self.force_scale, self.torque_scale = 1.0, 1.0  # device units -> SI
        self.sock: socket.socket | None = None
        self._last_rdt: int | None = None
        self._last_request = 0.0

    # --- lifecycle ---------------------------------------------------------------------------
    def connect(self) -> None:
        o = self.opts
        if o.counts_source == "tcp":
            self.read_calinfo()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.settimeout(0.02)
        try:
            self.sock.connect((o.host, o.port))
        except OSError as e:
            raise Disconnected(f"cannot reach {o.host}:{o.port}: {e}", self.name) from e
        self._stop.clear()
        self.connected = True
        self._send(o.start_command)
        self._thread = threading.Thread(target=self._rx_loop, name=f"netft:{self.name}",
                                        daemon=True)
        self._thread.start()
        deadline = time.monotonic() + o.timeout_s
        while self.samples.last_good < 0:
            if time.monotonic() > deadline:
                self.close()
                if self.samples.bad_since_good:
                    raise ProtocolError(f"only malformed datagrams from {o.host}:{o.port}: "
                                        f"{self.samples.bad_reason}", self.name)
                raise DeviceTimeout(f"no RDT data from {o.host}:{o.port} within "
                                    f"{o.timeout_s} s", self.name)
            time.sleep(0.002)

    def close(self) -> None:
        if self.sock is not None and self.connected:
            try:
                self._send(CMD_STOP)
            except DriverError:
                pass
        super().close()
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def read_calinfo(self) -> tuple[float, float]:
        """READCALINFO over TCP 49151: sets counts per unit and the unit factors to SI."""
        o = self.opts
        req = bytes([1]) + bytes(19)
        try:
            with socket.create_connection((o.host, o.calinfo_port), timeout=o.timeout_s) as s:
                s.settimeout(o.timeout_s)
                s.sendall(req)
                data = b""
                while len(data) < CALINFO.size:
                    chunk = s.recv(CALINFO.size - len(data))
                    if not chunk:
                        break
                    data += chunk
        except socket.timeout as e:
            raise DeviceTimeout(f"READCALINFO: no reply within {o.timeout_s} s", self.name) from e
        except OSError as e:
            raise Disconnected(f"READCALINFO: {o.host}:{o.calinfo_port}: {e}", self.name) from e
        if len(data) != CALINFO.size:
            raise ProtocolError(f"READCALINFO reply has {len(data)} bytes, expected "
                                f"{CALINFO.size}", self.name)
        header, fu, tu, cpf, cpt, *_scales = CALINFO.unpack(data)
        if header != RDT_HEADER:
            raise ProtocolError(f"READCALINFO reply header 0x{header:04X}, expected 0x1234",
                                self.name)
        fu, tu = fu + (1 - o.unit_code_base), tu + (1 - o.unit_code_base)
        if fu not in FORCE_UNITS or tu not in TORQUE_UNITS or cpf == 0 or cpt == 0:
            raise ProtocolError(f"READCALINFO: unknown units ({fu}, {tu}) or zero counts "
                                f"({cpf}, {cpt})", self.name)
        self.cpf, self.cpt = float(cpf), float(cpt)
        self.force_scale, self.torque_scale = FORCE_UNITS[fu], TORQUE_UNITS[tu]
        return self.cpf, self.cpt

    def _send(self, command: int, count: int = 0) -> None:
        try:
            self.sock.send(REQUEST.pack(RDT_HEADER, command, count))
        except OSError as e:  # e.g. ICMP port unreachable from an earlier datagram
            raise Disconnected(f"RDT request 0x{command:04X} failed: {e}", self.name) from e
        self._last_request = time.monotonic()

    # --- receive -----------------------------------------------------------------------------
    def _rx_loop(self) -> None:
        self._rt()
        o = self.opts
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                data = None
            except OSError:  # ICMP unreachable etc.: the sensor is not there (yet)
                data = None
                time.sleep(0.01)
            if data is not None:
                self._parse(data)
            # UDP has no connection to lose: when the stream stops, ask for it again
            idle = time.monotonic() - max(self.samples.last_good, self._last_request)
            if idle > o.restart_after_s:
                try:
                    self._send(o.start_command)
                except DriverError:
                    self._last_request = time.monotonic()

    def _parse(self, data: bytes) -> None:
        n, rem = divmod(len(data), RECORD.size)
        if n == 0 or rem:
            self.samples.bad(f"datagram of {len(data)} bytes is not a whole number of "
                             f"{RECORD.size}-byte RDT records")
            return
        now = self._now()
        period = 1.0 / self.opts.rate_hz
        for i in range(n):
            rdt, _ftseq, status, *counts = RECORD.unpack_from(data, i * RECORD.size)
            if self._last_rdt is not None and rdt > self._last_rdt + 1:
                self.samples.missed += rdt - self._last_rdt - 1
            self._last_rdt = rdt
            if status & self.opts.fault_status_mask:
                self.samples.fault = DeviceFault(f"sensor status 0x{status:08X} (saturation or "
                                                 f"A/D error)", self.name, code=status)
                continue
            self.samples.fault = None
            c = np.asarray(counts, dtype=float)
            ft = np.concatenate([c[:3] / self.cpf * self.force_scale,
                                 c[3:] / self.cpt * self.torque_scale])
            self.samples.add(Wrench.from_array(ft, now - (n - 1 - i) * period))

    # --- ForceTorque ---------------------------------------------------------------------------
    def tare(self) -> None:
        """Device-side bias (RDT command 0x0042): later samples are relative to the load now."""
        if not self.connected:
            raise Disconnected("sensor not connected", self.name)
        t_req = self._now()
        self._send(self.opts.bias_command)
        # wait (bounded) for a sample taken after the bias so wrench() is already tared
        deadline = time.monotonic() + max(4 * self.opts.stale_after_s, 0.05)
        while time.monotonic() < deadline:
            if self.samples.since(t_req + 1.5 / self.opts.rate_hz):
                return
            time.sleep(0.001)
        self._check()


# ---------------------------------------------------------------------------------------------
# ATI CAN OEM over python-can
# ---------------------------------------------------------------------------------------------
OP_READ_SG, OP_READ_MATRIX, OP_READ_SERIAL, OP_SET_CALIB, OP_READ_CPU = 0x0, 0x2, 0x5, 0x6, 0x7


class AtiCanOptions(DeviceOptions):
    interface: str = Field("socketcan", description="python-can interface: socketcan, virtual..")
    channel: str = "can0"
    bitrate: int | None = Field(None, description="None: leave the bus as configured")
    base_id: int = Field(0x20, ge=0, le=0x7F)
    calibration_index: int | None = Field(None, ge=0, le=15, description="SET_CALIB at connect")
    rate_hz: float = Field(1000.0, gt=0, le=4000, description="READ_SG polling rate")
    reply_timeout_s: float = Field(0.01, gt=0, le=1, description="per READ_SG / matrix row")
    buffer_s: float = Field(2.0, gt=0, le=60)
    stale_after_s: float = Field(0.05, gt=0, le=5)
    fault_status_mask: int = Field(0xFFFF, ge=0, le=0xFFFF)
    connect_timeout_s: float = Field(0.5, gt=0, le=10)
    # SCHED_FIFO priority (drivers/rt.py) of the stream thread, as ur_rtde's rt_priority; None:
    # the default scheduler. Refused by the OS (no CAP_SYS_NICE): `rt_error` says why
    rt_priority: int | None = Field(None, ge=1, le=99)


class AtiCanSensor(_StreamingFT):
    Options = AtiCanOptions

    def __init__(self, name: str, options: AtiCanOptions | None = None, resources=None):
        opts = options or AtiCanOptions()
        super().__init__(name, opts, resources)
        self.bus = None
        self.matrix = np.eye(6)
        self.cpf = self.cpt = 1.0
        self.serial = ""
        self._bias_sg = np.zeros(6)
        self._last_sg = np.zeros(6)
        self._bus_lock = threading.Lock()

    def _id(self, opcode: int) -> int:
        return (self.opts.base_id << 4) | opcode

    # --- bus ---------------------------------------------------------------------------------
    def _open_bus(self):
        import can

        kw = {"interface": self.opts.interface, "channel": self.opts.channel}
        if self.opts.bitrate:
            kw["bitrate"] = self.opts.bitrate
        try:
            return can.Bus(**kw)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise Disconnected(f"cannot open CAN {self.opts.interface}:{self.opts.channel}: {e}",
                               self.name) from e

    def _request(self, opcode: int, data: bytes, replies: int, timeout: float
                 ) -> list:
        """Send one request and collect `replies` frames whose id is base|0..base|opcode range.
        Frames of other ids (other nodes) are ignored; wrong DLCs are ProtocolErrors."""
        import can

        want = {self._id(opcode)} | ({self._id(1)} if opcode == OP_READ_SG else set())
        with self._bus_lock:
            for _ in range(256):  # drop late replies to an earlier, timed-out request
                if self.bus.recv(0.0) is None:
                    break
            try:
                self.bus.send(can.Message(arbitration_id=self._id(opcode), data=data,
                                          is_extended_id=False))
            except can.CanError as e:
                raise Disconnected(f"CAN send failed: {e}", self.name) from e
            got = []
            deadline = time.monotonic() + timeout
            while len(got) < replies:
                left = deadline - time.monotonic()
                if left <= 0:
                    # CAN replies carry no request id: a late reply to this request could be
                    # taken for the next one's. Wait until the board has been quiet for one
                    # timeout (bounded), discarding what still comes, before anyone asks again.
                    quiet_until = time.monotonic() + 4 * timeout
                    while time.monotonic() < quiet_until and self.bus.recv(timeout) is not None:
                        pass
                    raise DeviceTimeout(f"opcode {opcode}: {len(got)}/{replies} reply frames "
                                        f"within {timeout * 1e3:.0f} ms", self.name)
                msg = self.bus.recv(left)
                if msg is None:
                    continue
                if msg.arbitration_id in want and not (msg.dlc == 0 and
                                                       msg.arbitration_id == self._id(opcode)):
                    got.append(msg)
            return got

    def _read_matrix(self) -> None:
        m = np.zeros((6, 6))
        for row in range(6):
            frames = self._request(OP_READ_MATRIX, bytes([row]), 3, self.opts.connect_timeout_s)
            vals = []
            for f in frames:
                if f.dlc != 8:
                    raise ProtocolError(f"READ_MATRIX row {row}: frame DLC {f.dlc}, expected 8",
                                        self.name)
                vals.extend(struct.unpack(">ff", bytes(f.data)))
            m[row] = vals
        if not np.all(np.isfinite(m)) or abs(np.linalg.det(m)) < 1e-12:
            raise ProtocolError("READ_MATRIX: calibration matrix is not finite / singular",
                                self.name)
        self.matrix = m

    def connect(self) -> None:
        o = self.opts
        self.bus = self._open_bus()
        try:
            if o.calibration_index is not None:
                self._request_noreply(OP_SET_CALIB, bytes([o.calibration_index]))
            f = self._request(OP_READ_CPU, b"", 1, o.connect_timeout_s)[0]
            if f.dlc != 8:
                raise ProtocolError(f"READ_COUNTSPERU: DLC {f.dlc}, expected 8", self.name)
            cpf, cpt = struct.unpack(">ii", bytes(f.data))
            if cpf <= 0 or cpt <= 0:
                raise ProtocolError(f"READ_COUNTSPERU: counts {cpf}, {cpt} must be > 0",
                                    self.name)
            self.cpf, self.cpt = float(cpf), float(cpt)
            s = self._request(OP_READ_SERIAL, b"", 1, o.connect_timeout_s)[0]
            self.serial = bytes(s.data).decode("ascii", "replace").strip("\x00 ")
            self._read_matrix()
        except DriverError:
            self.bus.shutdown()
            self.bus = None
            raise
        self._stop.clear()
        self.connected = True
        self._thread = threading.Thread(target=self._poll_loop, name=f"atican:{self.name}",
                                        daemon=True)
        self._thread.start()
        deadline = time.monotonic() + o.connect_timeout_s
        while self.samples.last_good < 0 and time.monotonic() < deadline:
            time.sleep(0.002)
        self._check()

    def _request_noreply(self, opcode: int, data: bytes) -> None:
        import can

        with self._bus_lock:
            self.bus.send(can.Message(arbitration_id=self._id(opcode), data=data,
                                      is_extended_id=False))

    def close(self) -> None:
        super().close()
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None

    # --- polling -----------------------------------------------------------------------------
    def read_gauges(self) -> tuple[int, np.ndarray]:
        frames = self._request(OP_READ_SG, b"", 2, self.opts.reply_timeout_s)
        a = next((f for f in frames if f.arbitration_id == self._id(0)), None)
        b = next((f for f in frames if f.arbitration_id == self._id(1)), None)
        if a is None or b is None:
            raise ProtocolError("READ_SG: expected one frame each on base|0 and base|1",
                                self.name)
        if a.dlc != 8 or b.dlc != 6:
            raise ProtocolError(f"READ_SG: DLCs {a.dlc}/{b.dlc}, expected 8/6", self.name)
        status, sg0, sg2, sg4 = struct.unpack(">hhhh", bytes(a.data))
        sg1, sg3, sg5 = struct.unpack(">hhh", bytes(b.data))
        return status & 0xFFFF, np.array([sg0, sg1, sg2, sg3, sg4, sg5], dtype=float)

    def _poll_loop(self) -> None:
        self._rt()
        period = 1.0 / self.opts.rate_hz
        nxt = time.monotonic()
        while not self._stop.is_set():
            try:
                status, sg = self.read_gauges()
                if status & self.opts.fault_status_mask:
                    self.samples.fault = DeviceFault(f"CAN status word 0x{status:04X}",
                                                     self.name, code=status)
                else:
                    self.samples.fault = None
                    self._last_sg = sg
                    ft = self.matrix @ (sg - self._bias_sg)
                    ft[:3] /= self.cpf
                    ft[3:] /= self.cpt
                    self.samples.add(Wrench.from_array(ft, self._now()))
            except ProtocolError as e:
                self.samples.bad(e.message)
            except DeviceTimeout:
                pass  # staleness is reported by wrench()
            except DriverError:
                time.sleep(0.01)
            nxt += period
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.05:
                nxt = time.monotonic()  # fell behind: do not burst

    def tare(self) -> None:
        """Zero at the current load, in gauge space (the CAN OEM has no bias command)."""
        self._check()
        t = self._now()
        deadline = time.monotonic() + 0.2
        while not self.samples.since(t) and time.monotonic() < deadline:
            time.sleep(0.001)
        self._check()
        self._bias_sg = self._last_sg.copy()

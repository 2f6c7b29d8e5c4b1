"""Our own RTDE client (UR Real-Time Data Exchange, TCP port 30004), no ur_rtde dependency.

Sources (see /work/shared/reference/protocols.md section 1):
- UniversalRobots/RTDE_Python_Client_Library `rtde/rtde.py` (package types V v M U O I S P,
  header `">HB"` = u16 size incl. header + u8 type, protocol version 2, setup payloads: outputs =
  f64 frequency + comma-separated names, reply u8 recipe id + comma-separated types; text message
  v2 = u8 len + message + u8 len + source + u8 level) and `rtde/serialize.py` (type encodings,
  NOT_FOUND / IN_USE in setup replies).
- UR RTDE guide (docs.universal-robots.com): 500 Hz on e-Series, 125 Hz on CB3; an overloaded
  controller skips packages and sends the newest.

Everything is big-endian. The reader thread parses strictly: a size below 3 or above
`max_package`, a package type we do not know, a data package whose length is not exactly the
recipe's size or whose recipe id is not ours, or a control reply of the wrong length is a
`ProtocolError`; silence while streaming longer than `stream_timeout` is a `DeviceTimeout`. Either
error is latched (`client.error`), the socket is closed, and every waiter gets it: nothing hangs.
"""
from __future__ import annotations

import collections
import queue
import socket
import struct
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

from drivers.rt import set_thread_rt_priority
from drivers.tcp import close_quietly, connect_tcp
from drivers.errors import (DeviceFault, DeviceTimeout, Disconnected, DriverError,
                            InvalidCommand, ProtocolError)

DEFAULT_PORT = 30004
PROTOCOL_VERSION = 2

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
SETUP_OUTPUTS = ord("O")
SETUP_INPUTS = ord("I")
START = ord("S")
PAUSE = ord("P")
PACKAGE_TYPES = {REQUEST_PROTOCOL_VERSION, GET_URCONTROL_VERSION, TEXT_MESSAGE, DATA_PACKAGE,
                 SETUP_OUTPUTS, SETUP_INPUTS, START, PAUSE}
HEADER = struct.Struct(">HB")

# serialize.py
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
    "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I",
}
TYPE_WIDTH = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}

# Field types the emulator (and tests) need to answer a setup; the real controller knows them all.
FIELD_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE", "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE",
    "actual_q": "VECTOR6D", "actual_qd": "VECTOR6D", "target_q": "VECTOR6D",
    "actual_TCP_pose": "VECTOR6D", "actual_TCP_speed": "VECTOR6D",
    "actual_TCP_force": "VECTOR6D", "target_TCP_pose": "VECTOR6D", "tcp_offset": "VECTOR6D",
    "robot_mode": "INT32", "safety_mode": "INT32", "safety_status": "INT32",
    "runtime_state": "UINT32", "robot_status_bits": "UINT32", "safety_status_bits": "UINT32",
    "actual_digital_input_bits": "UINT64", "actual_digital_output_bits": "UINT64",
}
for _i in range(48):
    for _side in ("input", "output"):
        FIELD_TYPES[f"{_side}_int_register_{_i}"] = "INT32"
        FIELD_TYPES[f"{_side}_double_register_{_i}"] = "DOUBLE"

# enumerations (protocols.md): robot_mode, runtime_state, safety_status_bits
ROBOT_MODE = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING",
              3: "POWER_OFF", 4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING",
              8: "UPDATING_FIRMWARE"}  # only 0, 5, 7 verified [TK]; the rest from memory
RUNTIME_STATE = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED",
                 5: "RESUMING"}
SAFETY_BIT_PROTECTIVE_STOP = 1 << 2
SAFETY_BITS_ESTOP = (1 << 5) | (1 << 6) | (1 << 7)
SAFETY_BIT_FAULT = 1 << 9


def pack_package(ptype: int, payload: bytes = b"") -> bytes:
    return HEADER.pack(HEADER.size + len(payload), ptype) + payload


@dataclass
class Recipe:
    """A negotiated output or input recipe."""

    id: int
    names: list[str]
    types: list[str]
    fmt: struct.Struct = field(init=False)

    def __post_init__(self) -> None:
        self.fmt = struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in self.types))

    @property
    def size(self) -> int:
        return self.fmt.size

    def unpack(self, data: bytes) -> dict[str, Any]:
        flat = self.fmt.unpack(data)
        out, i = {}, 0
        for n, t in zip(self.names, self.types):
            w = TYPE_WIDTH.get(t, 1)
            out[n] = flat[i:i + w] if w > 1 else flat[i]
            i += w
        return out

    def pack(self, values: dict[str, Any]) -> bytes:
        flat: list = []
        for n, t in zip(self.names, self.types):
            v = values[n]
            flat.extend(v) if TYPE_WIDTH.get(t, 1) > 1 else flat.append(v)
        return self.fmt.pack(*flat)


def parse_types(names: Sequence[str], reply: bytes, what: str) -> tuple[int, list[str]]:
    """Setup reply: u8 recipe id + comma-separated types, one per requested name."""
    if len(reply) < 1:
        raise ProtocolError(f"{what} reply is empty")
    rid = reply[0]
    try:
        types = reply[1:].decode("ascii").split(",") if len(reply) > 1 else []
    except UnicodeDecodeError:
        raise ProtocolError(f"{what} reply types are not ASCII") from None
    if len(types) != len(names):
        raise ProtocolError(f"{what}: asked for {len(names)} fields, reply has {len(types)} types")
    for n, t in zip(names, types):
        if t == "NOT_FOUND":
            raise InvalidCommand(f"{what}: the controller does not know the field {n!r}")
        if t == "IN_USE":
            raise DeviceFault(f"{what}: {n!r} is in use by a fieldbus (EtherNet/IP, PROFINET, "
                              f"Modbus) on the controller", code="IN_USE")
        if t not in TYPE_FORMATS:
            raise ProtocolError(f"{what}: unknown type {t!r} for field {n!r}")
    if rid == 0:
        raise ProtocolError(f"{what}: recipe id 0 (the controller refused the recipe)")
    return rid, types


@dataclass
class StreamStats:
    packages: int = 0
    missed: int = 0                 # by the controller timestamp (gaps of more than one period)
    arrivals: collections.deque = field(default_factory=lambda: collections.deque(maxlen=20000))


class RTDEClient:
    """One RTDE session. Use: connect(), negotiate(), setup_outputs(), setup_inputs(), start()."""

    def __init__(self, host: str, port: int = DEFAULT_PORT, timeout: float = 1.0,
                 stream_timeout: float = 0.1, device: str | None = None,
                 max_package: int = 4096):
        self.host, self.port = host, port
        self.timeout = timeout
        self.stream_timeout = stream_timeout
        self.device = device
        self.max_package = max_package
        self.output: Recipe | None = None
        self.inputs: dict[int, Recipe] = {}
        self.controller_version: tuple[int, int, int, int] | None = None
        self.error: DriverError | None = None
        self.messages: collections.deque = collections.deque(maxlen=200)
        self.stats = StreamStats()
        self.on_data: Callable[[dict[str, Any]], None] | None = None
        self.latest: dict[str, Any] | None = None
        self.frequency = 0.0
        self._sock: socket.socket | None = None
        self._replies: "queue.Queue[tuple[int, bytes]]" = queue.Queue()
        self._reader: threading.Thread | None = None
        self._streaming = False
        self._last_data = 0.0
        self._last_ts: float | None = None
        self._send_lock = threading.Lock()
        self._closing = False
        self.rt_priority: int | None = None  # SCHED_FIFO for the reader thread (drivers/rt.py)
        self.rt_error: str | None = None

    # --- connection --------------------------------------------------------------------------
    def connect(self) -> None:
        s = connect_tcp(self.host, self.port, self.timeout, "RTDE", self.device, nodelay=True)
        s.settimeout(0.02)  # the reader wakes this often to check deadlines
        self._sock = s
        self.error = None
        self._closing = False
        self._reader = threading.Thread(target=self._read_loop, name="rtde-reader", daemon=True)
        self._reader.start()

    def close(self) -> None:
        self._closing = True
        s, self._sock = self._sock, None
        close_quietly(s, shutdown=True)
        if self._reader is not None and self._reader is not threading.current_thread():
            self._reader.join(timeout=1.0)
        self._reader = None
        self._streaming = False

    @property
    def connected(self) -> bool:
        return self._sock is not None and self.error is None

    def data_age(self) -> float:
        """Seconds since the last data package (inf before the first)."""
        return time.monotonic() - self._last_data if self.latest is not None else float("inf")

    def _fail(self, err: DriverError) -> None:
        if err.device is None:
            err.device = self.device
        if self.error is None and not self._closing:
            self.error = err
        s, self._sock = self._sock, None
        if s is not None:
            try:
                s.close()
            except OSError:
                pass
        self._replies.put((-1, b""))  # wake a waiting request

    # --- reader ------------------------------------------------------------------------------
    def _read_loop(self) -> None:
        self.rt_error = set_thread_rt_priority(self.rt_priority)
        buf = b""
        while True:
            s = self._sock
            if s is None:
                return
            try:
                chunk = s.recv(65536)
            except socket.timeout:
                chunk = None
            except OSError as e:
                if not self._closing:
                    self._fail(Disconnected(f"RTDE connection lost: {e}"))
                return
            now = time.monotonic()
            if chunk == b"":
                if not self._closing:
                    self._fail(Disconnected("RTDE: the controller closed the connection"))
                return
            if chunk:
                buf += chunk
                try:
                    buf = self._parse(buf, now)
                except DriverError as e:
                    self._fail(e)
                    return
                except Exception as e:  # noqa: BLE001 -- a bug in a callback must not leave
                    # a dead reader behind a "connected" client: latch it as a typed error
                    self._fail(ProtocolError(f"RTDE reader stopped: {type(e).__name__}: {e}"))
                    return
            if self._streaming and now - self._last_data > self.stream_timeout:
                self._fail(DeviceTimeout(f"RTDE: no data package for "
                                         f"{1000 * (now - self._last_data):.0f} ms "
                                         f"(stream_timeout {1000 * self.stream_timeout:.0f} ms)"))
                return

    def _parse(self, buf: bytes, now: float) -> bytes:
        while len(buf) >= HEADER.size:
            size, ptype = HEADER.unpack_from(buf, 0)
            if size < HEADER.size or size > self.max_package:
                raise ProtocolError(f"RTDE package size {size} outside [3, {self.max_package}]")
            if ptype not in PACKAGE_TYPES:
                raise ProtocolError(f"RTDE unknown package type {ptype} ({chr(ptype)!r})"
                                    if 32 <= ptype < 127 else f"RTDE unknown package type {ptype}")
            if len(buf) < size:
                break
            payload, buf = buf[HEADER.size:size], buf[size:]
            if ptype == DATA_PACKAGE:
                self._on_data(payload, now)
            elif ptype == TEXT_MESSAGE:
                self.messages.append(self._text(payload))
            else:
                self._replies.put((ptype, payload))
        return buf

    def _on_data(self, payload: bytes, now: float) -> None:
        out = self.output
        if out is None:
            raise ProtocolError("RTDE data package before any output recipe")
        if len(payload) < 1 or payload[0] != out.id:
            rid = payload[0] if payload else None
            if rid in self.inputs:  # should never come from a controller
                raise ProtocolError(f"RTDE data package with input recipe id {rid}")
            raise ProtocolError(f"RTDE data package for recipe {rid}, ours is {out.id}")
        if len(payload) - 1 != out.size:
            raise ProtocolError(f"RTDE data package of {len(payload) - 1} bytes, "
                                f"the recipe needs {out.size}")
        data = out.unpack(payload[1:])
        st = self.stats
        st.packages += 1
        st.arrivals.append(now)
        ts = data.get("timestamp")
        if ts is not None and self._last_ts is not None and self.frequency > 0:
            gap = round((ts - self._last_ts) * self.frequency)
            if gap > 1:
                st.missed += gap - 1
        self._last_ts = ts
        self._last_data = now
        self.latest = data
        if self.on_data is not None:
            self.on_data(data)

    @staticmethod
    def _text(payload: bytes) -> tuple[int, str, str]:
        """v2 text message: u8 len + message + u8 len + source + u8 level."""
        try:
            n = payload[0]
            msg = payload[1:1 + n]
            m = payload[1 + n]
            src = payload[2 + n:2 + n + m]
            level = payload[2 + n + m]
            if len(payload) != 3 + n + m:
                raise IndexError
        except IndexError:
            raise ProtocolError(f"RTDE text message of {len(payload)} bytes is malformed") from None
        return level, src.decode("utf-8", "replace"), msg.decode("utf-8", "replace")

    # --- requests ----------------------------------------------------------------------------
    def _send(self, ptype: int, payload: bytes = b"") -> None:
        if self.error is not None:
            raise self.error
        s = self._sock
        if s is None:
            raise Disconnected("RTDE: not connected", device=self.device)
        try:
            with self._send_lock:
                s.sendall(pack_package(ptype, payload))
        except OSError as e:
            self._fail(Disconnected(f"RTDE send failed: {e}"))
            raise self.error or Disconnected("RTDE send failed", device=self.device) from None

    def _request(self, ptype: int, payload: bytes = b"", what: str = "") -> bytes:
        what = what or f"RTDE request {chr(ptype)}"
        while not self._replies.empty():  # stale replies from an earlier, timed-out request
            self._replies.get_nowait()
        self._send(ptype, payload)
        deadline = time.monotonic() + self.timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                err = DeviceTimeout(f"{what}: no reply within {self.timeout:.2f} s",
                                    device=self.device)
                self._fail(err)
                raise err
            try:
                rtype, body = self._replies.get(timeout=left)
            except queue.Empty:
                continue
            if rtype == -1:
                raise self.error or Disconnected(f"{what}: connection closed", device=self.device)
            if rtype != ptype:
                err = ProtocolError(f"{what}: reply of type {chr(rtype)!r}, expected "
                                    f"{chr(ptype)!r}", device=self.device)
                self._fail(err)
                raise err
            return body

    def _u8_reply(self, body: bytes, what: str) -> bool:
        if len(body) != 1:
            err = ProtocolError(f"{what}: reply of {len(body)} bytes, expected 1",
                                device=self.device)
            self._fail(err)
            raise err
        return body[0] != 0

    def negotiate(self, version: int = PROTOCOL_VERSION) -> None:
        ok = self._u8_reply(self._request(REQUEST_PROTOCOL_VERSION, struct.pack(">H", version),
                                          "RTDE protocol version"), "RTDE protocol version")
        if not ok:
            raise ProtocolError(f"RTDE: the controller refused protocol version {version}",
                                device=self.device)

    def get_controller_version(self) -> tuple[int, int, int, int]:
        body = self._request(GET_URCONTROL_VERSION, b"", "RTDE controller version")
        if len(body) != 16:
            err = ProtocolError(f"RTDE controller version reply of {len(body)} bytes, expected 16",
                                device=self.device)
            self._fail(err)
            raise err
        v = struct.unpack(">IIII", body)
        if v[0] == 3 and v[1] <= 2 and v[2] < 19171:
            raise DeviceFault(f"controller {'.'.join(map(str, v))} older than 3.2.19171 has no "
                              f"usable RTDE", device=self.device)
        self.controller_version = v  # type: ignore[assignment]
        return v  # type: ignore[return-value]

    def setup_outputs(self, names: Sequence[str], frequency: float) -> Recipe:
        payload = struct.pack(">d", frequency) + ",".join(names).encode("ascii")
        body = self._request(SETUP_OUTPUTS, payload, "RTDE output setup")
        try:
            rid, types = parse_types(names, body, "RTDE output setup")
        except DriverError as e:
            e.device = self.device
            raise
        self.output = Recipe(rid, list(names), types)
        self.frequency = frequency
        return self.output

    def setup_inputs(self, names: Sequence[str]) -> Recipe:
        body = self._request(SETUP_INPUTS, ",".join(names).encode("ascii"), "RTDE input setup")
        try:
            rid, types = parse_types(names, body, "RTDE input setup")
        except DriverError as e:
            e.device = self.device
            raise
        r = Recipe(rid, list(names), types)
        self.inputs[rid] = r
        return r

    def start(self) -> None:
        self._last_data = time.monotonic() + self.timeout  # first package may take a moment
        self._streaming = True
        if not self._u8_reply(self._request(START, b"", "RTDE start"), "RTDE start"):
            self._streaming = False
            raise DeviceFault("RTDE: the controller refused to start the stream",
                              device=self.device)

    def pause(self) -> None:
        self._streaming = False
        if not self._u8_reply(self._request(PAUSE, b"", "RTDE pause"), "RTDE pause"):
            raise DeviceFault("RTDE: the controller refused to pause", device=self.device)

    def send_inputs(self, recipe: Recipe, values: dict[str, Any]) -> None:
        self._send(DATA_PACKAGE, bytes([recipe.id]) + recipe.pack(values))

    def send_message(self, message: str, source: str = "powdercell", level: int = 3) -> None:
        m, s = message.encode("utf-8")[:255], source.encode("utf-8")[:255]
        self._send(TEXT_MESSAGE, bytes([len(m)]) + m + bytes([len(s)]) + s + bytes([level]))

"""b-CAP wire protocol (Denso RC8/RC9, port 5007): packets, VARIANT codec, a strict client.

Sources (see /work/shared/reference/protocols.md section 2):
- DENSORobot/orin_bcap: `C/include/bcap_common.h`, `bcap_funcid.h` (function ids),
  `Python/bCAPClient/bcapclient.py` (packet `"<bIHhiH...b"`, argument = u32 length + VARIANT,
  VARIANT = u16 vt + u32 count + data, S_EXECUTING replies skipped until the serial matches).
- ShoheiKobata/orin_bcap_python_samples `SimpleSamples/04_00_Move.py`, `05_00_slvMove.py`
  (session order, Robot_Execute command names, slave mode).
- DENSORobot/denso_robot_ros `denso_robot_core` (slave-mode flags, 8 ms cycle, handle as VT_UI4).

Packet (little-endian): SOH 0x01 | u32 length (whole packet) | u16 serial | u16 reserved |
i32 function id (request) or HRESULT (reply) | u16 argc | argc x (u32 len + VARIANT) | EOT 0x04.

Unverified details, made configurable: the VARIANT type used for handles (DENSO's Python client
sends I4, the ROS driver UI4: `handle_vt`), the reserved field (we write 0 as DENSO's Python
client does on TCP). HRESULT codes other than S_OK/S_EXECUTING are mapped by sign and a small table.

Parsing is strict: wrong SOH/EOT, a length outside [16, max_packet], an argument whose declared
length disagrees with its VARIANT, an unknown vt, or trailing bytes raise `ProtocolError`; every
socket read has a deadline (`DeviceTimeout`). After either, the stream cannot be trusted and the
client closes it (`Disconnected` on the next call until `reconnect()`).
"""
from __future__ import annotations

import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Sequence

from drivers.tcp import close_quietly, connect_tcp
from drivers.errors import (DeviceFault, DeviceTimeout, Disconnected, DriverError,
                            InvalidCommand, ProtocolError)

SOH, EOT = 0x01, 0x04
HEADER = struct.Struct("<BIHHiH")  # SOH, length, serial, reserved, id/HRESULT, argc
MIN_PACKET = HEADER.size + 1       # 16
DEFAULT_PORT = 5007

S_OK = 0
S_EXECUTING = 0x00000900

# bcap_funcid.h
ID_SERVICE_START = 1
ID_SERVICE_STOP = 2
ID_CONTROLLER_CONNECT = 3
ID_CONTROLLER_DISCONNECT = 4
ID_CONTROLLER_GETROBOT = 7
ID_CONTROLLER_GETVARIABLE = 9
ID_CONTROLLER_EXECUTE = 17
ID_ROBOT_GETVARIABLE = 62
ID_ROBOT_EXECUTE = 64
ID_ROBOT_HALT = 70
ID_ROBOT_MOVE = 72
ID_ROBOT_RELEASE = 84
ID_VARIABLE_GETVALUE = 101
ID_VARIABLE_PUTVALUE = 102
ID_VARIABLE_RELEASE = 111

# VARTYPE (OLE Automation; same numbers in orin_bcap variant.py)
VT_EMPTY, VT_NULL, VT_I2, VT_I4, VT_R4, VT_R8, VT_CY, VT_DATE, VT_BSTR = 0, 1, 2, 3, 4, 5, 6, 7, 8
VT_ERROR, VT_BOOL, VT_VARIANT = 10, 11, 12
VT_UI1, VT_UI2, VT_UI4, VT_I8, VT_UI8 = 17, 18, 19, 20, 21
VT_ARRAY = 0x2000

_SCALAR = {VT_I2: "h", VT_I4: "i", VT_R4: "f", VT_R8: "d", VT_CY: "q", VT_DATE: "d",
           VT_ERROR: "i", VT_BOOL: "h", VT_UI1: "B", VT_UI2: "H", VT_UI4: "I", VT_I8: "q",
           VT_UI8: "Q"}

# HRESULTs we name. E_* generic COM codes are standard; 0x83201483 "buffer full" is quoted by
# the ROS driver (protocols.md). Everything else negative is a DeviceFault carrying its code.
E_FAIL = -0x7FFFBFFB            # 0x80004005
E_INVALIDARG = -0x7FF8FFA9      # 0x80070057
E_NOTIMPL = -0x7FFFBFFF         # 0x80004001
E_HANDLE = -0x7FF8FFFA          # 0x80070006
E_BUF_FULL = struct.unpack("<i", struct.pack("<I", 0x83201483))[0]
HRESULT_NAMES = {E_FAIL: "E_FAIL", E_INVALIDARG: "E_INVALIDARG", E_NOTIMPL: "E_NOTIMPL",
                 E_HANDLE: "E_HANDLE", E_BUF_FULL: "slave buffer full"}


def hresult_hex(h: int) -> str:
    return f"0x{h & 0xFFFFFFFF:08X}"


@dataclass(frozen=True)
class Variant:
    """An explicitly typed value (e.g. a handle as VT_UI4, a float32)."""

    vt: int
    value: Any


class VariantError(ValueError):
    pass


# --- VARIANT encoding ------------------------------------------------------------------------

def _bstr(s: str) -> bytes:
    b = s.encode("utf-16le")
    return struct.pack("<I", len(b)) + b


def encode_variant(v: Any) -> bytes:
    """One VARIANT (vt, count, data). Python types: None, bool, int (I4), float (R8), str (BSTR),
    bytes (UI1 array), homogeneous lists (typed arrays), mixed lists (VARIANT array), Variant."""
    if isinstance(v, Variant):
        vt, val = v.vt, v.value
        if vt & VT_ARRAY:
            base = vt & ~VT_ARRAY
            if base == VT_UI1:
                return struct.pack("<HI", vt, len(val)) + bytes(val)
            if base == VT_BSTR:
                return struct.pack("<HI", vt, len(val)) + b"".join(_bstr(s) for s in val)
            if base == VT_VARIANT:
                return struct.pack("<HI", vt, len(val)) + b"".join(encode_variant(x) for x in val)
            if base == VT_BOOL:
                val = [-1 if x else 0 for x in val]
            fmt = _SCALAR.get(base)
            if fmt is None:
                raise VariantError(f"cannot encode array of vt {base}")
            return struct.pack(f"<HI{len(val)}{fmt}", vt, len(val), *val)
        if vt in (VT_EMPTY, VT_NULL):
            return struct.pack("<HI", vt, 1)
        if vt == VT_BSTR:
            return struct.pack("<HI", vt, 1) + _bstr(val)
        if vt == VT_BOOL:
            val = -1 if val else 0
        fmt = _SCALAR.get(vt)
        if fmt is None:
            raise VariantError(f"cannot encode vt {vt}")
        return struct.pack(f"<HI{fmt}", vt, 1, val)
    if v is None:
        return struct.pack("<HI", VT_EMPTY, 1)
    if isinstance(v, bool):
        return encode_variant(Variant(VT_BOOL, v))
    if isinstance(v, int):
        return encode_variant(Variant(VT_I4, v))
    if isinstance(v, float):
        return encode_variant(Variant(VT_R8, v))
    if isinstance(v, str):
        return encode_variant(Variant(VT_BSTR, v))
    if isinstance(v, (bytes, bytearray)):
        return encode_variant(Variant(VT_UI1 | VT_ARRAY, bytes(v)))
    if isinstance(v, (list, tuple)):
        if len(v) == 0:
            return struct.pack("<HI", VT_EMPTY, 1)
        types = {type(x) for x in v}
        if len(types) == 1:
            t = types.pop()
            if t is float:
                return encode_variant(Variant(VT_R8 | VT_ARRAY, list(v)))
            if t is int:
                return encode_variant(Variant(VT_I4 | VT_ARRAY, list(v)))
            if t is bool:
                return encode_variant(Variant(VT_BOOL | VT_ARRAY, list(v)))
            if t is str:
                return encode_variant(Variant(VT_BSTR | VT_ARRAY, list(v)))
        return encode_variant(Variant(VT_VARIANT | VT_ARRAY, list(v)))
    raise VariantError(f"cannot encode {type(v).__name__} as a VARIANT")


def decode_variant(buf: bytes, off: int = 0) -> tuple[Any, int]:
    """Decode one VARIANT at `off`; returns (value, new offset). Raises VariantError."""
    try:
        vt, count = struct.unpack_from("<HI", buf, off)
    except struct.error:
        raise VariantError(f"VARIANT header truncated at byte {off}") from None
    off += 6
    if vt & VT_ARRAY:
        base = vt & ~VT_ARRAY
        if count > len(buf):  # every element takes at least one byte (except EMPTY, not allowed)
            raise VariantError(f"array count {count} larger than the packet")
        if base == VT_UI1:
            if off + count > len(buf):
                raise VariantError("byte array truncated")
            return bytes(buf[off:off + count]), off + count
        if base == VT_BSTR:
            out = []
            for _ in range(count):
                s, off = _decode_bstr(buf, off)
                out.append(s)
            return out, off
        if base == VT_VARIANT:
            out = []
            for _ in range(count):
                x, off = decode_variant(buf, off)
                out.append(x)
            return out, off
        fmt = _SCALAR.get(base)
        if fmt is None:
            raise VariantError(f"unknown array element vt {base}")
        size = struct.calcsize("<" + fmt) * count
        if off + size > len(buf):
            raise VariantError("array data truncated")
        vals = list(struct.unpack_from(f"<{count}{fmt}", buf, off))
        if base == VT_BOOL:
            vals = [x != 0 for x in vals]
        return vals, off + size
    if count != 1:
        raise VariantError(f"scalar vt {vt} with count {count} (must be 1)")
    if vt in (VT_EMPTY, VT_NULL):
        return None, off
    if vt == VT_BSTR:
        return _decode_bstr(buf, off)
    fmt = _SCALAR.get(vt)
    if fmt is None:
        raise VariantError(f"unknown vt {vt}")
    try:
        (val,) = struct.unpack_from("<" + fmt, buf, off)
    except struct.error:
        raise VariantError(f"vt {vt} data truncated") from None
    if vt == VT_BOOL:
        val = val != 0
    return val, off + struct.calcsize("<" + fmt)


def _decode_bstr(buf: bytes, off: int) -> tuple[str, int]:
    try:
        (n,) = struct.unpack_from("<I", buf, off)
    except struct.error:
        raise VariantError("BSTR length truncated") from None
    off += 4
    if n % 2 or off + n > len(buf):
        raise VariantError(f"BSTR of {n} bytes does not fit / is not UTF-16")
    try:
        return bytes(buf[off:off + n]).decode("utf-16le"), off + n
    except UnicodeDecodeError as e:
        raise VariantError(f"BSTR is not UTF-16LE: {e}") from None


# --- packets ---------------------------------------------------------------------------------

@dataclass
class Packet:
    serial: int
    code: int          # function id (request) or HRESULT (reply)
    args: list
    reserved: int = 0


def encode_packet(p: Packet) -> bytes:
    body = b""
    for a in p.args:
        v = encode_variant(a)
        body += struct.pack("<I", len(v)) + v
    length = HEADER.size + len(body) + 1
    return HEADER.pack(SOH, length, p.serial & 0xFFFF, p.reserved & 0xFFFF, p.code,
                       len(p.args)) + body + bytes([EOT])


def decode_packet(buf: bytes) -> Packet:
    """Strictly decode one whole packet; raises ProtocolError."""
    if len(buf) < MIN_PACKET:
        raise ProtocolError(f"b-CAP packet of {len(buf)} bytes is shorter than {MIN_PACKET}")
    soh, length, serial, reserved, code, argc = HEADER.unpack_from(buf, 0)
    if soh != SOH:
        raise ProtocolError(f"b-CAP packet starts with 0x{soh:02X}, expected SOH 0x01")
    if length != len(buf):
        raise ProtocolError(f"b-CAP length field {length} but packet has {len(buf)} bytes")
    if buf[-1] != EOT:
        raise ProtocolError(f"b-CAP packet ends with 0x{buf[-1]:02X}, expected EOT 0x04")
    off, end = HEADER.size, len(buf) - 1
    args = []
    try:
        for i in range(argc):
            if off + 4 > end:
                raise ProtocolError(f"b-CAP argument {i} of {argc} missing (packet too short)")
            (alen,) = struct.unpack_from("<I", buf, off)
            off += 4
            if off + alen > end:
                raise ProtocolError(f"b-CAP argument {i} declares {alen} bytes, "
                                    f"{end - off} left")
            val, used = decode_variant(buf[off:off + alen], 0)
            if used != alen:
                raise ProtocolError(f"b-CAP argument {i} declares {alen} bytes, "
                                    f"its VARIANT has {used}")
            args.append(val)
            off += alen
    except VariantError as e:
        raise ProtocolError(f"b-CAP bad VARIANT: {e}") from None
    if off != end:
        raise ProtocolError(f"b-CAP packet has {end - off} bytes after its {argc} arguments")
    return Packet(serial, code, args, reserved)


def recv_exact(sock: socket.socket, n: int, deadline: float) -> bytes:
    """Read exactly n bytes before `deadline` (time.monotonic); DeviceTimeout / Disconnected."""
    chunks, got = [], 0
    while got < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise DeviceTimeout(f"no complete reply within the deadline ({got}/{n} bytes)")
        sock.settimeout(left)
        try:
            c = sock.recv(n - got)
        except socket.timeout:
            raise DeviceTimeout(f"no complete reply within the deadline "
                                f"({got}/{n} bytes)") from None
        except OSError as e:
            raise Disconnected(f"connection lost: {e}") from None
        if not c:
            raise Disconnected("peer closed the connection")
        chunks.append(c)
        got += len(c)
    return b"".join(chunks)


def read_packet(sock: socket.socket, deadline: float, max_packet: int = 1 << 20) -> bytes:
    head = recv_exact(sock, 5, deadline)
    if head[0] != SOH:
        raise ProtocolError(f"b-CAP packet starts with 0x{head[0]:02X}, expected SOH 0x01")
    (length,) = struct.unpack_from("<I", head, 1)
    if length < MIN_PACKET or length > max_packet:
        raise ProtocolError(f"b-CAP length field {length} outside [{MIN_PACKET}, {max_packet}]")
    return head + recv_exact(sock, length - 5, deadline)


# --- client ----------------------------------------------------------------------------------

def hresult_error(h: int, what: str, device: str | None) -> DriverError:
    name = HRESULT_NAMES.get(h, "")
    msg = f"{what} failed: HRESULT {hresult_hex(h)}{' ' + name if name else ''}"
    if h in (E_INVALIDARG, E_NOTIMPL):
        return InvalidCommand(msg, device=device, code=hresult_hex(h))
    return DeviceFault(msg, device=device, code=hresult_hex(h))


class BCAPClient:
    """One TCP b-CAP connection. `call()` is thread-safe (one request in flight)."""

    def __init__(self, host: str, port: int = DEFAULT_PORT, timeout: float = 1.0,
                 exec_timeout: float = 60.0, device: str | None = None,
                 max_packet: int = 1 << 20, max_stale: int = 16):
        self.host, self.port = host, port
        self.timeout = timeout            # per reply (and between S_EXECUTING keep-alives)
        self.exec_timeout = exec_timeout  # whole call including S_EXECUTING
        self.device = device
        self.max_packet = max_packet
        self.max_stale = max_stale
        self._sock: socket.socket | None = None
        self._serial = 0
        self._lock = threading.Lock()
        self.calls = 0

    def connect(self) -> None:
        self._sock = connect_tcp(self.host, self.port, self.timeout, "b-CAP", self.device,
                                 nodelay=True)

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def close(self) -> None:
        s, self._sock = self._sock, None
        close_quietly(s)

    def _next_serial(self) -> int:
        self._serial = self._serial % 0xFFFF + 1  # 1..0xFFFF then wraps to 1
        return self._serial

    def call(self, func_id: int, args: Sequence[Any] = (), what: str | None = None,
             timeout: float | None = None) -> list:
        """Send one request and return the reply's values; typed errors otherwise."""
        what = what or f"b-CAP function {func_id}"
        with self._lock:
            if self._sock is None:
                raise Disconnected(f"{what}: not connected", device=self.device)
            serial = self._next_serial()
            try:
                self._sock.sendall(encode_packet(Packet(serial, func_id, list(args))))
            except OSError as e:
                self.close()
                raise Disconnected(f"{what}: send failed: {e}", device=self.device) from None
            t_end = time.monotonic() + (self.exec_timeout if timeout is None else timeout)
            stale = 0
            try:
                while True:
                    deadline = min(time.monotonic() + self.timeout, t_end)
                    reply = decode_packet(read_packet(self._sock, deadline, self.max_packet))
                    if reply.serial != serial:
                        stale += 1  # a late reply to a call that timed out: skip a few
                        if stale > self.max_stale:
                            raise ProtocolError(f"{what}: {stale} replies with wrong serial")
                        continue
                    if reply.code == S_EXECUTING:
                        if time.monotonic() >= t_end:
                            raise DeviceTimeout(f"{what}: still executing after the deadline")
                        continue
                    break
            except DriverError as e:
                self.close()  # the stream may be out of step: never reuse it
                if e.device is None:
                    e.device = self.device
                if not e.message.startswith(what):
                    e.message = f"{what}: {e.message}"
                    e.args = (e.message,)
                raise
            self.calls += 1
        if reply.code < 0:
            raise hresult_error(reply.code, what, self.device)
        return reply.args

    # --- named functions (bcap_funcid.h) -----------------------------------------------------
    def service_start(self, option: str = "") -> None:
        self.call(ID_SERVICE_START, [option], "Service_Start")

    def service_stop(self) -> None:
        self.call(ID_SERVICE_STOP, [], "Service_Stop")

    def controller_connect(self, name: str, provider: str, machine: str, option: str = "") -> Any:
        return _first(self.call(ID_CONTROLLER_CONNECT, [name, provider, machine, option],
                                "Controller_Connect"), "Controller_Connect")

    def controller_disconnect(self, h: Any) -> None:
        self.call(ID_CONTROLLER_DISCONNECT, [h], "Controller_Disconnect")

    def controller_getrobot(self, h: Any, name: str, option: str = "") -> Any:
        return _first(self.call(ID_CONTROLLER_GETROBOT, [h, name, option],
                                "Controller_GetRobot"), "Controller_GetRobot")

    def robot_execute(self, h: Any, command: str, param: Any = None,
                      timeout: float | None = None) -> Any:
        r = self.call(ID_ROBOT_EXECUTE, [h, command, param], f"Robot_Execute {command}", timeout)
        return r[0] if r else None

    def robot_move(self, h: Any, comp: int, pose: Any, option: str = "",
                   timeout: float | None = None) -> None:
        self.call(ID_ROBOT_MOVE, [h, comp, pose, option], "Robot_Move", timeout)

    def robot_halt(self, h: Any, option: str = "") -> None:
        self.call(ID_ROBOT_HALT, [h, option], "Robot_Halt")

    def robot_release(self, h: Any) -> None:
        self.call(ID_ROBOT_RELEASE, [h], "Robot_Release")


def _first(values: list, what: str) -> Any:
    if not values:
        raise ProtocolError(f"{what}: reply carries no value (a handle was expected)")
    return values[0]

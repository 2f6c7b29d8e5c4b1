"""A Modbus client link shared by the Modbus adapters (vacuum I/O coupler, Robotiq Hand-E).

It wraps pymodbus's synchronous clients (Modbus TCP with MBAP framing; Modbus RTU on a serial
port; or RTU framing over a TCP socket for a serial-device server) and turns everything pymodbus
can raise or return into our typed errors within one deadline per request:

- no reply within `timeout_s`                        -> DeviceTimeout
- bytes came back but no valid frame (bad CRC/MBAP)   -> ProtocolError
- a Modbus exception response (function code | 0x80)  -> DeviceFault (04 device failure, 06 busy,
  0B gateway target failed to respond) or ProtocolError (01/02/03: the adapter asked for
  something the device does not have: wrong address map or function in the config)
- a reply of the wrong length / type                  -> ProtocolError
- connection refused / lost                           -> Disconnected (the next request reconnects)

Why pymodbus and not our own framing: it is the reference Python Modbus stack (client, server,
framers), BSD licensed, and the emulators use its server, so both ends share nothing but the wire.
"""
from __future__ import annotations

import logging
import threading
from typing import Literal, Sequence

from pydantic import Field

from .errors import DeviceFault, DeviceTimeout, Disconnected, ProtocolError
from .interfaces import DeviceOptions

# Modbus exception codes (Modbus Application Protocol v1.1b3, section 7).
EXCEPTION_NAMES = {
    1: "illegal function", 2: "illegal data address", 3: "illegal data value",
    4: "server device failure", 5: "acknowledge", 6: "server device busy",
    8: "memory parity error", 10: "gateway path unavailable",
    11: "gateway target device failed to respond",
}
_CONFIG_EXCEPTIONS = {1, 2, 3}  # our request does not fit the device: configuration problem

# pymodbus logs every timeout and bad frame at ERROR with hex dumps; we raise typed errors for
# those instead, so keep its logger quiet unless someone configured it on purpose.
_pm_log = logging.getLogger("pymodbus")
if _pm_log.level == logging.NOTSET:
    _pm_log.setLevel(logging.CRITICAL)


class ModbusLinkOptions(DeviceOptions):
    """Where the device is and how long to wait for it."""

    transport: Literal["tcp", "rtu_over_tcp", "serial"] = "tcp"
    host: str = "127.0.0.1"
    port: int = Field(502, ge=1, le=65535)
    serial_port: str = "/dev/ttyUSB0"
    baudrate: int = 115200
    parity: Literal["N", "E", "O"] = "N"
    stopbits: int = Field(1, ge=1, le=2)
    device_id: int = Field(1, ge=0, le=247, description="unit id (TCP) / slave address (RTU)")
    timeout_s: float = Field(0.25, gt=0, le=10, description="deadline of one request")
    connect_timeout_s: float = Field(1.0, gt=0, le=30)


class ModbusLink:
    """One thread-safe Modbus connection with typed errors. Reconnects on the next request after
    a lost connection."""

    def __init__(self, opts: ModbusLinkOptions, device: str):
        self.opts = opts
        self.device = device
        self._lock = threading.RLock()
        self._client = None
        self._rx_bytes = 0
        self.requests = 0

    # --- lifecycle ---------------------------------------------------------------------------
    def _make_client(self):
        from pymodbus.client import ModbusSerialClient, ModbusTcpClient
        from pymodbus.framer import FramerType

        o = self.opts
        if o.transport == "serial":
            return ModbusSerialClient(o.serial_port, framer=FramerType.RTU, baudrate=o.baudrate,
                                      parity=o.parity, stopbits=o.stopbits, bytesize=8,
                                      timeout=o.timeout_s, retries=0,
                                      trace_packet=self._trace)
        framer = FramerType.SOCKET if o.transport == "tcp" else FramerType.RTU
        return ModbusTcpClient(o.host, port=o.port, framer=framer, timeout=o.timeout_s,
                               retries=0, reconnect_delay=0.0, trace_packet=self._trace)

    def _trace(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            self._rx_bytes += len(data)
        return data

    def connect(self) -> None:
        with self._lock:
            self.close()
            client = self._make_client()
            # pymodbus uses one `timeout` (comm_params.timeout_connect) for the connect and for
            # every reply: the connect gets its own deadline, then requests get timeout_s
            client.comm_params.timeout_connect = self.opts.connect_timeout_s
            try:
                ok = client.connect()
            except Exception as e:  # pymodbus/serial raise many kinds on a failed open
                raise Disconnected(f"cannot open {self._where()}: {e}", self.device) from e
            finally:
                client.comm_params.timeout_connect = self.opts.timeout_s
            if not ok:
                client.close()
                raise Disconnected(f"cannot connect to {self._where()}", self.device)
            self._client = client

    def close(self) -> None:
        with self._lock:
            if self._client is not None:
                try:
                    self._client.close()
                finally:
                    self._client = None

    def _where(self) -> str:
        o = self.opts
        if o.transport == "serial":
            return f"serial {o.serial_port} (slave {o.device_id})"
        return f"{o.transport} {o.host}:{o.port} (unit {o.device_id})"

    # --- requests ----------------------------------------------------------------------------
    def _call(self, what: str, fn_name: str, *args, expect: int | None = None, **kwargs):
        from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException

        with self._lock:
            if self._client is None or not self._client.connected:
                self.connect()  # reconnect where the link was lost
            client = self._client
            self._rx_bytes = 0
            self.requests += 1
            try:
                rr = getattr(client, fn_name)(*args, device_id=self.opts.device_id, **kwargs)
            except ConnectionException as e:
                self.close()
                raise Disconnected(f"{what}: connection lost to {self._where()}",
                                   self.device) from e
            except ModbusIOException as e:
                # pymodbus closes the socket after repeated silences; force a clean reconnect
                got = self._rx_bytes
                self.close()
                if got:
                    raise ProtocolError(f"{what}: {got} bytes came back but no valid Modbus "
                                        f"frame (bad CRC/header or wrong length)",
                                        self.device) from e
                raise DeviceTimeout(f"{what}: no reply from {self._where()} within "
                                    f"{self.opts.timeout_s * 1e3:.0f} ms", self.device) from e
            except (ModbusException, OSError, ValueError, IndexError, TypeError) as e:
                self.close()
                raise ProtocolError(f"{what}: malformed reply: {e}", self.device) from e
            if rr is None:
                raise ProtocolError(f"{what}: no response object", self.device)
            if rr.isError():
                code = int(getattr(rr, "exception_code", 0) or 0)
                name = EXCEPTION_NAMES.get(code, "unknown exception code")
                cls = ProtocolError if code in _CONFIG_EXCEPTIONS else DeviceFault
                raise cls(f"{what}: device answered Modbus exception {code} ({name})",
                          self.device, code=code)
            return rr

    def read_bits(self, fc: int, address: int, count: int) -> list[bool]:
        fn = {1: "read_coils", 2: "read_discrete_inputs"}[fc]
        rr = self._call(f"FC{fc:02d} read {count} bit(s) at {address}", fn, address,
                        count=count)
        bits = list(getattr(rr, "bits", []) or [])
        if len(bits) < count:
            raise ProtocolError(f"FC{fc:02d} reply carries {len(bits)} bits, expected {count}",
                                self.device)
        return [bool(b) for b in bits[:count]]

    def read_registers(self, fc: int, address: int, count: int) -> list[int]:
        fn = {3: "read_holding_registers", 4: "read_input_registers"}[fc]
        rr = self._call(f"FC{fc:02d} read {count} register(s) at 0x{address:04X}", fn,
                        address, count=count)
        regs = list(getattr(rr, "registers", []) or [])
        if len(regs) != count:
            raise ProtocolError(f"FC{fc:02d} reply carries {len(regs)} registers, expected "
                                f"{count}", self.device)
        return [int(r) & 0xFFFF for r in regs]

    def write_coil(self, address: int, value: bool) -> None:
        self._call(f"FC05 write coil {address}={int(value)}", "write_coil", address, value)

    def write_registers(self, address: int, values: Sequence[int]) -> None:
        self._call(f"FC16 write {len(values)} register(s) at 0x{address:04X}", "write_registers",
                   address, [int(v) & 0xFFFF for v in values])


__all__ = ["ModbusLink", "ModbusLinkOptions", "EXCEPTION_NAMES"]

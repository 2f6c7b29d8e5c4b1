"""Modbus TCP emulator of a WAGO-750-style digital/analog I/O coupler driving a vacuum generator.

Runs pymodbus's own asyncio server (ModbusTcpServer; RTU framing over TCP for serial-device
servers) in a background thread, with our `ModbusModel` behind it instead of pymodbus's data blocks
so that reads and writes act on a device object (the simulated vacuum) and the fault hooks can
delay, silence, corrupt or refuse replies. Also the base of the Hand-E emulator.

Address map (defaults; all configurable, same keys as the adapter's Options):
  coil 0 vacuum on, coil 1 blow-off, discrete input 0 vacuum switch, input register 0 pressure.
Output read-back: FC01 at 0x0200 + n as on WAGO 750 couplers (750-841 manual, the same family as
the 750-352; see shared/reference/protocols.md section 6), and also at n itself.
The coil/register assignment is our design choice, not a vendor fact.

Run standalone:  python -m sim_drivers.emulators.modbus_io_emulator --port 5020
"""
from __future__ import annotations

import argparse
import asyncio
import math
import threading
import time
from typing import Any, Sequence

from .faults import FaultHooks, corrupt_bytes


class ModbusModel:
    """What a Modbus device exposes. Return a list of values, or an int Modbus exception code."""

    def read(self, fc: int, address: int, count: int) -> list[int] | list[bool] | int:
        return 1

    def write(self, fc: int, address: int, values: Sequence[int] | Sequence[bool]) -> int | None:
        return 1


def _context_base():
    from pymodbus.datastore import ModbusServerContext

    return ModbusServerContext


class _ModelContext(_context_base()):  # type: ignore[misc]
    """A pymodbus server context without its (deprecated) data blocks: with `old_simulator` set,
    pymodbus 3.x's server calls our async_getValues/async_setValues for every request. A write
    request reads back what it wrote with the write's own function code (5/15 coils, 6/16/23
    holding registers); models see those as reads of the same table."""

    def __init__(self, model: ModbusModel, faults: FaultHooks, device_ids: Sequence[int] | None,
                 lock: Any = None):
        # deliberately not calling super().__init__: it builds data blocks we do not use
        self.model = model
        self.faults = faults
        self.ids = list(device_ids) if device_ids else None
        self.old_simulator = True
        self.simdevices: list = []
        # held around every access to the backing device: pass the real-time driver's lock when
        # the backend is a simulated device on a world stepped by another thread
        self.lock = lock if lock is not None else threading.Lock()

    def device_ids(self) -> list[int]:
        return self.ids or [0]

    def _check(self, device_id: int) -> None:
        from pymodbus.exceptions import NoSuchIdException

        if self.ids is not None and device_id not in self.ids:
            raise NoSuchIdException(f"no device {device_id}")

    async def _fault(self):
        from pymodbus.constants import ExcCodes

        if self.faults.delay_s > 0:
            await asyncio.sleep(self.faults.delay_s)
        if self.faults.fault_code is not None and self.faults.fault_code < 0x80:
            if not getattr(self.model, "fault_in_data", False):
                return ExcCodes(self.faults.fault_code)
        return None

    async def async_getValues(self, device_id, func_code, address, count=1):
        from pymodbus.constants import ExcCodes

        self._check(device_id)
        exc = await self._fault()
        if exc is not None:
            return exc
        if getattr(self.model, "lock_free_reads", False):  # reads from a state snapshot
            res = self.model.read(func_code, address, count)
        else:
            with self.lock:
                res = self.model.read(func_code, address, count)
        return ExcCodes(res) if isinstance(res, int) else list(res)

    async def async_setValues(self, device_id, func_code, address, values):
        from pymodbus.constants import ExcCodes

        self._check(device_id)
        exc = await self._fault()
        if exc is not None:
            return exc
        with self.lock:
            rc = self.model.write(func_code, address, list(values))
        return ExcCodes(rc) if rc else None


class ModbusEmulator:
    """pymodbus TCP server (MBAP or RTU framing) in a thread, serving a `ModbusModel`.

    `port=0` picks a free port; read `.port` after `start()`.
    """

    def __init__(self, model: ModbusModel, host: str = "127.0.0.1", port: int = 0,
                 framing: str = "socket", device_ids: Sequence[int] | None = None,
                 faults: FaultHooks | None = None, lock: Any = None):
        self.model = model
        self.host, self.port, self.framing = host, port, framing
        self.faults = faults or FaultHooks()
        self.context = _ModelContext(model, self.faults, device_ids, lock)
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self.faults.on_drop(self.drop_connections)

    # pymodbus calls this with every packet it receives (sending=False) and sends (True)
    def _trace_packet(self, sending: bool, data: bytes) -> bytes:
        if not sending:
            return data
        if self.faults.silent:
            return b""
        if self.faults.take_corrupt():
            if self.framing == "socket":
                # Modbus TCP has no checksum: break the MBAP header instead (protocol id and a
                # length field longer than the frame), which a client must reject
                b = bytearray(data)
                if len(b) >= 6:
                    b[2:4] = b"\x12\x34"
                    b[4:6] = (len(b) + 20).to_bytes(2, "big")
                return bytes(b)
            return corrupt_bytes(data)
        return data

    def start(self) -> "ModbusEmulator":
        import socket

        from pymodbus.framer import FramerType
        from pymodbus.server import ModbusTcpServer

        if self.port == 0:
            with socket.socket() as s:
                s.bind((self.host, 0))
                self.port = s.getsockname()[1]
        ready = threading.Event()
        errors: list[BaseException] = []

        def run() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            asyncio.set_event_loop(loop)

            async def main() -> None:
                framer = FramerType.SOCKET if self.framing == "socket" else FramerType.RTU
                self._server = ModbusTcpServer(self.context, framer=framer,
                                               address=(self.host, self.port),
                                               trace_packet=self._trace_packet,
                                               ignore_missing_devices=True)
                await self._server.serve_forever(background=True)
                ready.set()
                await self._server.serving

            try:
                loop.run_until_complete(main())
            except BaseException as e:  # reported to start()
                errors.append(e)
                ready.set()
            finally:
                loop.close()

        self._thread = threading.Thread(target=run, name=f"modbus-emu:{self.port}", daemon=True)
        self._thread.start()
        if not ready.wait(5.0) or errors:
            raise RuntimeError(f"Modbus emulator did not start: {errors}")
        return self

    def drop_connections(self) -> None:
        """Close every client connection (the device side hangs up)."""
        if self._loop is None or self._server is None:
            return

        def drop() -> None:
            for conn in list(self._server.active_connections.values()):
                if conn.transport is not None:
                    conn.transport.abort()

        self._loop.call_soon_threadsafe(drop)

    def stop(self) -> None:
        if self._loop is None or self._server is None:
            return
        fut = asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop)
        try:
            fut.result(3.0)
        except Exception:
            pass
        if self._thread is not None:
            self._thread.join(3.0)
        self._loop = self._server = None

    close = stop

    def __enter__(self) -> "ModbusEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


# --------------------------------------------------------------------------------------------
# Vacuum behind an I/O coupler
# --------------------------------------------------------------------------------------------
class SimpleVacuumBackend:
    """A small stand-in for the simulated vacuum (sim_drivers/devices/vacuum.py) until it lands:
    first-order pressure build-up (time constant `tau_s`) towards `sealed_kpa` when a part seals
    the cup, towards `leak_kpa` when it does not; blow-off vents to ambient. Implements the
    Vacuum interface's `set_vacuum`/`state`."""

    def __init__(self, sealed: bool = True, sealed_kpa: float = 65.0, leak_kpa: float = 8.0,
                 tau_s: float = 0.08, switch_kpa: float = 40.0):
        from drivers.types import VacuumState

        self._VacuumState = VacuumState
        self.sealed, self.sealed_kpa, self.leak_kpa = sealed, sealed_kpa, leak_kpa
        self.tau_s, self.switch_kpa = tau_s, switch_kpa
        self.on = False
        self.blow = False
        self._level = 0.0
        self._t = time.monotonic()

    def _advance(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        target = (self.sealed_kpa if self.sealed else self.leak_kpa) if self.on else 0.0
        tau = self.tau_s / (4.0 if self.blow else 1.0)  # blow-off vents faster than the leak
        self._level = target + (self._level - target) * math.exp(-dt / tau)

    def set_vacuum(self, on: bool) -> None:
        self._advance()
        self.on = bool(on)

    def blow_off(self, on: bool) -> None:
        self._advance()
        self.blow = bool(on)

    def state(self):
        self._advance()
        return self._VacuumState(on=self.on, vacuum_level=self._level,
                                 seal_ok=self._level >= self.switch_kpa)


class VacuumIOModel(ModbusModel):
    """Maps coupler coils/inputs onto a Vacuum device object (`set_vacuum`, `state`, and
    `blow_off` where it has one)."""

    def __init__(self, backend: Any, coil_vacuum: int = 0, coil_blowoff: int = 1,
                 di_vacuum_switch: int = 0, ir_pressure: int = 0, readback_offset: int = 0x0200,
                 raw_zero: int = 0, raw_full_scale: int = 0x7FF8, kpa_full_scale: float = 100.0,
                 n_coils: int = 16, n_inputs: int = 16, state_source: Any = None):
        self.backend = backend
        # the backend's state as of the last world step (realtime.LatestState): reads then need
        # no lock (the coupler answers from its last I/O cycle); None: backend.state()
        self.state_source = state_source
        self.lock_free_reads = state_source is not None
        self.coil_vacuum, self.coil_blowoff = coil_vacuum, coil_blowoff
        self.di_switch, self.ir_pressure = di_vacuum_switch, ir_pressure
        self.readback = readback_offset
        self.raw_zero, self.raw_fs, self.kpa_fs = raw_zero, raw_full_scale, kpa_full_scale
        self.coils = [False] * n_coils
        self.n_inputs = n_inputs

    def _state(self) -> Any:
        return self.state_source() if self.state_source is not None else self.backend.state()

    def _pressure_raw(self, kpa: float) -> int:
        raw = self.raw_zero + (self.raw_fs - self.raw_zero) * kpa / self.kpa_fs
        return int(min(max(round(raw), 0), 0xFFFF))

    def read(self, fc: int, address: int, count: int):
        if fc in (5, 15):  # pymodbus reads back what a write request wrote
            return self.coils[address:address + count]
        if fc == 1:  # output read-back, at 0x0200+n (WAGO) and at n
            base = address - self.readback if address >= self.readback else address
            if base < 0 or base + count > len(self.coils):
                return 2
            return self.coils[base:base + count]
        if fc == 2:
            if address + count > self.n_inputs:
                return 2
            st = self._state()
            return [bool(st.seal_ok) if address + i == self.di_switch else False
                    for i in range(count)]
        if fc in (3, 4):
            if address + count > self.n_inputs:
                return 2
            st = self._state()
            return [self._pressure_raw(st.vacuum_level) if address + i == self.ir_pressure else 0
                    for i in range(count)]
        return 1

    def write(self, fc: int, address: int, values):
        if fc not in (5, 15):
            return 1
        if address + len(values) > len(self.coils):
            return 2
        for i, v in enumerate(values):
            n = address + i
            self.coils[n] = bool(v)
            if n == self.coil_vacuum:
                self.backend.set_vacuum(bool(v))
            elif n == self.coil_blowoff and hasattr(self.backend, "blow_off"):
                self.backend.blow_off(bool(v))
        return None


def vacuum_emulator(backend: Any | None = None, port: int = 0, lock: Any = None,
                    **mapping) -> ModbusEmulator:
    """A vacuum coupler emulator on 127.0.0.1:`port` (call .start()); `lock` is held around
    every access to `backend`."""
    model = VacuumIOModel(backend if backend is not None else SimpleVacuumBackend(), **mapping)
    return ModbusEmulator(model, port=port, lock=lock)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Modbus TCP vacuum I/O coupler emulator")
    ap.add_argument("--port", type=int, default=5020)
    ap.add_argument("--seconds", type=float, default=3600.0)
    args = ap.parse_args(argv)
    emu = vacuum_emulator(port=args.port).start()
    print(f"vacuum coupler emulator on 127.0.0.1:{emu.port}")
    try:
        time.sleep(args.seconds)
    except KeyboardInterrupt:
        pass
    emu.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

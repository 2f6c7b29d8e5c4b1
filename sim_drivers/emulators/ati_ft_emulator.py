"""ATI F/T emulators: a Net F/T box (RDT over UDP + READCALINFO over TCP) and an ATI CAN OEM
board on a python-can bus (the virtual bus, or Linux vcan), backed by a ForceTorque object.

Protocol facts and their sources: see drivers/ati_ft.py and shared/reference/protocols.md s. 3.
The backing object only needs `wrench()` (the raw load, as a sensor without bias sees it): the
simulated wrist sensor (sim_drivers/devices/ft.py) in HIL, `SimpleFTBackend` in tests.

Fault hooks (`faults`): delay_s holds every reply/datagram back, silent stops answering,
corrupt sends truncated datagrams / wrong-DLC frames, fault_code goes into the status word,
drop() forgets the streaming client (UDP) or goes off the bus for `drop_s` (CAN).
"""
from __future__ import annotations

import select
import socket
import struct
import threading
import time
from contextlib import nullcontext
from typing import Any

import numpy as np

from drivers.ati_ft import (CALINFO, CMD_BIAS, CMD_START_BUFFERED, CMD_START_REALTIME, CMD_STOP,
                            FORCE_UNITS, OP_READ_CPU, OP_READ_MATRIX, OP_READ_SERIAL, OP_READ_SG,
                            OP_SET_CALIB, RDT_HEADER, RECORD, REQUEST, TORQUE_UNITS)
from drivers.types import Wrench

from .faults import FaultHooks


class SimpleFTBackend:
    """Stand-in for the simulated wrist sensor: a settable load plus white noise (ATI Gamma-like
    resolution: 1/40 N, 1/2000 N-m as noise std)."""

    def __init__(self, load=(0, 0, 0, 0, 0, 0), noise=(0.025, 0.025, 0.025, 5e-4, 5e-4, 5e-4),
                 seed: int = 0):
        self.load = np.asarray(load, dtype=float)
        self.noise = np.asarray(noise, dtype=float)
        self.rng = np.random.default_rng(seed)
        self.lock = threading.Lock()

    def wrench(self) -> Wrench:
        with self.lock:
            a = self.load + self.rng.normal(0.0, 1.0, 6) * self.noise
        return Wrench.from_array(a, time.monotonic())


# ---------------------------------------------------------------------------------------------
class NetFTEmulator:
    """RDT server on UDP `port` (0: free port) and READCALINFO on TCP `calinfo_port`."""

    def __init__(self, backend: Any | None = None, host: str = "127.0.0.1", port: int = 0,
                 calinfo_port: int = 0, rate_hz: float = 1000.0, cpf: int = 1_000_000,
                 cpt: int = 1_000_000, force_unit: int = 2, torque_unit: int = 3,
                 records_per_datagram: int = 4, faults: FaultHooks | None = None,
                 lock: Any = None):
        self.backend = backend if backend is not None else SimpleFTBackend()
        self.lock = lock if lock is not None else nullcontext()
        self.rate_hz, self.cpf, self.cpt = rate_hz, cpf, cpt
        self.units = (force_unit, torque_unit)
        self.records_per_datagram = records_per_datagram
        self.faults = faults or FaultHooks()
        self.faults.on_drop(self._drop)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.udp.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self.udp.bind((host, port))
        self.port = self.udp.getsockname()[1]
        self.tcp = socket.socket()
        self.tcp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.tcp.bind((host, calinfo_port))
        self.tcp.listen(2)
        self.calinfo_port = self.tcp.getsockname()[1]
        self.client: tuple | None = None
        self.mode = CMD_STOP
        self.remaining = 0
        self.bias = np.zeros(6, dtype=np.int64)
        self.rdt_seq = 0
        self.sent = 0
        self._t0 = time.monotonic()
        self._due0 = 0
        self._pending: list[tuple[float, bytes]] = []  # (send time, datagram): delay fault
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.requests_seen = 0
        self.bad_requests = 0

    def start(self) -> "NetFTEmulator":
        for fn in (self._udp_loop, self._tcp_loop):
            t = threading.Thread(target=fn, daemon=True, name=f"netft-emu:{fn.__name__}")
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self.udp.close()
        self.tcp.close()

    close = stop

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def _drop(self) -> None:
        self.client, self.mode = None, CMD_STOP

    def counts(self) -> np.ndarray:
        """Raw counts in the box's configured units (cpf counts per force unit)."""
        with self.lock:
            a = self.backend.wrench().as_array()
        fu, tu = FORCE_UNITS[self.units[0]], TORQUE_UNITS[self.units[1]]
        raw = np.concatenate([a[:3] / fu * self.cpf, a[3:] / tu * self.cpt])
        return np.clip(np.rint(raw), -2**31, 2**31 - 1).astype(np.int64)

    # --- UDP -----------------------------------------------------------------------------------
    def _handle_request(self, data: bytes, addr: tuple) -> None:
        self.requests_seen += 1
        if len(data) != REQUEST.size:
            self.bad_requests += 1
            return  # the real box ignores what it does not understand
        header, cmd, count = REQUEST.unpack(data)
        if header != RDT_HEADER:
            self.bad_requests += 1
            return
        if cmd in (CMD_START_REALTIME, CMD_START_BUFFERED):
            self.client, self.mode, self.remaining = addr, cmd, count
            self.rdt_seq = 0
            self._t0, self._due0 = time.monotonic(), 0
        elif cmd == CMD_STOP:
            self.mode = CMD_STOP
        elif cmd == CMD_BIAS:
            self.bias = self.counts()
        else:
            self.bad_requests += 1

    def _record(self) -> bytes | None:
        try:
            c = self.counts() - self.bias
        except Exception:  # the backing sensor has no sample (e.g. sim dropout): send nothing
            return None
        self.rdt_seq += 1
        ft_seq = int((time.monotonic() - self._t0) * 7000) & 0xFFFFFFFF  # internal 7 kHz count
        status = self.faults.fault_code if self.faults.fault_code is not None else 0
        return RECORD.pack(self.rdt_seq & 0xFFFFFFFF, ft_seq, status & 0xFFFFFFFF,
                           *[int(np.clip(v, -2**31, 2**31 - 1)) for v in c])

    def _emit(self, datagram: bytes) -> None:
        if self.faults.silent:
            return
        if self.faults.take_corrupt():
            datagram = datagram[:-7]  # truncated: not a whole number of 36-byte records
        if self.faults.delay_s > 0:
            self._pending.append((time.monotonic() + self.faults.delay_s, datagram))
        else:
            self._send(datagram)

    def _send(self, datagram: bytes) -> None:
        if self.client is None:
            return
        try:
            self.udp.sendto(datagram, self.client)
            self.sent += 1
        except OSError:
            pass

    def _udp_loop(self) -> None:
        period = 1.0 / self.rate_hz
        while not self._stop.is_set():
            now = time.monotonic()
            streaming = self.client is not None and self.mode != CMD_STOP
            if streaming:
                due = int((now - self._t0) / period) + 1 - self._due0
                per = 1 if self.mode == CMD_START_REALTIME else self.records_per_datagram
                while due >= per:
                    recs = [self._record() for _ in range(per)]
                    if all(r is not None for r in recs):
                        self._emit(b"".join(recs))
                    self._due0 += per
                    due -= per
                    if self.remaining:
                        self.remaining -= per
                        if self.remaining <= 0:
                            self.mode = CMD_STOP
                            break
            if self._pending:
                ready = [d for t, d in self._pending if t <= now]
                self._pending = [(t, d) for t, d in self._pending if t > now]
                for d in ready:
                    self._send(d)
            nxt = self._t0 + (self._due0 + 1) * period if streaming else now + 0.01
            wait = max(0.0, min(nxt - time.monotonic(), 0.01))
            r, _, _ = select.select([self.udp], [], [], wait)
            if r:
                try:
                    data, addr = self.udp.recvfrom(2048)
                except OSError:
                    continue
                self._handle_request(data, addr)

    # --- TCP READCALINFO -----------------------------------------------------------------------
    def _tcp_loop(self) -> None:
        self.tcp.settimeout(0.05)
        while not self._stop.is_set():
            try:
                conn, _ = self.tcp.accept()
            except OSError:
                continue
            with conn:
                conn.settimeout(0.5)
                try:
                    req = conn.recv(20)
                except OSError:
                    continue
                if self.faults.silent or len(req) != 20 or req[0] != 1:
                    continue
                if self.faults.delay_s:
                    time.sleep(self.faults.delay_s)
                reply = CALINFO.pack(RDT_HEADER, self.units[0], self.units[1], self.cpf,
                                     self.cpt, 1, 1, 1, 1, 1, 1)
                if self.faults.take_corrupt():
                    reply = reply[:9]
                try:
                    conn.sendall(reply)
                except OSError:
                    pass


# ---------------------------------------------------------------------------------------------
def default_calibration(seed: int = 7, force_range_n: float = 600.0,
                        torque_range_nm: float = 20.0, cpf: int = 1_000_000,
                        cpt: int = 1_000_000) -> np.ndarray:
    """A well-conditioned 6x6 calibration matrix (float32) such that +/-32767 gauge counts span
    about the given ranges, with the cross-coupling of a real sensor's gauges."""
    rng = np.random.default_rng(seed)
    mix = np.eye(6) + 0.15 * rng.normal(size=(6, 6))
    scale = np.array([force_range_n * cpf] * 3 + [torque_range_nm * cpt] * 3) / 32767.0
    return (scale[:, None] * mix).astype(np.float32)


class AtiCanEmulator:
    """ATI CAN OEM board on a python-can bus (`interface="virtual"` in tests)."""

    def __init__(self, backend: Any | None = None, channel: str = "ati-emu",
                 interface: str = "virtual", base_id: int = 0x20, cpf: int = 1_000_000,
                 cpt: int = 1_000_000, matrix: np.ndarray | None = None,
                 serial: str = "FT-EMU01", drop_s: float = 0.3, faults: FaultHooks | None = None,
                 lock: Any = None):
        import can

        self.lock = lock if lock is not None else nullcontext()
        self.backend = backend if backend is not None else SimpleFTBackend()
        self.base, self.cpf, self.cpt, self.serial = base_id, cpf, cpt, serial
        self.matrix = (matrix if matrix is not None else default_calibration(cpf=cpf, cpt=cpt)
                       ).astype(np.float32)
        self._inv = np.linalg.inv(self.matrix.astype(np.float64))
        self.bus = can.Bus(interface=interface, channel=channel)
        self.faults = faults or FaultHooks()
        self.drop_s = drop_s
        self._off_until = 0.0
        self.faults.on_drop(lambda: setattr(self, "_off_until", time.monotonic() + self.drop_s))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.calibration_index = 0
        self.requests = 0

    def start(self) -> "AtiCanEmulator":
        self._thread = threading.Thread(target=self._loop, daemon=True, name="atican-emu")
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        self.bus.shutdown()

    close = stop

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def gauges(self) -> tuple[np.ndarray, bool]:
        with self.lock:
            a = self.backend.wrench().as_array()
        counts = np.concatenate([a[:3] * self.cpf, a[3:] * self.cpt])
        sg = self._inv @ counts
        saturated = bool(np.any(np.abs(sg) > 32767))
        return np.clip(np.rint(sg), -32768, 32767).astype(int), saturated

    def _send(self, opcode: int, data: bytes) -> None:
        import can

        if self.faults.take_corrupt():
            data = data[:-1] if len(data) > 1 else data + b"\x00"  # wrong DLC
        self.bus.send(can.Message(arbitration_id=(self.base << 4) | opcode, data=data,
                                  is_extended_id=False))

    def _reply(self, opcode: int, data: bytes) -> None:
        if opcode == OP_READ_SG:
            try:
                sg, sat = self.gauges()
            except Exception:  # the backing sensor has no sample: the board does not answer
                return
            status = self.faults.fault_code if self.faults.fault_code is not None else 0
            status |= 0x0001 if sat else 0  # emulator choice: bit 0 = gauge saturated
            self._send(0, struct.pack(">Hhhh", status & 0xFFFF, sg[0], sg[2], sg[4]))
            self._send(1, struct.pack(">hhh", sg[1], sg[3], sg[5]))
        elif opcode == OP_READ_MATRIX and len(data) >= 1 and data[0] < 6:
            row = self.matrix[data[0]]
            for k in range(3):
                self._send(OP_READ_MATRIX, struct.pack(">ff", row[2 * k], row[2 * k + 1]))
        elif opcode == OP_READ_CPU:
            self._send(OP_READ_CPU, struct.pack(">ii", self.cpf, self.cpt))
        elif opcode == OP_READ_SERIAL:
            self._send(OP_READ_SERIAL, self.serial.encode("ascii")[:8].ljust(8, b"\x00"))
        elif opcode == OP_SET_CALIB and len(data) >= 1:
            self.calibration_index = data[0]

    def _loop(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None or msg.is_extended_id or (msg.arbitration_id >> 4) != self.base:
                continue
            opcode = msg.arbitration_id & 0xF
            if opcode in (0, 1) and msg.dlc:  # a reply frame of another board, not a request
                continue
            self.requests += 1
            if self.faults.silent or time.monotonic() < self._off_until:
                continue
            if self.faults.delay_s:
                time.sleep(self.faults.delay_s)
            self._reply(opcode, bytes(msg.data))

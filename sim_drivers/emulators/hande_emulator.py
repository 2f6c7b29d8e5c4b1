"""Robotiq Hand-E emulator: Modbus RTU framing (over a TCP socket, as through a serial-device
server), slave 9, the Hand-E register map, backed by a Gripper device object.

Register map and codes from the Hand-E manual as collected in shared/reference/protocols.md
section 4 ([HANDE33], [HANDE44], [HANDE49]; bit positions from pyRobotiqGripper):
  0x03E8 hi: rACT b0, rGTO b3, rATR b4, rARD b5   0x03E9 lo: rPR   0x03EA hi: rSP, lo: rFR
  0x07D0 hi: gACT b0, gGTO b3, gSTA b4-5, gOBJ b6-7
  0x07D1 hi: gFLT lo nibble, kFLT hi nibble; lo: gPR echo   0x07D2 hi: gPO, lo: gCU
Status is served on both FC04 (input registers) and FC03 (holding registers), since manual
revisions disagree on which one reads it. FC16 writes and FC23 read/write are accepted.

Timing that the manual does not give (activation time, speed/force ranges) is configurable here
and in the adapter; defaults are our assumptions, marked UNVERIFIED in docs/drivers_devices.md.
The fault hook `fault_code` sets gFLT (e.g. 8 over-temperature, 14 overcurrent).
"""
from __future__ import annotations

import time
from typing import Any

from drivers.job import Job
from drivers.types import GripperState

from .faults import FaultHooks
from .modbus_io_emulator import ModbusEmulator, ModbusModel

OUT_BASE, IN_BASE = 0x03E8, 0x07D0


class SimpleGripperBackend:
    """Stand-in for the simulated gripper (sim_drivers/devices/gripper.py) until it lands: fingers
    move at the commanded speed; closing on an object of width `object_width` stops there with
    object_detected. Implements Gripper's `move_to`/`state` (time from the monotonic clock)."""

    stroke = 0.050

    def __init__(self, object_width: float | None = None, width: float = 0.050):
        self.object_width = object_width
        self._w0, self._target, self._speed, self._t0 = width, width, 0.05, time.monotonic()
        self._force = 0.0
        self._job: Job | None = None

    def _width(self) -> tuple[float, bool, bool]:
        dt = time.monotonic() - self._t0
        d = self._target - self._w0
        step = min(abs(d), self._speed * dt)
        w = self._w0 + (step if d >= 0 else -step)
        blocked = (self.object_width is not None and d < 0 and w <= self.object_width <= self._w0)
        if blocked:
            w = self.object_width
        moving = not blocked and step < abs(d) - 1e-12
        return w, blocked, moving

    def move_to(self, width: float, speed: float = 0.05, force: float = 60.0) -> Job:
        w, _, _ = self._width()
        self._w0, self._target, self._t0 = w, float(width), time.monotonic()
        self._speed, self._force = max(float(speed), 1e-4), float(force)
        job = Job(f"move fingers to {width * 1e3:.1f} mm", on_cancel=self.stop)
        self._job = job
        return job

    def stop(self) -> None:
        w, _, _ = self._width()
        self._w0 = self._target = w
        self._t0 = time.monotonic()

    def state(self) -> GripperState:
        w, blocked, moving = self._width()
        if self._job is not None and not moving:
            self._job.succeed(None)
        return GripperState(width=w, object_detected=blocked, moving=moving)


class HandEModel(ModbusModel):
    """The Hand-E's registers over a Gripper object (our `SimpleGripperBackend` or a sim gripper)."""

    fault_in_data = True  # fault_code goes into gFLT, not a Modbus exception

    def __init__(self, backend: Any, faults: FaultHooks, open_mm: float = 50.0,
                 closed_mm: float = 0.0, speed_range_mps: tuple[float, float] = (0.02, 0.15),
                 force_range_n: tuple[float, float] = (20.0, 130.0),
                 activation_s: float = 0.3, out_base: int = OUT_BASE, in_base: int = IN_BASE):
        self.backend, self.faults = backend, faults
        self.out_base, self.in_base = out_base, in_base
        self.open_mm, self.closed_mm = open_mm, closed_mm
        self.speed_range, self.force_range = speed_range_mps, force_range_n
        self.activation_s = activation_s
        self.out = [0, 0, 0]
        self._act_since: float | None = None
        self._closing = False
        self._minor_fault = 0
        self._job: Job | None = None

    # position count <-> width (linear, 0 = open)
    def width_of(self, count: int) -> float:
        mm = self.open_mm + (self.closed_mm - self.open_mm) * count / 255.0
        return mm / 1e3

    def count_of(self, width: float) -> int:
        c = (width * 1e3 - self.open_mm) / (self.closed_mm - self.open_mm) * 255.0
        return int(min(max(round(c), 0), 255))

    def _gsta(self) -> int:
        if self._act_since is None:
            return 0
        return 3 if time.monotonic() - self._act_since >= self.activation_s else 1

    def _status_regs(self) -> list[int]:
        act = self.out[0] >> 8
        ract, rgto = act & 1, (act >> 3) & 1
        gsta = self._gsta()
        st = self.backend.state()
        job = self._job
        # the device's own job says whether the motion is over (a sim gripper reports
        # moving=False during its command latency, before the fingers start)
        running = job is not None and not job.done
        if job is not None and job.done and job.error is not None \
                and getattr(job.error, "kind", "") == "device_fault":
            self._minor_fault = 12  # emulator's choice: the backing device failed -> internal
        if gsta != 3 or not rgto:
            gobj = 3 if gsta == 3 else 0
        elif running or (job is None and st.moving):
            gobj = 0
        elif st.object_detected:
            gobj = 2 if self._closing else 1
        else:
            gobj = 3
        if st.fault:
            self._minor_fault = 12
        gflt = self.faults.fault_code if self.faults.fault_code is not None else self._minor_fault
        status = (ract & 1) | (rgto << 3) | (gsta << 4) | (gobj << 6)
        gpr = self.out[1] & 0xFF
        gpo = self.count_of(st.width)
        # current: about 10 mA per count; grip current grows with the force request
        force = self.out[2] & 0xFF
        gcu = int(force * 0.25) if st.object_detected else (8 if st.moving else 0)
        return [status << 8, ((gflt & 0xFF) << 8) | gpr, (gpo << 8) | (gcu & 0xFF)]

    def read(self, fc: int, address: int, count: int):
        ib, ob = self.in_base, self.out_base
        if fc in (3, 4, 23) and ib <= address and address + count <= ib + 3:
            regs = self._status_regs()
            return regs[address - ib:address - ib + count]
        if fc in (3, 6, 16, 23) and ob <= address and address + count <= ob + 3:
            return self.out[address - ob:address - ob + count]
        return 2  # illegal data address

    def write(self, fc: int, address: int, values):
        if fc not in (6, 16, 23):
            return 1
        ob = self.out_base
        if not (ob <= address and address + len(values) <= ob + 3):
            return 2
        before = list(self.out)
        for i, v in enumerate(values):
            self.out[address - ob + i] = int(v) & 0xFFFF
        self._apply(before)
        return None

    def _apply(self, before: list[int]) -> None:
        act0, act = before[0] >> 8, self.out[0] >> 8
        ract0, ract = act0 & 1, act & 1
        rgto0, rgto = (act0 >> 3) & 1, (act >> 3) & 1
        if ract and not ract0:  # rising edge on rACT: (re)activate, clears faults
            self._act_since = time.monotonic()
            self._minor_fault = 0
            if self.faults.fault_code is not None and self.faults.fault_code >= 10:
                self.faults.fault_code = None  # faults >= 10 need a rising edge on rACT
        elif not ract:
            self._act_since = None
            self._minor_fault = 0
            self._stop()
            return
        if rgto and self._gsta() != 3:
            self._minor_fault = 5 if ract else 7  # action delayed / activation bit not set
            return
        if self.faults.fault_code is not None:
            return  # a faulted gripper does not move
        if rgto and (not rgto0 or self.out[1:] != before[1:]):
            width = self.width_of(self.out[1] & 0xFF)
            speed = self._scale(self.out[2] >> 8, self.speed_range)
            force = self._scale(self.out[2] & 0xFF, self.force_range)
            self._closing = width < self.backend.state().width
            self._job = self.backend.move_to(width, speed, force)
        elif rgto0 and not rgto:
            self._stop()

    def _stop(self) -> None:
        if self._job is not None and not self._job.done:
            self._job.cancel()
        self._job = None

    @staticmethod
    def _scale(byte: int, rng: tuple[float, float]) -> float:
        return rng[0] + (rng[1] - rng[0]) * byte / 255.0


def hande_emulator(backend: Any | None = None, port: int = 0, framing: str = "rtu",
                   slave: int = 9, lock: Any = None, **model_kw) -> ModbusEmulator:
    """A Hand-E emulator (call .start()); `framing` "rtu" (RTU over TCP) or "socket" (MBAP);
    `lock` is held around every access to `backend` (a sim gripper on a stepped world)."""
    faults = FaultHooks()
    model = HandEModel(backend if backend is not None else SimpleGripperBackend(), faults,
                       **model_kw)
    return ModbusEmulator(model, port=port, framing=framing, device_ids=[slave], faults=faults,
                          lock=lock)

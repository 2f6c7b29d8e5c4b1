"""Robotiq Hand-E gripper over Modbus RTU (adapter "robotiq.hande").

Sources (shared/reference/protocols.md section 4): Hand-E instruction manual pages 33 (register
map), 44 (RS-485 115200 8N1, slave 9, FC04/FC16/FC23, outputs from 0x03E8, inputs from 0x07D0,
at most 200 Hz), 49 (gOBJ codes), 50/52/66 (example frames), 72 (130 N maximum force); bit
positions and fault names as in pyRobotiqGripper (`gripper.py`, `constants.py`, MIT).

What could not be verified, and is therefore an option:
- the status read function code: FC04 in one manual revision, FC03 in another (`status_function`);
- the register bases (`output_register`, `input_register`): 0x03E8 / 0x07D0 on the RTU link;
  the 2F-200's Modbus TCP manual starts at 0x0000, so a TCP gateway may differ;
- the 0-255 position to mm calibration (`open_mm` at count 0, `closed_mm` at count 255; calibrate
  per unit as pyRobotiqGripper's calibrate_mm / ur_rtde's setPositionRange_mm do). The 50 mm
  stroke is UNVERIFIED;
- the speed and force that the bytes 0 and 255 stand for (`speed_range_mps`, `force_range_n`;
  only the 130 N maximum is from the manual).

Transport: a USB-RS485 serial port (`transport: serial`), or RTU framing over TCP through a
serial-device server (`transport: rtu_over_tcp`), which is also how the emulator is reached.
"""
from __future__ import annotations

import time

from pydantic import Field

from .errors import DeviceFault, DeviceTimeout, DriverError, InvalidCommand
from .interfaces import Gripper
from .job import Job
from .modbus_link import ModbusLink, ModbusLinkOptions
from .types import GripperState

OUT_BASE, IN_BASE = 0x03E8, 0x07D0
RACT, RGTO = 0x01, 0x08

GFLT_NAMES = {
    0: None, 5: "action delayed: activation must complete first",
    7: "activation bit not set", 8: "over-temperature (>= 85 C): wait for cool-down",
    9: "no communication for at least 1 s", 10: "under minimum operating voltage",
    11: "automatic release in progress", 12: "internal processor fault",
    13: "activation fault: check that no object blocks the fingers", 14: "overcurrent",
    15: "automatic release completed",
}
GSTA_NAMES = {0: "reset", 1: "activating", 2: "unused", 3: "active"}


class HandEOptions(ModbusLinkOptions):
    transport: str = Field("serial", pattern="^(serial|rtu_over_tcp|tcp)$")
    device_id: int = Field(9, ge=1, le=247)
    baudrate: int = 115200
    status_function: int = Field(4, ge=3, le=4, description="FC04 or FC03 for the status read")
    output_register: int = Field(OUT_BASE, ge=0, le=0xFFFF,
                                 description="first request register (0x03E8 on RTU)")
    input_register: int = Field(IN_BASE, ge=0, le=0xFFFF,
                                description="first status register (0x07D0 on RTU)")
    open_mm: float = Field(50.0, description="finger width at position count 0")
    closed_mm: float = Field(0.0, description="finger width at position count 255")
    speed_range_mps: tuple[float, float] = (0.02, 0.15)
    force_range_n: tuple[float, float] = (20.0, 130.0)
    activation_timeout_s: float = Field(6.0, gt=0, le=30)
    move_timeout_s: float = Field(5.0, gt=0, le=60)
    min_command_period_s: float = Field(0.005, ge=0, description="manual: at most 200 Hz")
    activate_on_connect: bool = True


class HandEStatus:
    """Decoded input registers 0x07D0..0x07D2."""

    def __init__(self, regs: list[int]):
        g = regs[0] >> 8
        self.gACT, self.gGTO = g & 1, (g >> 3) & 1
        self.gSTA, self.gOBJ = (g >> 4) & 3, (g >> 6) & 3
        self.gFLT, self.kFLT = (regs[1] >> 8) & 0x0F, (regs[1] >> 12) & 0x0F
        self.gPR = regs[1] & 0xFF
        self.gPO, self.gCU = regs[2] >> 8, regs[2] & 0xFF

    def fault_text(self) -> str | None:
        if self.gFLT == 0:
            return None
        return GFLT_NAMES.get(self.gFLT, f"unknown fault code {self.gFLT}")


class RobotiqHandE(Gripper):
    Options = HandEOptions

    def __init__(self, name: str, options: HandEOptions | None = None, resources=None):
        super().__init__(name)
        self.opts = options or HandEOptions()
        self.link = ModbusLink(self.opts, name)
        self.clock = getattr(resources, "clock", None)
        self.stroke = abs(self.opts.open_mm - self.opts.closed_mm) / 1e3
        self._last_cmd = 0.0
        self._job: Job | None = None

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic()

    # --- scaling -----------------------------------------------------------------------------
    def count_of(self, width: float) -> int:
        o = self.opts
        c = (width * 1e3 - o.open_mm) / (o.closed_mm - o.open_mm) * 255.0
        return int(min(max(round(c), 0), 255))

    def width_of(self, count: int) -> float:
        o = self.opts
        return (o.open_mm + (o.closed_mm - o.open_mm) * count / 255.0) / 1e3

    @staticmethod
    def _byte(value: float, rng: tuple[float, float]) -> int:
        lo, hi = rng
        return int(min(max(round((value - lo) / (hi - lo) * 255.0), 0), 255))

    # --- registers ---------------------------------------------------------------------------
    def read_status(self) -> HandEStatus:
        return HandEStatus(self.link.read_registers(self.opts.status_function,
                                                    self.opts.input_register, 3))

    def _write_request(self, action: int, position: int = 0, speed: int = 0,
                       force: int = 0) -> None:
        wait = self.opts.min_command_period_s - (time.monotonic() - self._last_cmd)
        if wait > 0:  # the Hand-E takes at most 200 commands per second
            time.sleep(wait)
        self.link.write_registers(self.opts.output_register, [(action & 0xFF) << 8, position & 0xFF,
                                             ((speed & 0xFF) << 8) | (force & 0xFF)])
        self._last_cmd = time.monotonic()

    def _raise_fault(self, st: HandEStatus) -> None:
        if st.gFLT:
            raise DeviceFault(f"Hand-E fault: {st.fault_text()}", self.name, code=st.gFLT)

    # --- lifecycle ---------------------------------------------------------------------------
    def connect(self) -> None:
        self.link.connect()
        st = self.read_status()
        if self.opts.activate_on_connect and st.gSTA != 3:
            self.activate()
        self.connected = True

    def activate(self) -> None:
        """Reset then activate (rising edge on rACT, which also clears faults >= 10); waits for
        gSTA = 3 within activation_timeout_s."""
        self._write_request(0)
        self._write_request(RACT)
        deadline = time.monotonic() + self.opts.activation_timeout_s
        while True:
            st = self.read_status()
            if st.gSTA == 3:
                return
            if st.gFLT >= 10:
                self._raise_fault(st)
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"Hand-E not active after {self.opts.activation_timeout_s} s "
                                    f"(status {GSTA_NAMES[st.gSTA]})", self.name)
            time.sleep(0.02)

    def close(self) -> None:
        """Device lifecycle: stop any finger motion and release the link (fingers close with
        `close_fingers()` / `move_to(0.0, ...)`)."""
        if self._job is not None and not self._job.done:
            try:
                self._job.cancel()
            except DriverError:
                pass
        self.link.close()
        self.connected = False

    # --- Gripper -----------------------------------------------------------------------------
    def state(self) -> GripperState:
        st = self.read_status()
        return GripperState(width=self.width_of(st.gPO), object_detected=st.gOBJ in (1, 2),
                            moving=bool(st.gGTO and st.gOBJ == 0), fault=st.fault_text(),
                            stamp=self._now())

    def move_to(self, width: float, speed: float = 0.05, force: float = 60.0) -> Job:
        o = self.opts
        if not (-1e-6 <= width <= self.stroke + 1e-6):
            raise InvalidCommand(f"width {width * 1e3:.1f} mm outside 0..{self.stroke * 1e3:.0f}"
                                 " mm", self.name)
        if not (0 < speed) or not (0 <= force <= o.force_range_n[1]):
            raise InvalidCommand(f"speed {speed} m/s / force {force} N not allowed (force max "
                                 f"{o.force_range_n[1]} N)", self.name)
        if self._job is not None and not self._job.done:
            self._job.cancel()
        pos = self.count_of(width)
        sp, fr = self._byte(speed, o.speed_range_mps), self._byte(force, o.force_range_n)
        # rGTO must see a rising edge only when the request changes; clear it first so that a
        # repeated identical request starts a new motion
        self._write_request(RACT)
        self._write_request(RACT | RGTO, pos, sp, fr)
        job = _HandEMoveJob(self, pos, width)
        self._job = job
        return job

    def stop(self) -> None:
        """Clear rGTO (the gripper stops) and wait until it reports standing still."""
        self._write_request(RACT)
        deadline = time.monotonic() + 1.0
        while self.read_status().gGTO:
            if time.monotonic() > deadline:
                raise DeviceTimeout("Hand-E did not confirm stop (gGTO still set)", self.name)
            time.sleep(0.01)


class _HandEMoveJob(Job):
    def __init__(self, dev: RobotiqHandE, pos: int, width: float):
        super().__init__(f"Hand-E to {width * 1e3:.1f} mm", on_cancel=dev.stop, device=dev.name)
        self.dev, self.pos = dev, pos
        self.deadline = time.monotonic() + dev.opts.move_timeout_s

    def update(self) -> None:
        st = self.dev.read_status()
        self.dev._raise_fault(st)
        # gPR echoes the request once the gripper took it; before that gOBJ is the old motion's
        if st.gPR == self.pos and st.gGTO and st.gOBJ != 0:
            self.succeed(GripperState(width=self.dev.width_of(st.gPO),
                                      object_detected=st.gOBJ in (1, 2), moving=False,
                                      stamp=self.dev._now()))
        elif time.monotonic() > self.deadline:
            raise DeviceTimeout(f"{self.description}: not done after "
                                f"{self.dev.opts.move_timeout_s} s", self.dev.name)

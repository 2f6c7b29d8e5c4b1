"""Vacuum (suction) through a Modbus TCP digital/analog I/O coupler (adapter "modbus.vacuum").

The vacuum generator's valve and blow-off valve hang on two digital outputs, the vacuum switch on
a digital input and a vacuum sensor (e.g. 4-20 mA, -1..0 bar) on an analog input of a
WAGO-750-style fieldbus coupler. Sources (see shared/reference/protocols.md section 6):
- WAGO 750-841 manual (same family as 750-352), Modbus TCP on port 502: FC02 reads physical inputs
  from 0x0000, FC05/FC15 write outputs from 0x0000, FC01 reads outputs back from 0x0200.
- Analog inputs by FC03/FC04 from 0x0000 on the 750-352: UNVERIFIED, so the register and its
  scaling (raw zero, raw full scale, kPa at full scale) are options. The default full scale 0x7FF8
  is the 15-bit process value of WAGO 4-20 mA modules (UNVERIFIED for every module: check yours).
- Which coil/input does what is wiring, not a vendor fact: all addresses are options.

Behaviour: `set_vacuum(True)` switches the vacuum coil on (blow-off off); `set_vacuum(False)`
switches it off and pulses the blow-off coil for `blowoff_pulse_s` (cleared by a timer thread, so
the call returns at once). `state()` reads the switch input and the pressure register (two round
trips). Every request has `timeout_s`; faults come back as typed errors (see drivers.modbus_link).
"""
from __future__ import annotations

import threading
import time

from pydantic import Field

from .errors import DriverError
from .interfaces import Vacuum
from .modbus_link import ModbusLink, ModbusLinkOptions
from .types import VacuumState


class ModbusVacuumOptions(ModbusLinkOptions):
    port: int = Field(502, ge=1, le=65535)
    coil_vacuum: int = Field(0, ge=0, le=0xFFFF)
    coil_blowoff: int | None = Field(1, ge=0, le=0xFFFF, description="None: no blow-off valve")
    di_vacuum_switch: int | None = Field(0, ge=0, le=0xFFFF, description="None: no switch")
    pressure_register: int | None = Field(0, ge=0, le=0xFFFF, description="None: no sensor")
    pressure_function: int = Field(4, ge=3, le=4, description="FC03 holding or FC04 input")
    pressure_raw_zero: int = Field(0, ge=0, le=0xFFFF, description="raw value at 0 kPa")
    pressure_raw_full_scale: int = Field(0x7FF8, ge=1, le=0xFFFF)
    pressure_kpa_full_scale: float = Field(100.0, gt=0, description="kPa below ambient at FS")
    seal_threshold_kpa: float = Field(40.0, ge=0,
                                      description="seal_ok from the level when there is no switch")
    blowoff_pulse_s: float = Field(0.15, ge=0, le=5.0)


class ModbusVacuum(Vacuum):
    Options = ModbusVacuumOptions

    def __init__(self, name: str, options: ModbusVacuumOptions | None = None, resources=None):
        super().__init__(name)
        self.opts = options or ModbusVacuumOptions()
        self.link = ModbusLink(self.opts, name)
        self.clock = getattr(resources, "clock", None)
        self._on = False
        self._blow_timer: threading.Timer | None = None

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic()

    # --- lifecycle ---------------------------------------------------------------------------
    def connect(self) -> None:
        self.link.connect()
        self.state()  # the coupler answers and the map fits (else a typed error now)
        self.connected = True

    def close(self) -> None:
        self._cancel_blow_timer()
        if self.link._client is not None:
            try:  # leave the valves closed: vacuum off, blow-off off
                self.link.write_coil(self.opts.coil_vacuum, False)
                if self.opts.coil_blowoff is not None:
                    self.link.write_coil(self.opts.coil_blowoff, False)
            except DriverError:
                pass
        self.link.close()
        self.connected = False

    # --- Vacuum ------------------------------------------------------------------------------
    def _cancel_blow_timer(self) -> None:
        if self._blow_timer is not None:
            self._blow_timer.cancel()
            self._blow_timer = None

    def _end_blowoff(self) -> None:
        try:
            self.link.write_coil(self.opts.coil_blowoff, False)
        except DriverError:
            pass  # the next command or close() writes it again

    def set_vacuum(self, on: bool) -> None:
        o = self.opts
        self._cancel_blow_timer()
        if on:
            if o.coil_blowoff is not None:
                self.link.write_coil(o.coil_blowoff, False)
            self.link.write_coil(o.coil_vacuum, True)
        else:
            self.link.write_coil(o.coil_vacuum, False)
            if o.coil_blowoff is not None and o.blowoff_pulse_s > 0:
                self.link.write_coil(o.coil_blowoff, True)
                self._blow_timer = threading.Timer(o.blowoff_pulse_s, self._end_blowoff)
                self._blow_timer.daemon = True
                self._blow_timer.start()
        self._on = bool(on)

    def pressure_kpa(self) -> float:
        o = self.opts
        if o.pressure_register is None:
            return float("nan")
        raw = self.link.read_registers(o.pressure_function, o.pressure_register, 1)[0]
        span = o.pressure_raw_full_scale - o.pressure_raw_zero
        return (raw - o.pressure_raw_zero) / span * o.pressure_kpa_full_scale

    def state(self) -> VacuumState:
        o = self.opts
        level = self.pressure_kpa()
        if o.di_vacuum_switch is not None:
            seal = self.link.read_bits(2, o.di_vacuum_switch, 1)[0]
        else:
            seal = bool(level >= o.seal_threshold_kpa)
        return VacuumState(on=self._on, vacuum_level=0.0 if level != level else float(level),
                           seal_ok=bool(seal), stamp=self._now())

    def outputs_readback(self) -> tuple[bool, bool]:
        """(vacuum coil, blow-off coil) as the coupler reports them (FC01 at 0x0200 + n)."""
        o = self.opts
        vac = self.link.read_bits(1, 0x0200 + o.coil_vacuum, 1)[0]
        blow = (self.link.read_bits(1, 0x0200 + o.coil_blowoff, 1)[0]
                if o.coil_blowoff is not None else False)
        return vac, blow

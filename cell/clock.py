"""One Clock abstraction for the executive and the drivers.

- `WallClock`: real time; `wait_tick()` sleeps to the next tick boundary (hardware, HIL).
- `SimClock`: lock-step simulated time; `wait_tick()` advances every registered stepper (the pybullet
  world) by exactly one tick period and returns at once, so runs are deterministic for a seed and
  faster than real time. `realtime=True` additionally paces it against the wall clock.
"""
from __future__ import annotations

import time
from typing import Callable


class Clock:
    simulated: bool = False

    def now(self) -> float:
        """Seconds since the run started, in this clock's time base."""
        raise NotImplementedError

    def wait_tick(self, period: float) -> None:
        """Block until one tick period has passed on this clock."""
        raise NotImplementedError

    def add_stepper(self, stepper: Callable[[float], None]) -> None:
        """Register a function called with dt each time simulated time advances (sim only)."""
        raise TypeError(f"{type(self).__name__} does not drive simulated devices")

    def wall(self) -> float:
        return time.time()


class WallClock(Clock):
    simulated = False

    def __init__(self) -> None:
        self._t0 = time.monotonic()
        self._next = self._t0

    def now(self) -> float:
        return time.monotonic() - self._t0

    def wait_tick(self, period: float) -> None:
        self._next += period
        delay = self._next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:  # overrun: do not try to catch up with a burst of ticks
            self._next = time.monotonic()


class SimClock(Clock):
    simulated = True

    def __init__(self, realtime: bool = False) -> None:
        self._t = 0.0
        self._steppers: list[Callable[[float], None]] = []
        self.realtime = realtime
        self._wall0 = time.monotonic()

    def now(self) -> float:
        return self._t

    def add_stepper(self, stepper: Callable[[float], None]) -> None:
        self._steppers.append(stepper)

    def advance(self, dt: float) -> None:
        for stepper in self._steppers:
            stepper(dt)
        self._t += dt

    def wait_tick(self, period: float) -> None:
        self.advance(period)
        if self.realtime:
            delay = self._wall0 + self._t - time.monotonic()
            if delay > 0:
                time.sleep(delay)

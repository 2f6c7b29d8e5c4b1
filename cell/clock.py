"""One Clock abstraction for the executive and the drivers.

- `WallClock`: real time; `wait_tick()` sleeps to the next tick boundary (hardware, HIL).
- `FollowerClock`: real time that follows another time base once one is attached (HIL: the
  device side's world, `clock: world`), wall time until then.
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


class FollowerClock(Clock):
    """Real-time clock whose time base can follow another one (cell config `clock: world`).

    In a hardware-in-the-loop cell the "plant" is a simulated world stepped in real time by the
    device side (sim_drivers/emulators/device_side.py); when its physics costs more than real
    time (contact-rich phases) it runs slower, and a tree on wall time then times out on things
    the world had no time to do (a 0.6 s seal timeout that got 0.35 s of physics). As ROS nodes
    follow the simulator's /clock with `use_sim_time`, this clock follows a source attached by
    the device side (`follow(fn)`, fn returning seconds): `now()` is the source's time and
    `wait_tick()` waits until the source has advanced one tick period. Until a source is attached
    (and after `follow(None)`) it is wall time, continuous across the switches. On hardware the
    plant is reality and this is wall time. `simulated` stays False: the devices are not stepped
    by it, and the tree keeps ticking while it waits (planning, perception).

    A source that stops (a world that stalled or closed) must not hang the tick loop: after
    `stall_s` of wall time without the source advancing, `wait_tick` returns anyway."""

    simulated = False

    def __init__(self, stall_s: float = 1.0, poll_s: float = 0.0005) -> None:
        self._t0 = time.monotonic()
        self._source: Callable[[], float] | None = None
        self._base = 0.0      # now() when the current time base was attached
        self._origin = self._t0  # the time base's reading then
        self._next = 0.0
        self.stall_s = stall_s
        self.poll_s = poll_s
        self.stalls = 0

    def _read(self) -> float:
        return self._source() if self._source is not None else time.monotonic()

    def now(self) -> float:
        return self._base + self._read() - self._origin

    def follow(self, source: Callable[[], float] | None) -> None:
        """Follow `source` from now on (None: wall time again); now() does not jump."""
        t = self.now()
        self._source = source
        self._base, self._origin = t, self._read()

    @property
    def following(self) -> bool:
        return self._source is not None

    def wait_tick(self, period: float) -> None:
        self._next += period
        now = self.now()
        if now >= self._next:
            if now - self._next > period:  # overrun: no burst of ticks to catch up
                self._next = now
            return
        if self._source is None:
            time.sleep(self._next - now)
            return
        last, t_last = now, time.monotonic()
        while True:
            # a source runs at most at real time: what is left of the tick is a lower bound
            time.sleep(max(self._next - now, self.poll_s))
            now = self.now()
            if now >= self._next:
                return
            if now > last:
                last, t_last = now, time.monotonic()
            elif time.monotonic() - t_last > self.stall_s:
                self.stalls += 1
                self._next = now
                return

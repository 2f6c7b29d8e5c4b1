"""Driver of time for hardware-in-the-loop runs.

With real adapters over TCP the executive runs on a `WallClock`; the simulated world behind the
protocol emulators must then advance in real time on its own. `RealTimeDriver` owns a `SimClock`
and steps it at `rate_hz` from a thread with an absolute schedule (period errors do not accumulate;
after an overrun longer than `max_catch_up` periods it drops the missed steps instead of bursting,
and counts them in `overruns`). Every access to the simulated devices from an emulator thread goes
through `driver.lock`, which is held while the world steps, so pybullet is never entered twice.

`sim_side_resources(resources)` gives the backing sim devices a `CellResources` whose clock is this
`SimClock` but whose shared objects (the one pybullet world) are the cell's, so every emulator in a
HIL cell is backed by the same world advancing in real time.
"""
from __future__ import annotations

import sys
import threading
import time
from typing import Any, Callable

from cell.clock import SimClock
from drivers.registry import CellResources

SHARED_KEY = "emulators.realtime_driver"


class WorldLock:
    """The world's lock, reentrant, that lets waiting emulator threads in between two steps.

    A plain RLock is not fair: when the world runs behind real time the stepper releases it and
    takes it again at once, and an emulator thread waiting for it (a Modbus read, a b-CAP call)
    got it only every few hundred ms -- the adapters' replies then came late by as much (measured
    in the HIL segment: 0.4-0.5 s per Modbus read during Pick). Threads other than the stepper
    announce themselves; the stepper, before its next step, yields until they have been served
    (at most `max_yield_s`, so a thread that holds the lock for long cannot stop the world)."""

    def __init__(self, max_yield_s: float = 0.002):
        self._lock = threading.RLock()
        self._count = threading.Lock()
        self._waiting = 0
        self.max_yield_s = max_yield_s

    def __enter__(self) -> "WorldLock":
        with self._count:
            self._waiting += 1
        try:
            self._lock.acquire()
        finally:
            with self._count:
                self._waiting -= 1
        return self

    def __exit__(self, *exc) -> None:
        self._lock.release()

    def acquire_for_step(self) -> None:
        """The stepper's acquire: waiting threads go first (bounded)."""
        if self._waiting:
            deadline = time.monotonic() + self.max_yield_s
            while self._waiting and time.monotonic() < deadline:
                time.sleep(0.0001)
        self._lock.acquire()

    def release(self) -> None:
        self._lock.release()


class RealTimeDriver:
    def __init__(self, rate_hz: float = 500.0, clock: SimClock | None = None,
                 max_catch_up: int = 5, shared: Any = None):
        self.period = 1.0 / float(rate_hz)
        # shared-memory block (device_side.py) written after each step: sim time, steps,
        # overruns, the monotonic start; None in one process
        self.shared = shared
        # sleep at least this long after each step, even behind real time: a real-time
        # (SCHED_FIFO) stepper that cannot keep up must not take the whole core
        self.min_sleep_s = 0.0
        self.clock = clock or SimClock()
        self.lock = WorldLock()
        self.max_catch_up = max_catch_up
        self.steps = 0
        self.overruns = 0
        # where the stepper's time goes: in the physics (advance), waiting for the world lock
        self.step_s = 0.0
        self.lock_wait_s = 0.0
        self.max_step_s = 0.0
        self.max_lock_wait_s = 0.0
        self.late_wakeups = 0     # woke more than 2 periods after the sleep's end
        self.max_late_wakeup_s = 0.0
        self.error: str | None = None
        self._t_start = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._after_step: list[Callable[[], None]] = []
        self.after_step_errors = 0

    def after_step(self, fn: Callable[[], None]) -> None:
        """Call `fn` after every step, in the stepper thread, with the world lock held (e.g.
        `LatestState`'s snapshot). An error in `fn` is counted, not raised."""
        self._after_step.append(fn)

    def add_stepper(self, stepper: Callable[[float], None]) -> None:
        self.clock.add_stepper(stepper)

    def start(self) -> "RealTimeDriver":
        if self._thread is None:
            self._stop.clear()
            self._t_start = time.monotonic() - self.clock.now()
            self._publish()
            self._thread = threading.Thread(target=self._run, name="realtime-driver",
                                            daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            nxt += self.period
            t0 = time.monotonic()
            self.lock.acquire_for_step()
            try:
                if self._stop.is_set():
                    return
                t1 = time.monotonic()
                try:
                    self.clock.advance(self.period)
                except Exception as e:  # noqa: BLE001 -- a closed world: stop stepping, say why
                    self.error = f"{type(e).__name__}: {e}"
                    return
                for fn in self._after_step:
                    try:
                        fn()
                    except Exception:  # noqa: BLE001 -- a snapshot must not stop the world
                        self.after_step_errors += 1
                dt = time.monotonic() - t1
                self.lock_wait_s += t1 - t0
                self.max_lock_wait_s = max(self.max_lock_wait_s, t1 - t0)
                self.step_s += dt
                self.max_step_s = max(self.max_step_s, dt)
                self.steps += 1
            finally:
                self.lock.release()
            if self.shared is not None:
                self._publish()
            delay = nxt - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
                late = time.monotonic() - nxt
                if late > 2 * self.period:
                    self.late_wakeups += 1
                    self.max_late_wakeup_s = max(self.max_late_wakeup_s, late)
            else:
                if -delay > self.max_catch_up * self.period:
                    self.overruns += 1
                    nxt = time.monotonic()  # drop the missed steps: simulated time lags, no burst
                if self.min_sleep_s > 0:
                    self._stop.wait(self.min_sleep_s)

    def _publish(self) -> None:
        if self.shared is not None:
            sh = self.shared
            sh[0], sh[1], sh[2], sh[3] = (self.clock.now(), float(self.steps),
                                          float(self.overruns), self._t_start)

    def reset_stats(self) -> None:
        """Start the step figures afresh (after the cell is built: creating the world holds the
        lock for seconds)."""
        self.step_s = self.lock_wait_s = self.max_step_s = self.max_lock_wait_s = 0.0
        self.max_late_wakeup_s = 0.0
        self.late_wakeups = 0
        self._stats_from = (self.steps, self.overruns, time.monotonic(), self.clock.now())

    def stats(self) -> dict:
        """Steps, overruns, the mean and longest physics step, the time spent waiting for the
        world lock, the real-time factor."""
        steps0, overruns0, wall0, sim0 = getattr(self, "_stats_from", (0, 0, self._t_start, 0.0))
        n = max(self.steps - steps0, 1)
        wall = time.monotonic() - wall0
        return {"steps": self.steps - steps0, "overruns": self.overruns - overruns0,
                "step_mean_ms": 1e3 * self.step_s / n, "step_max_ms": 1e3 * self.max_step_s,
                "lock_wait_mean_ms": 1e3 * self.lock_wait_s / n,
                "lock_wait_max_ms": 1e3 * self.max_lock_wait_s,
                "late_wakeups": self.late_wakeups,
                "late_wakeup_max_ms": 1e3 * self.max_late_wakeup_s,
                "realtime_factor": (self.clock.now() - sim0) / wall if wall > 0 else 0.0}

    def realtime_factor(self) -> float:
        """Simulated seconds per wall second since start (1.0 = keeping up)."""
        wall = time.monotonic() - self._t_start
        return self.clock.now() / wall if wall > 0 else 0.0

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def now(self) -> float:
        return self.clock.now()


class LatestState:
    """`device.state()` as of the end of the last world step, taken by the stepper (under the
    world lock) and read by emulator threads without the lock: a controller or an I/O coupler
    answers status reads from its last cycle, it does not stop its servo loop for them. Without
    it a status read waited for the step in progress -- 5-9 ms per step while the pile is in
    contact during a pick, so each b-CAP CurJnt or Modbus read of the executive's tick took
    5-6 ms (measured in the HIL segment)."""

    def __init__(self, device: Any, driver: RealTimeDriver):
        self.device = device
        with driver.lock:
            self.value = device.state()
        driver.after_step(self._take)

    def _take(self) -> None:
        self.value = self.device.state()

    def __call__(self) -> Any:
        return self.value


class SimSideResources(CellResources):
    """`CellResources` for devices behind emulators: own clock, the parent's shared objects."""

    def __init__(self, parent: CellResources, clock: SimClock):
        super().__init__(clock, parent.config, parent.seed)
        self._shared = parent._shared      # one world for the whole cell
        self._closers = parent._closers    # closed with the cell
        self.parent = parent


# A HIL process runs the executive (planning, perception: CPU-bound, minutes of GIL per hour),
# the world stepper, every emulator and every adapter's stream thread in one interpreter. With
# CPython's default 5 ms switch interval, a stream thread that needs the GIL a few times per
# 8 ms cycle waits up to 5 ms each time behind a busy thread: the Denso set-point stream ran dry
# while Localize computed. 0.5 ms (as bench/drivers_arm.py's emulator process uses) hands the
# GIL over ten times as often, at the cost of more switches for the CPU-bound threads.
HIL_SWITCH_INTERVAL_S = 0.0005


def realtime_driver(resources: CellResources, rate_hz: float = 500.0) -> RealTimeDriver:
    """The cell's one real-time driver (created and started on first use, closed with the cell).
    Creating it also lowers the interpreter's GIL switch interval to HIL_SWITCH_INTERVAL_S."""
    def make() -> RealTimeDriver:
        if sys.getswitchinterval() > HIL_SWITCH_INTERVAL_S:
            sys.setswitchinterval(HIL_SWITCH_INTERVAL_S)
        return RealTimeDriver(rate_hz).start()
    return resources.shared(SHARED_KEY, make)


def sim_side_resources(resources: CellResources, rate_hz: float = 500.0) -> SimSideResources:
    drv = realtime_driver(resources, rate_hz)
    return SimSideResources(resources, drv.clock)

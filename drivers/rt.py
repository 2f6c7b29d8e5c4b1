"""Real-time scheduling for the threads of a fixed-rate stream (RTDE reader, controller emulators).

On a Linux PC a 500 Hz stream thread is woken by the scheduler when its socket or its deadline is
ready; on a loaded machine the fair scheduler lets it wait behind every runnable task, which is
what the RTDE jitter was (the emulator's own send times showed the same 5-8 ms tail as the
client, at load 12 on 2 cores). Robot-side software raises such threads to a real-time policy:
SDU's ur_rtde has `rt_priority` for its receive thread (SCHED_FIFO), a UR controller runs on a
real-time kernel. `set_thread_rt_priority(p)` puts the CALLING thread in SCHED_FIFO at priority p
(Linux: sched_setscheduler with pid 0 acts on the calling thread). It needs CAP_SYS_NICE (or
root); without it the thread stays as it was and the reason is returned, never raised.

Kept opt-in (adapter option / emulator argument): a SCHED_FIFO thread that spins would take a
core from everyone else on a shared machine (Linux caps real-time tasks at 95 % of the CPU by
default, sched_rt_runtime_us).

A real-time thread of a Python process still needs the GIL: with CPython's default 5 ms switch
interval a stream thread woken on time waits up to 5 ms behind a busy thread of its process (the
executive computing a plan). So a successful switch to SCHED_FIFO also lowers the interpreter's
switch interval to RT_SWITCH_INTERVAL_S (0.5 ms, as the HIL device side and the bench emulator
processes use), process-wide, never raising it.
"""
from __future__ import annotations

import os
import collections
import sys
import threading

RT_SWITCH_INTERVAL_S = 0.0005


def _fast_gil_handover() -> None:
    if sys.getswitchinterval() > RT_SWITCH_INTERVAL_S:
        sys.setswitchinterval(RT_SWITCH_INTERVAL_S)


def set_thread_rt_priority(priority: int | None) -> str | None:
    """SCHED_FIFO at `priority` (1-99) for the calling thread. None: nothing to do. Returns None
    on success, else why it did not happen."""
    if not priority:
        return None
    if not hasattr(os, "sched_setscheduler"):
        return "no sched_setscheduler on this platform"
    try:
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(max(int(priority), lo), hi)))
    except (OSError, PermissionError) as e:
        return f"SCHED_FIFO refused: {e}"
    _fast_gil_handover()
    return None


def set_other_thread_rt_priority(thread: "threading.Thread", priority: int | None) -> str | None:
    """SCHED_FIFO at `priority` for another (started) thread of this process, by its native id
    (Linux: sched_setscheduler with a thread id acts on that thread). For threads an adapter
    starts itself (a stream job's worker) that the caller wants in real time. None on success,
    else why not (never raised)."""
    if not priority:
        return None
    tid = getattr(thread, "native_id", None)
    if tid is None or not thread.is_alive():
        return "thread not running"
    if not hasattr(os, "sched_setscheduler"):
        return "no sched_setscheduler on this platform"
    try:
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(min(max(int(priority), lo), hi)))
    except (OSError, PermissionError) as e:
        return f"SCHED_FIFO refused: {e}"
    _fast_gil_handover()
    return None


class FairRLock:
    """A reentrant lock handed to the threads waiting for it in the order they came.

    `threading.RLock` is not fair: a thread that releases it and asks again at once (a stream
    that sends one request after the other on a shared link) usually gets it back before a woken
    waiter runs, and with the stream thread in SCHED_FIFO the waiter (the executive's tick
    reading the arm's state over the same b-CAP link) waited for the whole stream: 0.3-0.8 s in
    the HIL segment. Here a release hands the lock to the oldest waiter directly."""

    def __init__(self) -> None:
        self._mutex = threading.Lock()
        self._owner: int | None = None
        self._count = 0
        self._waiters: collections.deque = collections.deque()

    def acquire(self, blocking: bool = True, timeout: float = -1) -> bool:
        me = threading.get_ident()
        with self._mutex:
            if self._owner == me:
                self._count += 1
                return True
            if self._owner is None and not self._waiters:
                self._owner, self._count = me, 1
                return True
            if not blocking:
                return False
            gate = threading.Lock()
            gate.acquire()
            entry = (me, gate)
            self._waiters.append(entry)
        if gate.acquire(timeout=timeout if timeout is not None and timeout >= 0 else -1):
            return True  # handed over by the releaser: we own it
        with self._mutex:
            if self._owner == me:  # handed over just as we gave up
                return True
            self._waiters.remove(entry)
            return False

    def release(self) -> None:
        with self._mutex:
            if self._owner != threading.get_ident():
                raise RuntimeError("cannot release un-acquired lock")
            self._count -= 1
            if self._count:
                return
            if self._waiters:
                owner, gate = self._waiters.popleft()
                self._owner, self._count = owner, 1
                gate.release()
            else:
                self._owner = None

    def __enter__(self) -> "FairRLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()

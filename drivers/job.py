"""Jobs: device operations that a behaviour starts, polls on each tick and may cancel.

A leaf never blocks a tick. It starts a job in `initialise()`, returns RUNNING while
`job.poll()` is RUNNING, and calls `job.cancel()` from `terminate()` when halted.

Contract every adapter keeps:
- `poll()` never blocks for longer than a short I/O round trip and never raises; a failed job
  reports `JobState.FAILED` and its typed `error`.
- `cancel()` stops the device motion the job started and returns only once the device has
  stopped (or raises a `DriverError` saying why it could not be confirmed). Cancelling a finished
  job is a no-op. Cancelling twice is a no-op.
- `result` is set when the job SUCCEEDED (e.g. a DepthFrame for a capture, a ContactResult for a
  guarded move).
"""
from __future__ import annotations

import threading
from typing import Any, Callable

from .errors import DriverError, JobCancelled
from .types import JobState


class Job:
    """Base job with thread-safe completion; adapters subclass or use it directly."""

    def __init__(self, description: str, on_cancel: Callable[[], None] | None = None,
                 device: str | None = None):
        self.description = description
        self.device = device
        self._state = JobState.RUNNING
        self._result: Any = None
        self._error: DriverError | None = None
        self._on_cancel = on_cancel
        self._lock = threading.Lock()
        self.cancel_count = 0  # how many times cancel() actually stopped something (tests)

    # --- for adapters ----------------------------------------------------------------------
    def succeed(self, result: Any = None) -> None:
        with self._lock:
            if self._state is JobState.RUNNING:
                self._state, self._result = JobState.SUCCEEDED, result

    def fail(self, error: DriverError) -> None:
        with self._lock:
            if self._state is JobState.RUNNING:
                if error.device is None:
                    error.device = self.device
                self._state, self._error = JobState.FAILED, error

    def update(self) -> None:
        """Hook for adapters that advance the job when polled (default: nothing)."""

    # --- for behaviours --------------------------------------------------------------------
    def poll(self) -> JobState:
        if self._state is JobState.RUNNING:
            try:
                self.update()
            except DriverError as e:  # typed failure inside the adapter's own update
                self.fail(e)
        return self._state

    @property
    def state(self) -> JobState:
        return self._state

    @property
    def done(self) -> bool:
        return self._state is not JobState.RUNNING

    @property
    def result(self) -> Any:
        return self._result

    @property
    def error(self) -> DriverError | None:
        return self._error

    def cancel(self) -> None:
        with self._lock:
            if self._state is not JobState.RUNNING:
                return
            self._state = JobState.CANCELLED
            self._error = JobCancelled(f"{self.description} cancelled", device=self.device)
        self.cancel_count += 1
        if self._on_cancel is not None:
            self._on_cancel()

    def __repr__(self) -> str:
        return f"<Job {self.description!r} {self._state.value}>"


class CompletedJob(Job):
    """A job that finished at creation (for instant operations behind the job interface)."""

    def __init__(self, description: str, result: Any = None, device: str | None = None):
        super().__init__(description, device=device)
        self.succeed(result)


class FailedJob(Job):
    def __init__(self, description: str, error: DriverError, device: str | None = None):
        super().__init__(description, device=device)
        self.fail(error)

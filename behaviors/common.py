"""Shared pieces for cell behaviours: coroutine-style leaves and station look-ups.

A `ProcessBehaviour` is written as one generator, which reads top to bottom like the cell's
procedure and still never blocks a tick:

    def process(self):
        yield from self.wait(arm.move_linear(above, 0.5, 1.0))   # RUNNING until the job is done
        if not vacuum.state().seal_ok:
            raise Failed("no seal")                                  # -> FAILURE with that reason
        yield                                                        # wait one tick
        return Status.SUCCESS

`wait(job)` tracks the job (so a halt cancels it) and raises the job's typed error if it fails;
the base class turns a DriverError into FAILURE with the fault journaled.
"""
from __future__ import annotations

from typing import Any, Callable, Generator, Iterator

import numpy as np
from py_trees.common import Status

from cell.behavior import CellBehaviour
from drivers.errors import DriverError, DeviceTimeout
from drivers.job import Job
from drivers.types import JobState, Pose
from perception.localize import Region


class Failed(Exception):
    """Raised inside a process to end the behaviour with FAILURE and this reason."""

    def __init__(self, reason: str, **data: Any):
        super().__init__(reason)
        self.reason = reason
        self.data = data


class ProcessBehaviour(CellBehaviour):
    """A leaf whose work is the generator `process()`; see the module docstring."""

    def process(self) -> Generator[Any, None, Status]:
        raise NotImplementedError
        yield  # pragma: no cover

    def on_start(self) -> None:
        self._proc: Iterator[Any] | None = self.process()
        self._step_started = self.now

    def on_tick(self) -> Status:
        assert self._proc is not None
        try:
            next(self._proc)
        except StopIteration as stop:
            self._proc = None
            return stop.value if stop.value is not None else Status.SUCCESS
        except Failed as f:
            self._proc = None
            if f.data:
                self.emit("failure_detail", reason=f.reason, **f.data)
            return self.fail(f.reason)
        except DriverError:
            self._proc = None
            raise
        return Status.RUNNING

    def on_halt(self) -> None:
        if self._proc is not None:
            self._proc.close()
            self._proc = None

    # --- helpers used inside process() --------------------------------------------------------
    def wait(self, job: Job, watch: Callable[[], None] | None = None) -> Generator[None, None, Any]:
        """Yield until `job` finishes; return its result; raise its error if it failed.
        `watch` runs every tick while waiting and may raise Failed (e.g. a lost seal); it runs
        once more when the job fails, so that its diagnosis wins over the job's own error (the
        safety layer stops the arm on a vacuum loss before the behaviour's next tick: the move
        then ends 'cancelled', while the watch says the part fell off the cup)."""
        self.track(job)
        while job.poll() is JobState.RUNNING:
            if watch is not None:
                watch()
            yield
        if job.state is JobState.SUCCEEDED:
            return job.result
        if watch is not None:
            watch()
        raise job.error or DriverError(f"{job.description} ended {job.state.value}")

    def sleep(self, seconds: float) -> Generator[None, None, None]:
        end = self.now + seconds
        while self.now < end:
            yield

    def wait_until(self, predicate: Callable[[], bool], timeout: float, what: str
                   ) -> Generator[None, None, None]:
        end = self.now + timeout
        while not predicate():
            if self.now >= end:
                raise DeviceTimeout(f"{what} not within {timeout:.2f} s")
            yield


# --- stations (from the cell config's `stations:` section) ------------------------------------

def station(context: Any, name: str) -> dict:
    try:
        return context.stations[name]
    except KeyError:
        raise Failed(f"the cell has no station {name!r} "
                     f"(have: {', '.join(sorted(context.stations)) or 'none'})") from None


def _get(st: Any, key: str, default: Any = None) -> Any:
    if isinstance(st, dict):
        return st.get(key, default)
    return getattr(st, key, default)


def station_pose(context: Any, name: str) -> Pose:
    """A station's reference pose: `position` (m) and optional `rpy_deg`."""
    st = station(context, name)
    pos = _get(st, "position")
    rpy = np.radians(_get(st, "rpy_deg", (0.0, 0.0, 0.0)) or (0.0, 0.0, 0.0))
    return Pose.from_xyz_rpy(*pos, *rpy)


def station_region(context: Any, name: str) -> Region:
    """A station's box: `position` is the centre of its floor, `size` its (x, y, z) extent (m)."""
    st = station(context, name)
    pos = np.asarray(_get(st, "position"), float)
    size = np.asarray(_get(st, "size", (0.1, 0.1, 0.1)), float)
    if len(size) == 2:
        size = np.array([size[0], size[1], 0.05])
    lo = pos - [size[0] / 2, size[1] / 2, 0.0]
    hi = pos + [size[0] / 2, size[1] / 2, size[2]]
    return Region(tuple(lo), tuple(hi))


def tool_down(position: np.ndarray | tuple, yaw: float = 0.0) -> Pose:
    """Tool pose at `position` with the tool axis (+Z) pointing straight down."""
    return Pose.from_xyz_rpy(float(position[0]), float(position[1]), float(position[2]),
                             np.pi, 0.0, yaw)

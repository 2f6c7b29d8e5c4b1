"""Generic leaves every tree can use: timing, logging, blackboard, events, run control.

None of them touches a device; they are the glue between device behaviours (and what the
executive's own tests are written with).
"""
from __future__ import annotations

from typing import Any, Literal, Optional

from cell.behavior import BehaviorParams, CellBehaviour, Port, Status, behavior, param
from cell.nodes import _MISSING, describe_condition, guard_holds

OPS = Literal["==", "!=", "<", "<=", ">", ">=", "in", "not_in", "exists", "missing", "true", "false"]


@behavior("Wait")
class Wait(CellBehaviour):
    """Wait a fixed time on the run's clock (simulated or wall), then succeed."""

    class Params(BehaviorParams):
        seconds: float = param(1.0, unit="s", ge=0.0, le=86400.0, doc="how long to wait")

    def on_start(self) -> None:
        self.until = self.now + self.params.seconds

    def on_tick(self) -> Status:
        return Status.SUCCESS if self.now >= self.until - 1e-9 else Status.RUNNING


@behavior("Log")
class Log(CellBehaviour):
    """Write a message to the journal (event 'log') and the recording, then succeed."""

    class Params(BehaviorParams):
        message: str = param(..., doc="text to log")
        level: Literal["debug", "info", "warning", "error"] = param("info", doc="severity")

    def on_tick(self) -> Status:
        self.emit("log", level=self.params.level, message=self.params.message)
        self.context.recorder.log_text(f"log/{self.name}", self.params.message, level=self.params.level)
        return Status.SUCCESS


@behavior("SetBlackboard")
class SetBlackboard(CellBehaviour):
    """Write a constant value to a blackboard key, then succeed."""

    class Params(BehaviorParams):
        key: str = param(..., min_length=1, doc="blackboard key, e.g. /bin/count")
        value: Any = param(None, doc="value to write (any YAML value)")

    @classmethod
    def static_writes(cls, params: "SetBlackboard.Params") -> list[str]:
        return [params.key]

    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        from py_trees.common import Access
        self.key = self.params.key if self.params.key.startswith("/") else "/" + self.params.key
        self.blackboard.register_key(key=self.key, access=Access.WRITE)

    def on_tick(self) -> Status:
        self.blackboard.set(self.key, self.params.value, overwrite=True)
        return Status.SUCCESS


class _Condition(BehaviorParams):
    key: str = param(..., min_length=1, doc="blackboard key")
    op: OPS = param("==", doc="comparison: == != < <= > >= in not_in exists missing true false")
    value: Any = param(None, doc="value compared against (any YAML value)")


class _KeyReader(CellBehaviour):
    def __init__(self, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        from py_trees.common import Access
        self.key = self.params.key if self.params.key.startswith("/") else "/" + self.params.key
        self.blackboard.register_key(key=self.key, access=Access.READ)

    def holds(self) -> bool:
        try:
            v = self.blackboard.get(self.key)
        except KeyError:
            v = _MISSING
        return guard_holds(v, self.params.op, self.params.value)


@behavior("CheckBlackboard")
class CheckBlackboard(_KeyReader):
    """SUCCESS if the blackboard condition holds, else FAILURE (a condition leaf)."""

    Params = _Condition

    def on_tick(self) -> Status:
        if self.holds():
            return Status.SUCCESS
        return self.fail(f"condition ({describe_condition(self.key, self.params.op, self.params.value)}) "
                         "does not hold")


@behavior("WaitForBlackboard")
class WaitForBlackboard(_KeyReader):
    """RUNNING until the blackboard condition holds (e.g. an operator's 'continue' flag)."""

    class Params(_Condition):
        timeout_s: Optional[float] = param(None, unit="s", gt=0.0, doc="fail after this long (none: wait forever)")

    def on_start(self) -> None:
        self.t0 = self.now

    def on_tick(self) -> Status:
        if self.holds():
            return Status.SUCCESS
        if self.params.timeout_s is not None and self.now - self.t0 >= self.params.timeout_s - 1e-9:
            return self.fail(f"timed out waiting for "
                             f"({describe_condition(self.key, self.params.op, self.params.value)})")
        return Status.RUNNING


@behavior("Succeed")
class Succeed(CellBehaviour):
    """Always SUCCESS."""

    def on_tick(self) -> Status:
        return Status.SUCCESS


@behavior("Fail")
class Fail(CellBehaviour):
    """Always FAILURE, with a reason that reaches the journal."""

    class Params(BehaviorParams):
        reason: str = param("failed on purpose", doc="failure reason for the journal")

    def on_tick(self) -> Status:
        return self.fail(self.params.reason)


@behavior("Counter")
class Counter(CellBehaviour):
    """Add `step` to an integer blackboard key (created at `start`); FAILURE once the count has
    reached `fail_at` (if given), which ends a `repeat: {until_failure: true}` loop."""

    class Params(BehaviorParams):
        step: int = param(1, doc="increment")
        start: int = param(0, doc="value before the first increment")
        fail_at: Optional[int] = param(None, doc="fail (without counting) once the count reaches this")

    ports = {"count": Port.inout(int, "the counter")}

    def on_tick(self) -> Status:
        count = self.read("count", self.params.start)
        if self.params.fail_at is not None and count >= self.params.fail_at:
            return self.fail(f"count reached {count}")
        self.write("count", count + self.params.step)
        return Status.SUCCESS


@behavior("EmitEvent")
class EmitEvent(CellBehaviour):
    """Journal an event of a given kind with data (e.g. part_state), then succeed."""

    class Params(BehaviorParams):
        kind: str = param(..., min_length=1, doc="event kind")
        data: dict = param(default_factory=dict, doc="event data (a YAML mapping)")

    def on_tick(self) -> Status:
        self.emit(self.params.kind, **dict(self.params.data))
        return Status.SUCCESS


@behavior("WaitForEvent")
class WaitForEvent(CellBehaviour):
    """RUNNING until an event of `kind` is emitted after this node started (by another behaviour,
    a runner hook, or an operator console calling RunContext.emit)."""

    class Params(BehaviorParams):
        kind: str = param(..., min_length=1, doc="event kind to wait for")
        timeout_s: Optional[float] = param(None, unit="s", gt=0.0, doc="fail after this long (none: forever)")

    def on_start(self) -> None:
        self.t0 = self.now
        self.seen = self.context.event_counts.get(self.params.kind, 0)

    def on_tick(self) -> Status:
        if self.context.event_counts.get(self.params.kind, 0) > self.seen:
            return Status.SUCCESS
        if self.params.timeout_s is not None and self.now - self.t0 >= self.params.timeout_s - 1e-9:
            return self.fail(f"no {self.params.kind!r} event within {self.params.timeout_s:g} s")
        return Status.RUNNING


@behavior("StopRun")
class StopRun(CellBehaviour):
    """End the run after this tick with exit reason `reason` (default 'done'): the way a tree says
    the shift is over when `cell run` has no --cycles."""

    class Params(BehaviorParams):
        reason: str = param("done", doc="exit reason written to the journal")

    def on_tick(self) -> Status:
        self.context.request_stop(self.params.reason)
        return Status.SUCCESS


# the operator leaves live in their own module; importing it here registers them with the
# built-in palette (no entry point needed)
from . import operator as _operator  # noqa: E402,F401

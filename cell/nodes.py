"""Control nodes we implement ourselves, because py_trees' versions break our halt contract or our
clock (see docs/executive.md, "Why our own nodes"):

- `ClockTimeout`: py_trees' Timeout reads `time.monotonic()` (wall time), so in a lock-step
  simulation it fires at the wrong simulated time, and it ticks the child once more after the
  deadline before stopping it (the child may start its next motion). Ours reads the run's Clock and
  halts the child *without* ticking it once the deadline has passed.
- `ClockDelay`: py_trees 2.x has no delay decorator.
- `Guard`: a condition written as data (key, op, value), checked on entry or every tick; when it
  turns false it halts the RUNNING child (terminate exactly once) and returns FAILURE.
- `RunOnce`: py_trees' OneShot re-ticks on failure with its default policy; ours runs the child once
  per run and then returns the remembered status (or SUCCESS).
- `CellParallel`: py_trees' Parallel has no success threshold, fails on the first failing child even
  under SuccessOnOne, and re-ticks finished children unless `synchronise`. Ours: success when
  `k` children succeeded, failure when success can no longer be reached; finished children are not
  re-ticked; on completion every RUNNING child is halted exactly once.

Sequence/selector (with and without memory), retry, repeat, inverter and the status converters
are py_trees' own: their stop() propagation already halts RUNNING children exactly once.
"""
from __future__ import annotations

import operator
from typing import Any, Iterator

import py_trees
from py_trees.behaviour import Behaviour
from py_trees.common import Access, Status
from py_trees.composites import Composite
from py_trees.decorators import Decorator

RUNNING, SUCCESS, FAILURE, INVALID = Status.RUNNING, Status.SUCCESS, Status.FAILURE, Status.INVALID


class _Reflecting(Decorator):
    """Decorator helper: tick the child and adopt its status."""

    def _tick_child(self) -> Iterator[Behaviour]:
        yield from self.decorated.tick()
        new = self.decorated.status
        if new != RUNNING:
            self.stop(new)
        self.status = new
        yield self

    def update(self) -> Status:  # not used: tick() is overridden
        return self.decorated.status


class ClockTimeout(_Reflecting):
    def __init__(self, name: str, child: Behaviour, seconds: float, clock: Any, context: Any = None):
        super().__init__(name=name, child=child)
        self.seconds = seconds
        self.clock = clock
        self.context = context
        self.deadline = 0.0

    def initialise(self) -> None:
        self.deadline = self.clock.now() + self.seconds
        self.feedback_message = ""

    def tick(self) -> Iterator[Behaviour]:
        if self.status != RUNNING:
            self.initialise()
        elif self.clock.now() >= self.deadline - 1e-9:
            self.feedback_message = f"timed out after {self.seconds:g} s"
            self.stop(FAILURE)  # Decorator.stop halts the RUNNING child (terminate once)
            if self.context is not None:
                self.context.emit("failure", node=getattr(self, "cell_path", self.name), reason=self.feedback_message)
            yield self
            return
        yield from self._tick_child()


class ClockDelay(_Reflecting):
    def __init__(self, name: str, child: Behaviour, seconds: float, clock: Any):
        super().__init__(name=name, child=child)
        self.seconds = seconds
        self.clock = clock
        self.start = 0.0
        self.waiting = False

    def tick(self) -> Iterator[Behaviour]:
        if self.status != RUNNING:
            self.start = self.clock.now()
            self.waiting = True
        if self.waiting:
            if self.clock.now() - self.start < self.seconds - 1e-9:
                self.status = RUNNING
                self.feedback_message = "delaying"
                yield self
                return
            self.waiting = False
        yield from self._tick_child()


class RunOnce(_Reflecting):
    def __init__(self, name: str, child: Behaviour, then: str = "same"):
        super().__init__(name=name, child=child)
        self.then = then
        self.result: Status | None = None

    def tick(self) -> Iterator[Behaviour]:
        if self.result is not None:
            self.status = SUCCESS if self.then == "success" else self.result
            self.feedback_message = "already ran"
            yield self
            return
        yield from self.decorated.tick()
        new = self.decorated.status
        if new in (SUCCESS, FAILURE):
            self.result = new
            self.stop(new)
        self.status = new
        yield self


_MISSING = object()
_STORAGE = py_trees.blackboard.Blackboard.storage  # one dict per process; cleared, never replaced
_OPS = {"==": operator.eq, "!=": operator.ne, "<": operator.lt, "<=": operator.le,
        ">": operator.gt, ">=": operator.ge}


UNARY_OPS = ("exists", "missing", "true", "false")


def describe_condition(key: str, op: str, ref: Any) -> str:
    """'/vac == True', '/part exists', '/flag is true' -- for messages."""
    if op in ("exists", "missing"):
        return f"{key} {op}"
    if op in ("true", "false"):
        return f"{key} is {op}"
    return f"{key} {op} {ref!r}"


def guard_holds(value: Any, op: str, ref: Any) -> bool:
    """Evaluate a data-only condition: blackboard `value` <op> `ref`."""
    if op == "exists":
        return value is not _MISSING
    if op == "missing":
        return value is _MISSING
    if value is _MISSING:
        return False
    if op == "true":
        return bool(value)
    if op == "false":
        return not bool(value)
    try:
        if op == "in":
            return value in ref
        if op == "not_in":
            return value not in ref
        return bool(_OPS[op](value, ref))
    except TypeError:  # e.g. comparing a string with a number: the condition does not hold
        return False


class Guard(_Reflecting):
    def __init__(self, name: str, child: Behaviour, key: str, op: str, value: Any,
                 every_tick: bool, context: Any = None):
        super().__init__(name=name, child=child)
        self.key, self.op, self.ref = key, op, value
        self.every_tick = every_tick
        self.context = context
        self.bb = self.attach_blackboard_client(name=f"{name}.guard")
        self.bb.register_key(key=key, access=Access.READ)

    def holds(self) -> bool:
        # read the storage directly: the client's get() (access checks, remaps) costs more than
        # the rest of this decorator's tick, and the key was registered READ above
        value = _STORAGE.get(self.key, _MISSING)
        return guard_holds(value, self.op, self.ref)

    def tick(self) -> Iterator[Behaviour]:
        entering = self.status != RUNNING
        if (entering or self.every_tick) and not self.holds():
            self.feedback_message = f"guard ({describe_condition(self.key, self.op, self.ref)}) does not hold"
            if not entering and self.context is not None:
                self.context.emit("guard_halt", node=getattr(self, "cell_path", self.name), reason=self.feedback_message)
            self.stop(FAILURE)  # halts a RUNNING child exactly once
            yield self
            return
        yield from self._tick_child()


class CellParallel(Composite):
    def __init__(self, name: str, success: Any = "all", children: list[Behaviour] | None = None):
        super().__init__(name, children)
        self.success = success

    def threshold(self) -> int:
        n = len(self.children)
        if self.success == "all":
            return n
        if self.success == "one":
            return min(1, n)
        return int(self.success)

    def tick(self) -> Iterator[Behaviour]:
        if self.status != RUNNING:
            for child in self.children:
                if child.status != INVALID:
                    child.stop(INVALID)
            self.current_child = None
            self.initialise()
        if not self.children:
            self.stop(SUCCESS)
            yield self
            return
        for child in self.children:
            if child.status in (SUCCESS, FAILURE):
                continue  # finished in this activation: not re-ticked
            yield from child.tick()
        n, k = len(self.children), self.threshold()
        succeeded = sum(1 for c in self.children if c.status == SUCCESS)
        failed = sum(1 for c in self.children if c.status == FAILURE)
        if succeeded >= k:
            new = SUCCESS
        elif failed > n - k:
            new = FAILURE
        else:
            new = RUNNING
        self.current_child = self.children[-1]
        if new != RUNNING:
            self.stop(new)
        self.status = new
        yield self

    def stop(self, new_status: Status = INVALID) -> None:
        for child in self.children:
            if child.status == RUNNING:
                child.stop(INVALID)
        Composite.stop(self, new_status)

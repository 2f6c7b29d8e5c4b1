"""The behaviour contract: how a leaf declares itself and how it runs.

A behaviour is a py_trees Behaviour with a manifest (after BehaviorTree.CPP's ports):

    @behavior("Pick")
    class Pick(CellBehaviour):
        '''Pick the target part with the suction cup.'''
        class Params(BehaviorParams):
            approach_speed: float = param(0.05, unit="m/s", ge=0.001, le=0.25,
                                          doc="speed of the guarded descent")
        ports = {"target": Port.input(PartPose, "pose of the part to pick"),
                 "held": Port.output(str, "id of the part in the cup")}
        devices = {"arm": Arm, "vacuum": Vacuum, "ft": ForceTorque}

        def on_start(self): self.job = self.track(self.device("arm").guarded_move(...))
        def on_tick(self) -> Status: ...
        def on_halt(self): ...   # optional: tracked jobs are cancelled for you

The base class implements py_trees' initialise/update/terminate and keeps the halt contract:
- a `DriverError` raised in on_start/on_tick becomes FAILURE with the error journaled as a fault;
- when the node is halted while RUNNING (terminate with INVALID), `on_halt()` runs exactly once,
  then every tracked job that is still running is cancelled (which stops its device) before
  terminate returns;
- when the node finishes (SUCCESS/FAILURE) tracked jobs still running are cancelled too, so no
  job outlives the node that started it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Callable, ClassVar

import py_trees
from py_trees.common import Access, Status
from pydantic import BaseModel, ConfigDict, Field

from drivers.errors import DriverError
from drivers.job import Job


class BehaviorParams(BaseModel):
    """Base of a behaviour's parameter model. Unknown parameters are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def param(default: Any = ..., *, unit: str | None = None, doc: str = "", **checks: Any) -> Any:
    """A parameter field with a unit and a doc line; `checks` are pydantic's (ge, le, gt, lt...)."""
    extra = {"unit": unit} if unit else {}
    return Field(default, description=doc, json_schema_extra=extra, **checks)


@dataclass(frozen=True)
class Port:
    """A declared blackboard input or output. `key` defaults to the port's name and can be remapped
    per node in YAML (`ports: {target: /bin/best_part}`)."""

    direction: str  # "in" | "out" | "inout"
    type: Any = object
    doc: str = ""
    required: bool = True  # an input that must have been written before the node runs

    @staticmethod
    def input(type_: Any = object, doc: str = "", required: bool = True) -> "Port":
        return Port("in", type_, doc, required)

    @staticmethod
    def output(type_: Any = object, doc: str = "") -> "Port":
        return Port("out", type_, doc, False)

    @staticmethod
    def inout(type_: Any = object, doc: str = "") -> "Port":
        return Port("inout", type_, doc, False)


@dataclass
class BehaviorSpec:
    name: str
    cls: type["CellBehaviour"]
    doc: str
    params: type[BehaviorParams]
    ports: dict[str, Port]
    devices: dict[str, type]
    source: str = "builtin"  # package that registered it


REGISTRY: dict[str, BehaviorSpec] = {}


def behavior(name: str | None = None) -> Callable[[type], type]:
    """Class decorator: register a behaviour under `name` (default: the class name)."""

    def register(cls: type) -> type:
        key = name or cls.__name__
        if key in REGISTRY and REGISTRY[key].cls is not cls:
            raise ValueError(f"behaviour {key!r} registered twice ({REGISTRY[key].cls} and {cls})")
        REGISTRY[key] = BehaviorSpec(
            name=key, cls=cls, doc=(cls.__doc__ or "").strip(), params=cls.Params,
            ports=dict(cls.ports), devices=dict(cls.devices),
            source=cls.__module__.split(".")[0])
        cls.behavior_name = key
        return cls

    return register


class CellBehaviour(py_trees.behaviour.Behaviour):
    """Base of every registered leaf. Subclasses implement on_start / on_tick / on_halt."""

    Params: ClassVar[type[BehaviorParams]] = BehaviorParams
    ports: ClassVar[dict[str, Port]] = {}
    devices: ClassVar[dict[str, type]] = {}
    behavior_name: ClassVar[str] = ""

    def __init__(self, name: str, params: BehaviorParams, context: Any,
                 port_keys: dict[str, str] | None = None,
                 device_names: dict[str, str] | None = None):
        super().__init__(name=name)
        self.params = params
        self.context = context  # cell.context.RunContext
        self.port_keys = {p: (port_keys or {}).get(p, p) for p in self.ports}
        self.device_names = {r: (device_names or {}).get(r, r) for r in self.devices}
        self._jobs: list[Job] = []
        self.failure_reason: str | None = None
        self.halt_count = 0
        self.blackboard = self.attach_blackboard_client(name=name)
        for port, key in self.port_keys.items():
            direction = self.ports[port].direction
            access = Access.READ if direction == "in" else Access.WRITE
            self.blackboard.register_key(key=key, access=access)
            if direction == "inout":
                self.blackboard.register_key(key=key, access=Access.READ)

    # --- helpers for subclasses ---------------------------------------------------------------
    @property
    def node_path(self) -> str:
        """This node's path in the tree (set by the executive's builder), else its name."""
        return getattr(self, "cell_path", None) or self.name

    def device(self, role: str) -> Any:
        return self.context.device(self.device_names[role])

    def read(self, port: str, default: Any = None) -> Any:
        key = self.port_keys[port]
        try:
            return self.blackboard.get(key)
        except KeyError:
            return default

    def write(self, port: str, value: Any) -> None:
        self.blackboard.set(self.port_keys[port], value, overwrite=True)

    def track(self, job: Job) -> Job:
        """Remember a job so the base class cancels it if this node is halted or ends."""
        self._jobs.append(job)
        return job

    def emit(self, kind: str, **data: Any) -> None:
        """Journal an event of this node (e.g. part_state, measurement)."""
        self.context.emit(kind, node=self.node_path, **data)

    def fail(self, reason: str) -> Status:
        """Return FAILURE with a reason that reaches the journal."""
        self.failure_reason = reason
        self.feedback_message = reason
        self.context.emit("failure", node=self.node_path, reason=reason)
        return Status.FAILURE

    @property
    def now(self) -> float:
        return self.context.clock.now()

    # --- to implement -------------------------------------------------------------------------
    def on_start(self) -> None:
        """Called when the node goes from not-RUNNING to ticked: start jobs here."""

    def on_tick(self) -> Status:
        """Called on every tick: poll jobs, return RUNNING/SUCCESS/FAILURE. Never block."""
        return Status.SUCCESS

    def on_halt(self) -> None:
        """Called once when the node is halted while RUNNING (tracked jobs are cancelled after)."""

    # --- py_trees lifecycle (do not override) ---------------------------------------------------
    def initialise(self) -> None:
        self._jobs = []
        self.failure_reason = None
        self._start_error: DriverError | None = None
        try:
            self.on_start()
        except DriverError as e:
            self._start_error = e

    def update(self) -> Status:
        if self._start_error is not None:
            return self._driver_failure(self._start_error)
        try:
            return self.on_tick()
        except DriverError as e:
            return self._driver_failure(e)

    def _driver_failure(self, e: DriverError) -> Status:
        self.context.fault(node=self.node_path, error=e)
        self.failure_reason = str(e)
        self.feedback_message = str(e)
        return Status.FAILURE

    def terminate(self, new_status: Status) -> None:
        halted = new_status == Status.INVALID and self.status == Status.RUNNING
        if halted:
            self.halt_count += 1
            try:
                self.on_halt()
            except DriverError as e:
                self.context.fault(node=self.node_path, error=e)
        for job in self._jobs:
            if not job.done:
                try:
                    job.cancel()
                except DriverError as e:
                    self.context.fault(node=self.node_path, error=e)
        self._jobs = []


def spec_fields(spec: BehaviorSpec) -> list[dict]:
    """Parameters of a behaviour as plain dicts (name, type, default, unit, range, doc)."""
    out = []
    for fname, f in spec.params.model_fields.items():
        extra = f.json_schema_extra or {}
        checks = {}
        for m in f.metadata:
            for attr in ("ge", "gt", "le", "lt", "min_length", "max_length"):
                if getattr(m, attr, None) is not None:
                    checks[attr] = getattr(m, attr)
        out.append({
            "name": fname,
            "type": getattr(f.annotation, "__name__", str(f.annotation)),
            "default": None if f.is_required() else f.default,
            "required": f.is_required(),
            "unit": extra.get("unit") if isinstance(extra, dict) else None,
            "checks": checks,
            "doc": f.description or "",
        })
    return out


__all__ = ["BehaviorParams", "param", "Port", "BehaviorSpec", "REGISTRY", "behavior",
           "CellBehaviour", "Status", "spec_fields", "dataclasses"]

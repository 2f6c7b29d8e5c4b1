"""Fake device, job and behaviours for the executive's tests (no pybullet needed).

FakeMover is a device whose `move(seconds)` job runs on the run's clock; cancelling the job stops
the device (counted), which is what the halt contract promises for real arms.
"""
from __future__ import annotations

from typing import Any

from cell.behavior import BehaviorParams, CellBehaviour, Status, behavior, param
from drivers.errors import DeviceFault
from drivers.interfaces import Device, DeviceOptions
from drivers.job import Job
from drivers.types import JobState


class MoverOptions(DeviceOptions):
    speed: float = 1.0
    fail_connect: bool = False


class FakeMoveJob(Job):
    def __init__(self, device: "FakeMover", seconds: float):
        super().__init__(f"move {seconds:g} s", on_cancel=device.stop, device=device.name)
        self.dev = device
        self.until = device.clock.now() + seconds

    def update(self) -> None:
        if self.dev.faulted:
            self.fail(DeviceFault("drive fault", device=self.dev.name, code=7))
        elif self.dev.clock.now() >= self.until - 1e-9:
            self.dev.moving = False
            self.succeed({"done_at": self.dev.clock.now()})


class FakeMover(Device):
    Options = MoverOptions
    kind = "mover"
    instances: list["FakeMover"] = []

    def __init__(self, name: str, options: MoverOptions, resources: Any):
        super().__init__(name)
        self.options = options
        self.clock = resources.clock
        self.moving = False
        self.stops = 0
        self.closes = 0
        self.faulted = False
        self.jobs: list[FakeMoveJob] = []
        FakeMover.instances.append(self)

    def connect(self) -> None:
        if self.options.fail_connect:
            from drivers.errors import Disconnected
            raise Disconnected("no answer on 10.0.0.9", device=self.name)
        super().connect()

    def move(self, seconds: float) -> FakeMoveJob:
        self.moving = True
        job = FakeMoveJob(self, seconds)
        self.jobs.append(job)
        return job

    stop_fails = False  # set on an instance: stop() cannot confirm standstill

    def stop(self) -> None:
        self.stops += 1
        if self.stop_fails:
            raise DeviceFault("brake did not confirm standstill", device=self.name, code=12)
        self.moving = False

    def close(self) -> None:
        self.closes += 1
        self.moving = False
        super().close()


@behavior("FakeMove")
class FakeMove(CellBehaviour):
    """Move the fake device for `seconds` (a tracked job)."""

    class Params(BehaviorParams):
        seconds: float = param(1.0, unit="s", ge=0.0, doc="duration")

    devices = {"mover": FakeMover}

    def on_start(self) -> None:
        self.job = self.track(self.device("mover").move(self.params.seconds))

    def on_tick(self) -> Status:
        state = self.job.poll()
        if state is JobState.SUCCEEDED:
            return Status.SUCCESS
        if state is JobState.FAILED:
            return self._driver_failure(self.job.error)
        return Status.RUNNING


class _Tracker:
    """Counts lifecycle calls of every TrackedLeaf (the halt contract's 'exactly once')."""

    starts: dict[str, int] = {}
    halts: dict[str, int] = {}


@behavior("Hold")
class Hold(CellBehaviour):
    """RUNNING for `ticks` ticks (forever if 0), counting starts and halts per node name."""

    class Params(BehaviorParams):
        ticks: int = param(0, ge=0, doc="ticks before SUCCESS (0: never)")
        result: str = param("SUCCESS", doc="status after `ticks`")

    def on_start(self) -> None:
        self.n = 0
        _Tracker.starts[self.name] = _Tracker.starts.get(self.name, 0) + 1

    def on_tick(self) -> Status:
        self.n += 1
        if self.params.ticks and self.n >= self.params.ticks:
            return Status[self.params.result]
        return Status.RUNNING

    def on_halt(self) -> None:
        _Tracker.halts[self.name] = _Tracker.halts.get(self.name, 0) + 1


@behavior("Produce")
class Produce(CellBehaviour):
    """Write `value` to port `out`."""

    from cell.behavior import Port as _P
    class Params(BehaviorParams):
        value: int = param(1, doc="value")

    ports = {"out": _P.output(int, "produced")}

    def on_tick(self) -> Status:
        self.write("out", self.params.value)
        return Status.SUCCESS


@behavior("Consume")
class Consume(CellBehaviour):
    """Read required port `inp`; FAILURE if it is missing."""

    from cell.behavior import Port as _P
    ports = {"inp": _P.input(int, "consumed")}

    def on_tick(self) -> Status:
        v = self.read("inp")
        return Status.SUCCESS if v is not None else self.fail("nothing to consume")


def install_adapter(monkeypatch: Any = None) -> None:
    """Make `driver: fake.mover` available (module name as importable from tests/)."""
    import drivers.registry as reg
    target = f"{__name__}:FakeMover"
    if monkeypatch is not None:
        monkeypatch.setitem(reg.ADAPTERS, "fake.mover", target)
    else:
        reg.ADAPTERS["fake.mover"] = target


def reset() -> None:
    FakeMover.instances.clear()
    _Tracker.starts.clear()
    _Tracker.halts.clear()


def tree_file(tmp_path: Any, text: str, name: str = "t.yaml") -> str:
    import textwrap
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return str(p)


class Harness:
    """Build a tree from YAML on a SimClock with fake movers, and tick it by hand."""

    def __init__(self, tmp_path: Any, text: str, movers: tuple[str, ...] = ("mover",), hz: float = 10.0):
        import py_trees
        from cell.builder import build
        from cell.clock import SimClock
        from cell.context import RunContext
        from cell.treeload import load_tree
        from drivers.registry import CellResources

        reset()
        self.clock = SimClock()
        self.period = 1.0 / hz
        res = CellResources(self.clock)
        self.devices = {m: FakeMover(m, MoverOptions(), res) for m in movers}
        self.spec = load_tree(tree_file(tmp_path, text))
        assert not self.spec.problems, self.spec.problems.format()
        self.ctx = RunContext(self.devices, self.clock)
        py_trees.blackboard.Blackboard.clear()
        for k, v in self.spec.blackboard.items():
            py_trees.blackboard.Blackboard.set(k, v)
        self.root = build(self.spec.root, self.ctx)
        self.nodes = {n.cell_path: n for n in self.root.iterate()}

    def tick(self, n: int = 1) -> Status:
        for _ in range(n):
            self.root.tick_once()
            self.clock.advance(self.period)
        return self.root.status

    def node(self, suffix: str) -> Any:
        hits = [n for p, n in self.nodes.items() if p == suffix or p.endswith("/" + suffix)]
        assert len(hits) == 1, (suffix, list(self.nodes))
        return hits[0]

    @property
    def mover(self) -> FakeMover:
        return self.devices["mover"]

    def set(self, key: str, value: Any) -> None:
        import py_trees
        py_trees.blackboard.Blackboard.set(key, value)


@behavior("ProduceText")
class ProduceText(CellBehaviour):
    """Write a string to port `out` (for the port type check)."""

    from cell.behavior import Port as _P
    ports = {"out": _P.output(str, "text")}

    def on_tick(self) -> Status:
        self.write("out", "x")
        return Status.SUCCESS


@behavior("Boom")
class Boom(CellBehaviour):
    """Raise a non-driver exception (a bug) on its first tick."""

    def on_tick(self) -> Status:
        raise RuntimeError("bug in a behaviour")


def tick_until_done(node: Any, limit: int = 200) -> Status:
    """Tick one behaviour on its own until it leaves RUNNING; its final status."""
    for _ in range(limit):
        node.tick_once()
        if node.status != Status.RUNNING:
            return node.status
    raise AssertionError("behaviour did not finish")

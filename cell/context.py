"""RunContext: everything a behaviour may touch during a run, and nothing else.

Behaviours get devices by name (interfaces only), the clock, the cell's stations, a seeded RNG,
named services (algorithm objects such as the segmenter, shared across nodes), and two sinks:
`emit()` for journal events and `recorder` for Rerun logging (a no-op when not recording).
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from drivers.errors import DriverError
from drivers.interfaces import Device


class NullRecorder:
    """Stands in for the Rerun recorder when a run is not recorded."""

    enabled = False

    def __getattr__(self, name: str) -> Callable[..., None]:
        return lambda *args, **kwargs: None


class RunContext:
    def __init__(self, devices: dict[str, Device], clock: Any, stations: dict | None = None,
                 config: Any = None, seed: int = 0,
                 event_sink: Callable[[str, dict], None] | None = None,
                 recorder: Any = None):
        self.devices = devices
        self.clock = clock
        self.stations = stations or {}
        self.config = config
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.services: dict[str, Any] = {}
        self._event_sink = event_sink
        self.recorder = recorder or NullRecorder()
        self.events: list[tuple[str, dict]] = []  # kept when no sink is attached (tests)
        self.event_counts: dict[str, int] = {}   # kind -> how many emitted so far (WaitForEvent)
        self.stop_reason: str | None = None       # set by request_stop(); the runner ends the run

    def device(self, name: str) -> Device:
        try:
            return self.devices[name]
        except KeyError:
            raise DriverError(f"no device named {name!r} in this cell "
                              f"(have: {', '.join(sorted(self.devices)) or 'none'})") from None

    def service(self, name: str, factory: Callable[[], Any]) -> Any:
        """A shared algorithm object, created on first use (e.g. the segmenter)."""
        if name not in self.services:
            self.services[name] = factory()
        return self.services[name]

    def close_services(self) -> list[str]:
        """Close every service that has a close() (the planner's worker thread and its pybullet
        client): a run must not leave threads or physics clients behind in the process."""
        errors = []
        for name, svc in reversed(list(self.services.items())):
            close = getattr(svc, "close", None)
            if callable(close):
                try:
                    close()
                except Exception as e:  # noqa: BLE001 -- the others must still close
                    errors.append(f"{name}: {type(e).__name__}: {e}")
        self.services.clear()
        return errors

    def request_stop(self, reason: str = "done") -> None:
        """Ask the runner to end the run after this tick (behaviour StopRun, operator, hooks)."""
        if self.stop_reason is None:
            self.stop_reason = reason

    def emit(self, kind: str, **data: Any) -> None:
        data.setdefault("t", self.clock.now())
        self.event_counts[kind] = self.event_counts.get(kind, 0) + 1
        if self._event_sink is not None:
            self._event_sink(kind, data)
        else:
            self.events.append((kind, data))

    def fault(self, node: str, error: DriverError) -> None:
        data = error.to_dict()
        data["error_kind"] = data.pop("kind")  # 'kind' is emit()'s own argument (the event kind)
        self.emit("fault", node=node, **data)

"""`sim.io`: named digital inputs and outputs of the simulated cell.

Inputs are driven by the simulator side (`simulate_input(name, value)`, or world.io_inputs);
outputs are written by the cell and land in world.io_outputs (stack lights, blow-off valve...).
The `estop` input is wired to the arm's safety: pressing it latches a protective stop, and the
stop cannot be reset while it stays pressed. Reads see the input `input_filter_s` late (the
input module's debounce filter). Unknown names are InvalidCommand (a typo in a tree is caught).
"""
from __future__ import annotations

from collections import deque
from typing import Any

from pydantic import Field

from drivers.errors import InvalidCommand
from drivers.interfaces import DeviceOptions, DigitalIO

from ..world import SimWorld, world_from_resources


class SimDigitalIO(DigitalIO):
    class Options(DeviceOptions):
        inputs: list[str] = Field(default_factory=lambda: ["estop", "door_closed", "part_present"])
        outputs: list[str] = Field(default_factory=lambda: ["light_green", "light_amber",
                                                            "light_red", "blow_off"])
        initial_inputs: dict[str, bool] = Field(default_factory=lambda: {"door_closed": True})
        input_filter_s: float = Field(0.004, ge=0)

    def __init__(self, name: str, options: "SimDigitalIO.Options", resources: Any):
        super().__init__(name)
        self.options = options
        self.world: SimWorld = world_from_resources(resources)
        w = self.world
        for n in options.inputs:
            w.io_inputs.setdefault(n, bool(options.initial_inputs.get(n, False)))
        for n in options.outputs:
            w.io_outputs.setdefault(n, False)
        self._history: dict[str, deque] = {n: deque([(-1.0, w.io_inputs[n])], maxlen=64)
                                           for n in options.inputs}

    def simulate_input(self, name: str, value: bool) -> None:
        """Simulator side: change an input (operator presses the e-stop, a sensor sees a part)."""
        if name not in self.options.inputs:
            raise InvalidCommand(f"no input named {name!r} (have {self.options.inputs})", device=self.name)
        self.world.io_inputs[name] = bool(value)
        self._history[name].append((self.world.time, bool(value)))
        if name == "estop":
            self.world.faults["estop"] = bool(value)

    def read(self, name: str) -> bool:
        if name in self.options.outputs:
            return bool(self.world.io_outputs[name])
        if name not in self.options.inputs:
            raise InvalidCommand(f"no input or output named {name!r}", device=self.name)
        t = self.world.time - self.options.input_filter_s
        value = self._history[name][0][1]
        for ts, v in self._history[name]:
            if ts <= t + 1e-12:
                value = v
        return value

    def write(self, name: str, value: bool) -> None:
        if name not in self.options.outputs:
            raise InvalidCommand(f"no output named {name!r} (have {self.options.outputs})", device=self.name)
        self.world.io_outputs[name] = bool(value)

"""`sim.vacuum`: the suction system (vacuum generator relay + vacuum switch/sensor) on the arm's cup.

The physics is in `sim_drivers.suction.SuctionCup` (seal check, level dynamics, hold/drop).
This adapter is the interface: `set_vacuum(on)` (takes effect after the relay latency) and
`state()` (noisy level reading in kPa below ambient, and the switch with its own latency).
Which part is held is ground truth and stays in the simulator (`SimVacuum.cup.held`).
"""
from __future__ import annotations

from typing import Any

from drivers.errors import DeviceFault
from drivers.interfaces import DeviceOptions, Vacuum
from drivers.types import VacuumState

from ..suction import SuctionCup
from ..world import SimWorld, world_from_resources
from ..world_config import SuctionTool


def suction_cup(world: SimWorld) -> SuctionCup:
    cup = getattr(world, "_suction_cup", None)
    if cup is None:
        if not isinstance(world.tool_config, SuctionTool):
            raise DeviceFault("the arm's tool in this cell is not a suction cup "
                              f"(world.arm.tool.type = {world.tool_config.type!r})")
        cup = SuctionCup(world, world.tool_config)
        world._suction_cup = cup
    return cup


class SimVacuum(Vacuum):
    class Options(DeviceOptions):
        pass

    def __init__(self, name: str, options: "SimVacuum.Options", resources: Any):
        super().__init__(name)
        self.options = options
        self.world = world_from_resources(resources)
        try:
            self.cup = suction_cup(self.world)
        except DeviceFault as e:
            e.device = name
            raise
        self._on = False

    def set_vacuum(self, on: bool) -> None:
        self._on = bool(on)
        self.cup.command(self._on)

    def state(self) -> VacuumState:
        level, switch = self.cup.reading()
        return VacuumState(on=self._on, vacuum_level=level, seal_ok=switch, stamp=self.world.time)

    def close(self) -> None:
        self.set_vacuum(False)
        self.connected = False

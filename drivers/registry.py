"""Which adapter serves a device: one flat table, name -> "module:Class", imported lazily.

Modelled on python-can's `can/interfaces/__init__.py`: the cell config names an adapter per device
(`driver: sim.arm`, `driver: ur.rtde`); only the chosen adapter's module is imported, so a missing
vendor SDK (nxlib, pyrealsense2) breaks nobody who does not configure it. Installed packages add
adapters through the `cell.drivers` entry-point group.

Adapters are constructed as `Class(name, options, resources)` where `options` is an instance of the
class's `Options` model and `resources` a `CellResources` (clock, shared objects such as the sim
world, the cell config).
"""
from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any, Callable

from .interfaces import Device

# name -> "module:Class". Adapter modules add themselves here by editing this table (one line).
ADAPTERS: dict[str, str] = {
    # simulated devices on one pybullet world (sim_drivers/)
    "sim.arm": "sim_drivers.devices.arm:SimArm",
    "sim.vacuum": "sim_drivers.devices.vacuum:SimVacuum",
    "sim.ft": "sim_drivers.devices.ft:SimForceTorque",
    "sim.camera": "sim_drivers.devices.camera:SimDepthCamera",
    "sim.gripper": "sim_drivers.devices.gripper:SimGripper",
    "sim.tactile": "sim_drivers.devices.tactile:SimTactileSensor",
    "sim.io": "sim_drivers.devices.io:SimDigitalIO",
    # real devices other than arms (protocols: docs/drivers_devices.md)
    "modbus.vacuum": "drivers.modbus_vacuum:ModbusVacuum",
    "robotiq.hande": "drivers.robotiq_hande:RobotiqHandE",
    "ati.netft": "drivers.ati_ft:NetFTSensor",
    "ati.can": "drivers.ati_ft:AtiCanSensor",
    "gelsight.uvc": "drivers.gelsight:GelSightMini",
    "replay.camera": "drivers.depth_replay:ReplayDepthCamera",
    "ensenso.nxlib": "drivers.ensenso:EnsensoCamera",
    "realsense.rs2": "drivers.realsense:RealSenseCamera",
    # arms on their real protocols (docs/drivers_arm.md)
    "ur.rtde": "drivers.ur.adapter:URArm",
    "denso.bcap": "drivers.denso.adapter:DensoArm",
    # hardware-in-the-loop: the real arm adapters against their emulators on the sim world
    "hil.ur": "sim_drivers.emulators.hil:HilURArm",
    "hil.denso": "sim_drivers.emulators.hil:HilDensoArm",
    "hil.vacuum": "sim_drivers.emulators.hil:HilModbusVacuum",
    "hil.ft": "sim_drivers.emulators.hil:HilNetFT",
    "hil.camera": "sim_drivers.emulators.hil:HilSpoolCamera",
}


class UnknownAdapter(KeyError):
    pass


class CellResources:
    """What adapters share: the clock, the validated cell config, and named shared objects
    (e.g. the one pybullet world all sim devices live on, or an emulator process)."""

    def __init__(self, clock: Any, config: Any = None, seed: int = 0):
        self.clock = clock
        self.config = config
        self.seed = seed
        self._shared: dict[str, Any] = {}
        self._closers: list[Callable[[], None]] = []

    def shared(self, key: str, factory: Callable[[], Any]) -> Any:
        if key not in self._shared:
            self._shared[key] = factory()
            closer = getattr(self._shared[key], "close", None)
            if callable(closer):
                self._closers.append(closer)
        return self._shared[key]

    def get(self, key: str) -> Any:
        return self._shared.get(key)

    def close(self) -> None:
        for closer in reversed(self._closers):
            closer()
        self._closers.clear()
        self._shared.clear()


def _entry_point_adapters() -> dict[str, str]:
    found = {}
    for ep in entry_points(group="cell.drivers"):
        found[ep.name] = ep.value
    return found


def available_adapters() -> dict[str, str]:
    table = dict(ADAPTERS)
    table.update(_entry_point_adapters())
    return table


def adapter_class(name: str) -> type[Device]:
    table = available_adapters()
    if name not in table:
        raise UnknownAdapter(name)
    module_name, _, cls_name = table[name].partition(":")
    module = importlib.import_module(module_name)
    return getattr(module, cls_name)


def create_device(device_name: str, adapter: str, options: dict, resources: CellResources
                  ) -> Device:
    """Validate `options` against the adapter's Options model and construct it.
    Raises UnknownAdapter or pydantic.ValidationError (the cell loader turns both into
    file/line messages)."""
    cls = adapter_class(adapter)
    opts = cls.Options.model_validate(options or {})
    return cls(device_name, opts, resources)

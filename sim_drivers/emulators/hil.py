"""Hardware-in-the-loop adapters: the REAL adapter code (`URArm`, `DensoArm`, `ModbusVacuum`,
`NetFTSensor`, `ReplayDepthCamera`) talking over loopback to a protocol emulator backed by a
simulated device on the cell's pybullet world, advanced in real time by a `RealTimeDriver`.

The device side -- the world, the backing sim devices, the real-time driver, the emulators and
the camera's render mirror -- runs in a process of its own (device_side.py), as the robot
controller, the I/O coupler and the F/T box are other computers on a real cell. The first `hil.*`
device of a cell starts it; each `hil.*` device asks it to build its backing sim device and its
emulator, gets the emulator's ports back and points the real adapter at them, so the executive
(on a WallClock) drives every device through its real protocol. Everything after construction is
the real adapter's code.

Options: the real adapter's, plus
- `backing_driver` / `backing_options`: the simulated device behind the emulator;
- `rate_hz` (`world_rate_hz` for `hil.ft`, whose `rate_hz` is the box's RDT rate): the real-time
  driver's step rate (default: the world's physics_hz, else 500); the first device's wins;
- `device_rt_priority`: SCHED_FIFO priority of the device-side process (None: the normal
  scheduler; refused by the OS: normal, silently -- `DeviceSide.rt_error` says why); the first
  device's wins.

What the executive still needs from the device side (`self.side`): `self.driver`
(`RemoteDriver`: sim time `driver.clock.now()`, `steps`, `overruns`, `realtime_factor()` from
shared memory), `self.emulator` (the emulator's counters and `faults` hooks, over the control
pipe), `self.sim_arm` / `self.sim_device` (the sim device: calls run in the child under the world
lock).

Kinematics: the real adapters carry a kinematic model of the robot (URArm: UR DH parameters
configured per robot) or ask the controller (DensoArm: P2J/J2P). In HIL the "robot" is the
simulated arm, so `HilURArm` answers IK/FK with the simulated arm's model, asked over the control
pipe (what configuring the adapter with the robot's calibrated model does on a real cell).

Force sensing for the Denso arm (the RC8 has no force input): `force_sensor: ft` with
`force_frame: tool` closes the force loop on the cell's F/T device (in cells/hil.yaml the Net F/T
adapter over UDP, below). If `force_sensor` names no device, the simulated wrist sensor of the world
is read over the control pipe, in the world frame (kept for the arm-only tests).

The devices, each the REAL adapter against its emulator on loopback:
- `hil.ur`: URArm (RTDE, URScript, dashboard) -> URControllerEmulator -> sim.arm;
- `hil.denso`: DensoArm (b-CAP, slave mode) -> BCAPEmulator -> sim.arm (through sim_servo.ServoArm);
- `hil.vacuum`: ModbusVacuum (pymodbus client) -> Modbus TCP I/O coupler emulator -> sim.vacuum;
- `hil.ft`: NetFTSensor (RDT over UDP, READCALINFO over TCP) -> NetFTEmulator -> sim.ft (raw,
  untared: the box applies its own bias on command);
- `hil.camera`: ReplayDepthCamera in spool mode -> DepthSpoolEmulator -> sim.camera rendered by
  the mirror process (no wire protocol to emulate for an Ensenso: see depth_spool_emulator.py).
"""
from __future__ import annotations

import tempfile
from typing import Any, Literal, Sequence

import numpy as np
from pydantic import Field

from drivers.ati_ft import NetFTOptions, NetFTSensor
from drivers.denso.adapter import DensoArm, DensoOptions
from drivers.errors import DriverError
from drivers.depth_replay import ReplayDepthCamera, ReplayOptions
from drivers.modbus_vacuum import ModbusVacuum, ModbusVacuumOptions
from drivers.registry import CellResources
from drivers.types import Pose, Wrench

from drivers.ur.adapter import URArm, UROptions

from .device_side import DEFAULT_RT_PRIORITY, DeviceSide, device_side


def _world_rate(resources: CellResources, override: float | None) -> float:
    if override:
        return float(override)
    cfg = getattr(resources, "config", None)
    world = getattr(cfg, "world", None) if cfg is not None else None
    if isinstance(cfg, dict):
        world = cfg.get("world")
    hz = None
    if isinstance(world, dict):
        hz = world.get("physics_hz")
    elif world is not None:
        hz = getattr(world, "physics_hz", None)
    return float(hz or 500.0)


def _side(resources: CellResources, rate: float | None, rt_priority: int | None) -> DeviceSide:
    """The cell's device-side process (started by the first hil device)."""
    return device_side(resources, _world_rate(resources, rate), rt_priority)


def _rt_field() -> Any:
    return Field(DEFAULT_RT_PRIORITY, ge=1, le=99,
                 description="SCHED_FIFO priority of the device-side process (None: normal)")


# SCHED_FIFO priority of the adapters' own stream threads in the executive's process (the Denso
# slave-mode stream, the Net F/T receiver), below the device side's: on a shared machine a
# starved stream thread let the set-point buffer run dry for 0.2 s of world time in the middle of
# a guarded descent, and the restart's jerk read as a contact 20 mm above the part (measured in
# the HIL segment at load 5-6). ur_rtde raises its receive thread the same way (rt_priority).
STREAM_RT_PRIORITY = 10


def _stream_rt_field() -> Any:
    """The real adapter's own `rt_priority` (its stream thread), on by default in HIL."""
    return Field(STREAM_RT_PRIORITY, ge=1, le=99,
                 description="SCHED_FIFO priority of this adapter's stream thread (None: normal)")


class _HilArm:
    """What the two HIL arms share: the device side, its driver, the emulator, the sim arm."""

    def _hil_setup(self, kind: str, name: str, o: Any, resources: CellResources,
                   spec: dict) -> dict:
        self.side = _side(resources, o.rate_hz, o.device_rt_priority)
        spec = dict(spec, backing_driver=o.backing_driver, backing_options=o.backing_options)
        info = self.side.add(kind, name, spec)
        self._hil_name = name
        self.driver = self.side.driver
        self.sim_arm = self.side.remote(name, "device")   # calls under the world lock
        self.emulator = self.side.remote(name, "emulator")
        lo, hi = info["joint_limits"]
        self._hil_limits = (np.asarray(lo, float), np.asarray(hi, float))
        return info

    def _hil_close(self) -> None:
        self.side.release(self._hil_name)  # the emulator stops the sim arm


class _HilDevice:
    """What the HIL vacuum, F/T and camera share: their backing device and emulator on the
    device side (`sim_device`, `emulator` are remote handles)."""

    def _hil_setup(self, kind: str, name: str, o: Any, resources: CellResources,
                   rate: float | None, spec: dict) -> dict:
        self.side = _side(resources, rate, o.device_rt_priority)
        spec = dict(spec, backing_driver=o.backing_driver, backing_options=o.backing_options)
        info = self.side.add(kind, name, spec)
        self._hil_name = name
        self.driver = self.side.driver
        self.sim_device = self.side.remote(name, "device")
        self.emulator = self.side.remote(name, "emulator")
        return info

    def _hil_close(self) -> None:
        self.side.release(self._hil_name)


class HilUROptions(UROptions):
    host: str = "127.0.0.1"
    backing_driver: str = "sim.arm"
    backing_options: dict = {}
    rate_hz: float | None = None
    emulator_spin_s: float = 0.0
    device_rt_priority: int | None = _rt_field()
    rt_priority: int | None = _stream_rt_field()  # the RTDE reader, as the other hil streams


class HilURArm(_HilArm, URArm):
    Options = HilUROptions

    def __init__(self, name: str, options: HilUROptions, resources: CellResources):
        URArm.__init__(self, name, options, resources)
        info = self._hil_setup("ur", name, options, resources,
                               {"base": self.base, "spin_s": options.emulator_spin_s})
        self.opt.rtde_port = info["rtde_port"]
        self.opt.dashboard_port = info["dashboard_port"]
        self.opt.script_port = info["script_port"]

    def close(self) -> None:
        URArm.close(self)
        self._hil_close()

    def inverse_kinematics(self, pose: Pose, seed: Sequence[float] | None = None
                           ) -> np.ndarray | None:
        q = self.sim_arm.inverse_kinematics(pose, None if seed is None else np.asarray(seed))
        return None if q is None else np.asarray(q)

    def forward_kinematics(self, q: Sequence[float]) -> Pose:
        return self.sim_arm.forward_kinematics(np.asarray(q, float))

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self._hil_limits[0].copy(), self._hil_limits[1].copy()


class HilDensoOptions(DensoOptions):
    host: str = "127.0.0.1"
    port: int = 0
    backing_driver: str = "sim.arm"
    backing_options: dict = {}
    rate_hz: float | None = None
    device_rt_priority: int | None = _rt_field()
    rt_priority: int | None = _stream_rt_field()


class _RemoteWrist:
    """The world's wrist sensor, read in the device side (world frame)."""

    def __init__(self, side: DeviceSide, name: str):
        self._side, self._path = side, f"{name}/wrist.wrench"

    def wrench(self) -> Wrench:
        return self._side.call(self._path)


class HilDensoArm(_HilArm, DensoArm):
    Options = HilDensoOptions

    def __init__(self, name: str, options: HilDensoOptions, resources: CellResources):
        DensoArm.__init__(self, name, options, resources)
        info = self._hil_setup("denso", name, options, resources,
                               {"base": self.base, "euler": options.euler,
                                "slave_cycle": options.slave_cycle_s})
        self.opt.port = info["port"]
        lo, hi = self._hil_limits
        self.opt.joint_lower_deg = list(np.degrees(lo))
        self.opt.joint_upper_deg = list(np.degrees(hi))
        if not options.force_sensor and info.get("wrist"):
            self.attach_force_sensor(_RemoteWrist(self.side, name))  # type: ignore[arg-type]

    def close(self) -> None:
        DensoArm.close(self)
        self._hil_close()


# ---------------------------------------------------------------------------------------------
# The other devices of the decaking cell
# ---------------------------------------------------------------------------------------------
class HilModbusVacuumOptions(ModbusVacuumOptions):
    host: str = "127.0.0.1"
    port: int = 0  # the emulator's ephemeral port, set at construction
    backing_driver: str = "sim.vacuum"
    backing_options: dict = {}
    rate_hz: float | None = None
    device_rt_priority: int | None = _rt_field()


class HilModbusVacuum(_HilDevice, ModbusVacuum):
    """ModbusVacuum -> Modbus TCP coupler emulator -> the sim suction cup."""

    Options = HilModbusVacuumOptions

    def __init__(self, name: str, options: HilModbusVacuumOptions, resources: CellResources):
        super().__init__(name, options, resources)
        o = options
        mapping = dict(coil_vacuum=o.coil_vacuum,
                       coil_blowoff=o.coil_blowoff if o.coil_blowoff is not None else 0xFFFF,
                       di_vacuum_switch=(o.di_vacuum_switch if o.di_vacuum_switch is not None
                                         else 0xFFFF),
                       ir_pressure=o.pressure_register if o.pressure_register is not None else 0xFFFF,
                       raw_zero=o.pressure_raw_zero, raw_full_scale=o.pressure_raw_full_scale,
                       kpa_full_scale=o.pressure_kpa_full_scale,
                       n_coils=max(16, o.coil_vacuum + 2), n_inputs=16)
        info = self._hil_setup("vacuum", name, o, resources, o.rate_hz, {"mapping": mapping})
        self.opts.host, self.opts.port = "127.0.0.1", info["port"]

    def close(self) -> None:
        super().close()
        self._hil_close()


class HilNetFTOptions(NetFTOptions):
    host: str = "127.0.0.1"
    port: int = 0
    calinfo_port: int = 0
    counts_source: Literal["config", "tcp"] = "tcp"  # READCALINFO from the emulated box, as on a real Net F/T
    backing_driver: str = "sim.ft"
    backing_options: dict = {}
    world_rate_hz: float | None = None
    emulator_cpf: int = Field(1_000_000, gt=0, description="counts per N the box reports")
    emulator_cpt: int = Field(1_000_000, gt=0, description="counts per N-m the box reports")
    device_rt_priority: int | None = _rt_field()
    rt_priority: int | None = _stream_rt_field()


class HilNetFT(_HilDevice, NetFTSensor):
    """NetFTSensor -> Net F/T emulator (RDT/UDP + READCALINFO/TCP) -> the sim wrist sensor."""

    Options = HilNetFTOptions

    def __init__(self, name: str, options: HilNetFTOptions, resources: CellResources):
        super().__init__(name, options, resources)
        o = options
        # the box streams at the rate it is configured for (the adapter's rate_hz)
        info = self._hil_setup("ft", name, o, resources, o.world_rate_hz,
                               {"rate_hz": o.rate_hz, "cpf": o.emulator_cpf, "cpt": o.emulator_cpt})
        self.opts.host = "127.0.0.1"
        self.opts.port, self.opts.calinfo_port = info["port"], info["calinfo_port"]

    def close(self) -> None:
        super().close()
        self._hil_close()


class HilSpoolCameraOptions(ReplayOptions):
    path: str = Field("", description="spool directory; empty: a fresh temporary one")
    mode: Literal["recording", "spool"] = "spool"
    backing_driver: str = "sim.camera"
    backing_options: dict = {}
    rate_hz: float | None = None
    mirror: bool = Field(True, description="render in a mirror process (mirror_camera.py); "
                                           "False: in the world step, which pauses the world")
    mirror_start_timeout_s: float = Field(60.0, gt=0)
    device_rt_priority: int | None = _rt_field()


class HilSpoolCamera(_HilDevice, ReplayDepthCamera):
    """ReplayDepthCamera (spool mode) -> DepthSpoolEmulator -> the sim depth camera."""

    Options = HilSpoolCameraOptions

    def __init__(self, name: str, options: HilSpoolCameraOptions, resources: CellResources):
        if options.mode != "spool":
            raise ValueError("hil.camera serves the replay adapter's spool mode only")
        self._tmp = None
        if not options.path:
            self._tmp = tempfile.TemporaryDirectory(prefix=f"hil-{name}-spool-")
            options.path = self._tmp.name
        super().__init__(name, options, resources)
        o = options
        self._hil_setup("camera", name, o, resources, o.rate_hz,
                        {"path": o.path, "mirror": o.mirror,
                         "mirror_start_timeout_s": o.mirror_start_timeout_s})
        self.source = self.side.remote(name, "source") if o.mirror else self.sim_device
        self._mirror = o.mirror
        self._mirror_timeout = o.mirror_start_timeout_s

    def connect(self) -> None:
        if self._mirror:
            try:  # the mirror world is built (a few s on a busy machine)
                self.side.call(f"{self._hil_name}/source._wait_ready",
                               timeout_s=self._mirror_timeout + 10.0)
            except DriverError as e:
                e.device = self.name
                raise
        super().connect()

    def close(self) -> None:
        super().close()
        self._hil_close()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

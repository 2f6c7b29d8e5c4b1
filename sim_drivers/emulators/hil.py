"""Hardware-in-the-loop arm adapters: the REAL adapter code (`URArm`, `DensoArm`) talking over
loopback TCP to a protocol emulator that is backed by a simulated arm on the cell's pybullet world,
advanced in real time by the cell's `RealTimeDriver`.

`hil.ur` / `hil.denso` take the real adapter's options plus:
- `backing_driver` / `backing_options`: the simulated arm behind the emulator (default `sim.arm`);
- `rate_hz`: the real-time driver's step rate (default: the world's physics_hz, else 500).
They start the emulator on ephemeral loopback ports and point the real adapter at it, so the
executive (on a WallClock) drives the arm through RTDE/URScript/dashboard or b-CAP exactly as on
the real cell. The emulator and the real-time driver are shared objects of the cell's resources,
closed with it.

Kinematics: the real adapters carry a kinematic model of the robot (URArm: UR DH parameters
configured per robot) or ask the controller (DensoArm: P2J/J2P). In HIL the "robot" is the
simulated arm, so `HilURArm` answers IK/FK with the simulated arm's model (what configuring the
adapter with the robot's calibrated model does on a real cell).

Force sensing for the Denso arm (the RC8 has no force input): `force_sensor: ft` with
`force_frame: tool` closes the force loop on the cell's F/T device (in cells/hil.yaml the Net F/T
adapter over UDP, below). If `force_sensor` names no device, the simulated wrist sensor of the world
is read directly, in the world frame (kept for the arm-only tests).

The other devices of the decaking cell, each the REAL adapter against its emulator on loopback,
backed by the sim device on the same real-time world (every call into it under `driver.lock`):
- `hil.vacuum`: ModbusVacuum (pymodbus client) -> Modbus TCP I/O coupler emulator -> sim.vacuum;
- `hil.ft`: NetFTSensor (RDT over UDP, READCALINFO over TCP) -> NetFTEmulator -> sim.ft (raw,
  untared: the box applies its own bias on command);
- `hil.camera`: ReplayDepthCamera in spool mode -> DepthSpoolEmulator -> sim.camera (no wire
  protocol to emulate for an Ensenso: see depth_spool_emulator.py);
- `hil.io`: ModbusDigitalIO (named inputs/outputs on a coupler) -> Modbus emulator -> sim.io.
Each takes `backing_driver` / `backing_options` (the sim device behind the emulator) and `rate_hz`.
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
from drivers.registry import CellResources, create_device
from drivers.types import Pose, Wrench
from drivers.ur.adapter import URArm, UROptions

from .ati_ft_emulator import NetFTEmulator
from .bcap_emulator import BCAPEmulator
from .depth_spool_emulator import DepthSpoolEmulator
from .mirror_camera import MirroredDepthCamera
from .sim_servo import ServoArm
from .modbus_io_emulator import vacuum_emulator
from .realtime import realtime_driver, sim_side_resources
from .ur_emulator import URControllerEmulator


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


def _backing(name: str, driver: str, options: dict, resources: CellResources, rate: float):
    """The simulated device behind an emulator, on the cell's one world, and the real-time
    driver that steps that world (created and started by the first HIL device)."""
    drv = realtime_driver(resources, rate)
    with drv.lock:  # the world may be created now: never while the driver steps it
        dev = create_device(f"{name}.sim", driver, options, sim_side_resources(resources, rate))
        dev.connect()
    return dev, drv


def _streamable(arm: Any) -> Any:
    """The arm the emulator drives: with `servo_joints` for streamed set-points (sim_servo.py)."""
    return arm if hasattr(arm, "servo_joints") else ServoArm(arm)


def _sim_wrench(arm: Any):
    """World-frame wrench of the simulated wrist sensor behind `arm` (None if it has none)."""
    sensor = getattr(arm, "sensor", None)
    if sensor is None or not hasattr(sensor, "world_force"):
        return None

    def wrench() -> Wrench:
        s = np.asarray(sensor.latest, dtype=float)
        f = sensor.world_force(s)
        R = sensor.world.tcp_pose()[:3, :3]
        return Wrench(tuple(f), tuple(R @ s[3:6]), float(sensor.latest_stamp))
    return wrench


class HilUROptions(UROptions):
    host: str = "127.0.0.1"
    backing_driver: str = "sim.arm"
    backing_options: dict = {}
    rate_hz: float | None = None
    emulator_spin_s: float = 0.0


class HilURArm(URArm):
    Options = HilUROptions

    def __init__(self, name: str, options: HilUROptions, resources: CellResources):
        super().__init__(name, options, resources)
        rate = _world_rate(resources, options.rate_hz)
        self.sim_arm, self.driver = _backing(name, options.backing_driver,
                                             options.backing_options, resources, rate)
        if not hasattr(self.sim_arm, "tcp_wrench"):
            w = _sim_wrench(self.sim_arm)
            if w is not None:
                self.sim_arm.tcp_wrench = w  # type: ignore[attr-defined]
        self.emulator = resources.shared(
            f"emulator.ur.{name}",
            lambda: URControllerEmulator(_streamable(self.sim_arm), self.driver.lock, base=self.base,
                                         spin_s=options.emulator_spin_s))
        self.opt.rtde_port = self.emulator.rtde_port
        self.opt.dashboard_port = self.emulator.dashboard_port
        self.opt.script_port = self.emulator.script_port

    def close(self) -> None:
        super().close()
        self.driver.close()  # stop stepping before the cell closes the world
        self.emulator.close()

    def inverse_kinematics(self, pose: Pose, seed: Sequence[float] | None = None
                           ) -> np.ndarray | None:
        with self.driver.lock:
            return self.sim_arm.inverse_kinematics(pose, seed)

    def forward_kinematics(self, q: Sequence[float]) -> Pose:
        with self.driver.lock:
            return self.sim_arm.forward_kinematics(q)

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.sim_arm.joint_limits()


class HilDensoOptions(DensoOptions):
    host: str = "127.0.0.1"
    port: int = 0
    backing_driver: str = "sim.arm"
    backing_options: dict = {}
    rate_hz: float | None = None


class HilDensoArm(DensoArm):
    Options = HilDensoOptions

    def __init__(self, name: str, options: HilDensoOptions, resources: CellResources):
        super().__init__(name, options, resources)
        rate = _world_rate(resources, options.rate_hz)
        self.sim_arm, self.driver = _backing(name, options.backing_driver,
                                             options.backing_options, resources, rate)
        self.emulator = resources.shared(
            f"emulator.bcap.{name}",
            lambda: BCAPEmulator(_streamable(self.sim_arm), self.driver.lock, base=self.base,
                                 euler=options.euler, slave_cycle=options.slave_cycle_s))
        self.opt.port = self.emulator.port
        lo, hi = self.sim_arm.joint_limits()
        self.opt.joint_lower_deg = list(np.degrees(lo))
        self.opt.joint_upper_deg = list(np.degrees(hi))
        if not options.force_sensor:
            w = _sim_wrench(self.sim_arm) or getattr(self.sim_arm, "tcp_wrench", None)
            if w is not None:
                lock = self.driver.lock

                class _Wrist:
                    def wrench(self_inner) -> Wrench:
                        with lock:
                            return w()
                self.attach_force_sensor(_Wrist())  # type: ignore[arg-type]

    def close(self) -> None:
        super().close()
        self.driver.close()  # stop stepping before the cell closes the world
        self.emulator.close()


# ---------------------------------------------------------------------------------------------
# The other devices of the decaking cell
# ---------------------------------------------------------------------------------------------
class HilModbusVacuumOptions(ModbusVacuumOptions):
    host: str = "127.0.0.1"
    port: int = 0  # the emulator's ephemeral port, set at construction
    backing_driver: str = "sim.vacuum"
    backing_options: dict = {}
    rate_hz: float | None = None


class HilModbusVacuum(ModbusVacuum):
    """ModbusVacuum -> Modbus TCP coupler emulator -> the sim suction cup."""

    Options = HilModbusVacuumOptions

    def __init__(self, name: str, options: HilModbusVacuumOptions, resources: CellResources):
        super().__init__(name, options, resources)
        o = options
        self.sim_device, self.driver = _backing(name, o.backing_driver, o.backing_options,
                                                resources, _world_rate(resources, o.rate_hz))
        mapping = dict(coil_vacuum=o.coil_vacuum,
                       coil_blowoff=o.coil_blowoff if o.coil_blowoff is not None else 0xFFFF,
                       di_vacuum_switch=(o.di_vacuum_switch if o.di_vacuum_switch is not None
                                         else 0xFFFF),
                       ir_pressure=o.pressure_register if o.pressure_register is not None else 0xFFFF,
                       raw_zero=o.pressure_raw_zero, raw_full_scale=o.pressure_raw_full_scale,
                       kpa_full_scale=o.pressure_kpa_full_scale,
                       n_coils=max(16, o.coil_vacuum + 2), n_inputs=16)
        self.emulator = resources.shared(
            f"emulator.modbus.{name}",
            lambda: vacuum_emulator(self.sim_device, lock=self.driver.lock, **mapping).start())
        self.opts.host, self.opts.port = "127.0.0.1", self.emulator.port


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


class HilNetFT(NetFTSensor):
    """NetFTSensor -> Net F/T emulator (RDT/UDP + READCALINFO/TCP) -> the sim wrist sensor."""

    Options = HilNetFTOptions

    def __init__(self, name: str, options: HilNetFTOptions, resources: CellResources):
        super().__init__(name, options, resources)
        o = options
        self.sim_device, self.driver = _backing(name, o.backing_driver, o.backing_options,
                                                resources, _world_rate(resources, o.world_rate_hz))
        # the box streams at the rate it is configured for (the adapter's rate_hz)
        self.emulator = resources.shared(
            f"emulator.netft.{name}",
            lambda: NetFTEmulator(self.sim_device, rate_hz=o.rate_hz, cpf=o.emulator_cpf,
                                  cpt=o.emulator_cpt, lock=self.driver.lock).start())
        self.opts.host = "127.0.0.1"
        self.opts.port, self.opts.calinfo_port = self.emulator.port, self.emulator.calinfo_port


class HilSpoolCameraOptions(ReplayOptions):
    path: str = Field("", description="spool directory; empty: a fresh temporary one")
    mode: Literal["recording", "spool"] = "spool"
    backing_driver: str = "sim.camera"
    backing_options: dict = {}
    rate_hz: float | None = None
    mirror: bool = Field(True, description="render in a mirror process (mirror_camera.py); "
                                           "False: in the world step, which pauses the process")


class HilSpoolCamera(ReplayDepthCamera):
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
        self.sim_device, self.driver = _backing(name, o.backing_driver, o.backing_options,
                                                resources, _world_rate(resources, o.rate_hz))
        self.source = (MirroredDepthCamera(self.sim_device, resources.config, self.driver.lock,
                                           name=name) if o.mirror else self.sim_device)
        self.emulator = resources.shared(
            f"emulator.spool.{name}",
            lambda: DepthSpoolEmulator(self.source, o.path, lock=self.driver.lock).start())

    def connect(self) -> None:
        if self.source is not self.sim_device:
            try:
                self.source._wait_ready()  # the mirror world is built (a few s on a busy machine)
            except DriverError as e:
                e.device = self.name
                raise
        super().connect()

    def close(self) -> None:
        super().close()
        self.emulator.close()
        if self.source is not self.sim_device:
            self.source.close()
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

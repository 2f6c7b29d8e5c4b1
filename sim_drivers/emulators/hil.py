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

Force sensing for the Denso arm (the RC8 has no force input): if `force_sensor` names no device,
the simulated wrist sensor of the world is used, in the world frame, as if the F/T amplifier were
wired to the adapter.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from drivers.denso.adapter import DensoArm, DensoOptions
from drivers.registry import CellResources, create_device
from drivers.types import Pose, Wrench
from drivers.ur.adapter import URArm, UROptions

from .bcap_emulator import BCAPEmulator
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
    drv = realtime_driver(resources, rate)
    with drv.lock:  # the world may be created now: never while the driver steps it
        arm = create_device(f"{name}.sim", driver, options, sim_side_resources(resources, rate))
        arm.connect()
    return arm, drv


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
            lambda: URControllerEmulator(self.sim_arm, self.driver.lock, base=self.base,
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
            lambda: BCAPEmulator(self.sim_arm, self.driver.lock, base=self.base,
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

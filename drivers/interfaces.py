"""Device interfaces. Behaviours know these and nothing below them.

Every device has an explicit lifecycle (after ros2_control's hardware components):
`connect()` opens the link and checks the device answers; `close()` stops anything running and
releases the link. A device is created from the cell config by `drivers.registry.create_device`,
which validates its options against the adapter's `Options` model first.

Motions and captures are `Job`s (see `drivers.job`): started by a call, polled each tick,
cancellable. Instant operations (vacuum on, tare, read state) return at once.
Units are SI; frames as in `drivers.types`.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import ClassVar, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict

from .job import Job
from .types import (ArmState, CameraIntrinsics, GripperState, JointTrajectory, PixelBox, Pose,
                    VacuumState, Wrench)


class DeviceOptions(BaseModel):
    """Base of adapter option models (validated from the cell config). Unknown keys are errors."""

    model_config = ConfigDict(extra="forbid")


class Device(ABC):
    """Base of every device adapter."""

    Options: ClassVar[type[DeviceOptions]] = DeviceOptions
    kind: ClassVar[str] = "device"  # interface name: arm, vacuum, ft, camera, gripper, tactile, io

    def __init__(self, name: str):
        self.name = name
        self.connected = False

    def connect(self) -> None:
        """Open the link to the device; raise Disconnected/DeviceTimeout if it does not answer."""
        self.connected = True

    def close(self) -> None:
        """Stop anything the device is doing and release the link. Idempotent."""
        self.connected = False


class Arm(Device):
    """A six-axis arm with a tool centre point (TCP) at the end of its tool."""

    kind = "arm"
    dof: int = 6

    @abstractmethod
    def state(self) -> ArmState:
        """TCP pose (world), joint positions/velocities, TCP speed, protective-stop flag."""

    def heartbeat(self) -> None:
        """Read the arm just enough to know that it answers; raise the DriverError that
        `state()` would. The safety supervisor calls it every tick and drops the result, so an
        adapter whose `state()` computes more than the read (the simulated arm's TCP pose and
        Jacobian) may make it cheaper. Default: `state()`."""
        self.state()

    @abstractmethod
    def move_joints(self, q: Sequence[float], speed: float, accel: float) -> Job:
        """Joint move to `q` (rad) with max joint speed (rad/s) and acceleration (rad/s^2)."""

    @abstractmethod
    def move_linear(self, pose: Pose, speed: float, accel: float) -> Job:
        """Straight-line TCP move to `pose` (world) at `speed` (m/s), `accel` (m/s^2)."""

    @abstractmethod
    def execute_trajectory(self, trajectory: JointTrajectory) -> Job:
        """Follow a timed joint trajectory (from planning/); fails if it breaks a joint limit."""

    @abstractmethod
    def guarded_move(self, direction: Sequence[float], speed: float, max_distance: float,
                     force_threshold: float) -> Job:
        """Move the TCP along world `direction` until the contact force along it exceeds
        `force_threshold` (N) or `max_distance` (m) is travelled. The loop runs in the driver at the
        device's rate. Result: `ContactResult` (contact=False when the distance ran out)."""

    @abstractmethod
    def force_path(self, waypoints_xy: np.ndarray, normal_force: float, speed: float,
                   time_limit: float, max_depth: float = 0.02) -> Job:
        """Hybrid force/position control: follow `waypoints_xy` (N x 2, world XY, m) at `speed`
        while regulating the contact force along the tool axis to `normal_force` (N, pressing).
        Ends when the path ends or `time_limit` (s) elapses (SUCCEEDED either way), or FAILS if
        contact is lost for longer than the driver's tolerance, or if the TCP would go more than
        `max_depth` below the height where the path started. Result: dict of statistics
        (duration_s, mean_force_n, path_length_m, contact_fraction)."""

    @abstractmethod
    def stop(self) -> None:
        """Decelerate to standstill now (cancels any running job). Returns once stopped."""

    @abstractmethod
    def inverse_kinematics(self, pose: Pose, seed: Sequence[float] | None = None
                           ) -> np.ndarray | None:
        """Joint solution (rad) for a TCP pose near `seed`, or None if unreachable."""

    @abstractmethod
    def forward_kinematics(self, q: Sequence[float]) -> Pose:
        """TCP pose (world) for joint positions `q`."""

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper joint position limits (rad)."""
        raise NotImplementedError

    def joint_speed_limits(self) -> np.ndarray:
        raise NotImplementedError

    def reset_protective_stop(self) -> None:
        """Clear a protective stop once the cause is removed (operator action on the real arm)."""


class Vacuum(Device):
    """Suction: a vacuum generator switched by a relay, with a vacuum switch / pressure sensor."""

    kind = "vacuum"

    @abstractmethod
    def set_vacuum(self, on: bool) -> None:
        """Switch suction on or off (off also pulses blow-off where the device has it)."""

    @abstractmethod
    def state(self) -> VacuumState:
        """Relay state, vacuum level (kPa below ambient) and the seal switch."""


class ForceTorque(Device):
    """A six-axis force/torque sensor at the wrist, reporting in the tool frame."""

    kind = "ft"

    @abstractmethod
    def wrench(self) -> Wrench:
        """Latest (tared) sample."""

    @abstractmethod
    def samples_since(self, t: float) -> list[Wrench]:
        """All buffered samples with stamp > t (the stream, at the sensor's rate)."""

    @abstractmethod
    def tare(self) -> None:
        """Zero the sensor at the current load (bias)."""


class DepthCamera(Device):
    """A fixed depth camera looking at the cell (Ensenso-like structured light)."""

    kind = "camera"

    @abstractmethod
    def capture(self, roi: PixelBox | None = None) -> Job:
        """Start an exposure; result is a `DepthFrame`.

        `roi`: the pixels the caller will look at. A camera that can match (and read out) only an
        area of interest does so, which costs it less time, and sets the frame's `roi`; one that
        cannot returns the whole frame (`roi` None). Either way the arrays keep the full size."""

    @property
    @abstractmethod
    def intrinsics(self) -> CameraIntrinsics: ...

    @property
    @abstractmethod
    def pose(self) -> Pose:
        """Camera frame in the world (from hand-eye calibration on a real cell)."""


class Gripper(Device):
    """A parallel gripper (Robotiq Hand-E-like: 50 mm stroke)."""

    kind = "gripper"
    stroke: float = 0.050

    @abstractmethod
    def move_to(self, width: float, speed: float = 0.05, force: float = 60.0) -> Job:
        """Move the fingers to `width` (m) with `speed` (m/s) and grip `force` (N); stops on an
        object. Result: `GripperState`."""

    # (not open()/close(): close() is the Device lifecycle call that releases the link)
    def open_fingers(self, speed: float = 0.05, force: float = 60.0) -> Job:
        return self.move_to(self.stroke, speed, force)

    def close_fingers(self, speed: float = 0.05, force: float = 60.0) -> Job:
        return self.move_to(0.0, speed, force)

    @abstractmethod
    def state(self) -> GripperState: ...


class TactileSensor(Device):
    """A vision-based tactile sensor on a finger (GelSight Mini-like)."""

    kind = "tactile"

    @abstractmethod
    def capture(self) -> Job:
        """Result: a `TactileFrame` (image, height map in mm, mm per pixel)."""


class DigitalIO(Device):
    """Named digital inputs and outputs (e-stop, light curtain, stack lights)."""

    kind = "io"

    @abstractmethod
    def read(self, name: str) -> bool: ...

    @abstractmethod
    def write(self, name: str, value: bool) -> None: ...


INTERFACES: dict[str, type[Device]] = {
    c.kind: c for c in (Arm, Vacuum, ForceTorque, DepthCamera, Gripper, TactileSensor, DigitalIO)
}

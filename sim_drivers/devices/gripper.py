"""`sim.gripper`: Robotiq Hand-E-like parallel gripper on the arm's tool (world.arm.tool.type = gripper).

Two prismatic fingers (0-50 mm opening) driven by pybullet motors whose force limit is the grip
force; the commanded opening ramps at the commanded speed (20-150 mm/s) after a command latency
(Modbus round trip). Speed and force are clamped into the device's range, as the real gripper
maps them onto 0-255; a width outside the stroke is an InvalidCommand. An object is detected when
the fingers stall more than `detect_tolerance_mm` short of the target (Hand-E's gOBJ), and the
fingers then keep squeezing with the grip force. Fingertips have friction (`finger_friction`).
Faults (world.faults): `gripper_fault` (str: the job fails with DeviceFault and state reports it).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import pybullet as p

from drivers.errors import DeviceFault, InvalidCommand
from drivers.interfaces import DeviceOptions, Gripper
from drivers.job import FailedJob, Job
from drivers.types import GripperState

from ..world import SimWorld, world_from_resources
from ..world_config import GripperTool

STALL_SPEED = 0.002  # m/s: fingers slower than this are stalled
STALL_TIME = 0.06  # s


class SimGripper(Gripper):
    class Options(DeviceOptions):
        pass

    def __init__(self, name: str, options: "SimGripper.Options", resources: Any):
        super().__init__(name)
        self.options = options
        self.world: SimWorld = world_from_resources(resources)
        w = self.world
        if not isinstance(w.tool_config, GripperTool):
            raise DeviceFault("the arm's tool in this cell is not a gripper "
                              f"(world.arm.tool.type = {w.tool_config.type!r})", device=name)
        self.cfg: GripperTool = w.tool_config
        self.stroke = self.cfg.stroke_mm / 1000.0
        self.fingers = [w.joint_ids["finger_left_joint"], w.joint_ids["finger_right_joint"]]
        for j in self.fingers:
            p.changeDynamics(w.arm_body, j, lateralFriction=self.cfg.finger_friction,
                             physicsClientId=w.client)
        self.rng = w.child_rng(f"gripper:{name}")
        self.setpoint = self.width_true()
        self.target = self.setpoint
        self.speed = self.cfg.min_speed
        self.force = self.cfg.min_force
        self.job: Job | None = None
        self.latency_left = 0.0
        self.stalled_for = 0.0
        self.object_detected = False
        self.moving = False
        w.add_controller(self._control)
        self._command_motors()

    def width_true(self) -> float:
        w = self.world
        return float(sum(s[0] for s in p.getJointStates(w.arm_body, self.fingers,
                                                       physicsClientId=w.client)))

    def _command_motors(self) -> None:
        w = self.world
        half = self.setpoint / 2.0
        p.setJointMotorControlArray(w.arm_body, self.fingers, p.POSITION_CONTROL,
                                    targetPositions=[half, half], forces=[self.force, self.force],
                                    positionGains=[0.3, 0.3], physicsClientId=w.client)

    def _control(self, world: SimWorld, dt: float) -> None:
        job = self.job
        if job is not None and job.done:
            self.job = job = None
        if job is not None:
            if world.faults.get("gripper_fault"):
                job.fail(DeviceFault(f"gripper fault: {world.faults['gripper_fault']}", device=self.name))
                self.job, self.moving = None, False
            elif self.latency_left > 0.0:
                self.latency_left -= dt
            else:
                self.moving = True
                step = self.speed * dt
                self.setpoint += float(np.clip(self.target - self.setpoint, -step, step))
                width = self.width_true()
                states = p.getJointStates(world.arm_body, self.fingers, physicsClientId=world.client)
                v = abs(states[0][1]) + abs(states[1][1])
                short = abs(self.target - width) > self.cfg.detect_tolerance_mm / 1000.0
                lag = abs(self.setpoint - width) > self.cfg.detect_tolerance_mm / 1000.0
                if short and lag and v < STALL_SPEED:
                    self.stalled_for += dt
                else:
                    self.stalled_for = 0.0
                if self.stalled_for > STALL_TIME:
                    # stopped on an object: keep squeezing with the grip force where it is
                    self.object_detected = True
                    self.moving = False
                    self.setpoint = self.target
                    self.job = None
                    job.succeed(self.state())
                elif abs(self.target - width) < 5e-4 and self.setpoint == self.target:
                    self.moving = False
                    self.object_detected = False
                    self.job = None
                    job.succeed(self.state())
        self._command_motors()

    def move_to(self, width: float, speed: float = 0.05, force: float = 60.0) -> Job:
        desc = f"gripper to {width * 1000:.1f} mm"
        if self.world.faults.get("gripper_fault"):
            return FailedJob(desc, DeviceFault(f"gripper fault: {self.world.faults['gripper_fault']}"),
                             device=self.name)
        if not (0.0 <= width <= self.stroke + 1e-9):
            return FailedJob(desc, InvalidCommand(f"width {width * 1000:.1f} mm outside 0..{self.stroke * 1000:.0f} mm"),
                             device=self.name)
        if self.job is not None:
            self.job.fail(InvalidCommand("preempted by a new gripper command", device=self.name))
        self.target = float(width)
        self.speed = float(np.clip(speed, self.cfg.min_speed, self.cfg.max_speed))
        self.force = float(np.clip(force, self.cfg.min_force, self.cfg.max_force))
        self.latency_left = self.cfg.command_latency_s
        self.stalled_for = 0.0
        self.object_detected = False
        job = Job(desc, device=self.name)
        job._on_cancel = self._stop
        self.job = job
        return job

    def _stop(self) -> None:
        self.setpoint = self.target = self.width_true()
        self.job, self.moving = None, False

    def state(self) -> GripperState:
        noise = self.cfg.width_noise_mm / 1000.0 * float(self.rng.standard_normal())
        fault = self.world.faults.get("gripper_fault")
        return GripperState(width=max(0.0, self.width_true() + noise),
                            object_detected=self.object_detected, moving=self.moving,
                            fault=str(fault) if fault else None, stamp=self.world.time)

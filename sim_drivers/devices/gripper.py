"""`sim.gripper`: Robotiq Hand-E-like parallel gripper on the arm's tool (world.arm.tool.type = gripper).

Mechanism. A Hand-E has one motor driving both fingers through a rack and pinion, so the fingers
are mechanically synchronised: they move symmetrically about the gripper centre and a held part
cannot push the pair sideways. We model exactly that split:

- the *mechanism*: both prismatic finger joints are servoed stiffly (pybullet position motors,
  `mechanism_force` per finger, far above any grip force) to the same half-opening `s / 2`, where
  `s` is the motor's position. Nothing but the motor moves the fingers, and they never move
  apart from each other (no common-mode sway under the part's inertia).
- the *motor*: a 1-DOF force-limited drive. `s` ramps towards the commanded width at the
  commanded speed (20-150 mm/s) after a command latency (Modbus round trip). Its load is the
  contact force on the fingers (mean of the two pads); once it reaches the commanded grip force
  (20-185 N) the motor stops advancing and regulates the load at that force (the Hand-E's current
  limit), through the pads' compliance (`pad_stiffness_n_per_mm`, the GelSight gel on one finger,
  a rubber pad on the other: both soft contacts in pybullet).

Holding (`_friction_hold`): static friction between the pads and a squeezed part is a fixed
constraint that breaks when the load in the pads' plane exceeds 2 mu F (stick-slip), and the stuck
part is centred between the pads (equal pads, equal forces: equal penetration), because pybullet's
soft contacts alone neither hold a 28 g part at 60 N nor centre it (docs/sortpack.md). A held part
is in `world.attached` (ground truth: scene.locate says 'held', contact forces with the tool do
not count as collisions). The stuck part is put back at its pose in the hand after each physics
step (`_snap`) unless it is pressed into something other than its support: the bodies beneath it
within 0.5 mm when it stuck, kept while it stays within 1 mm of them (`_supports`).

Speed and force are clamped into the device's range, as the real gripper maps them onto 0-255; a
width outside the stroke is an InvalidCommand. An object is detected (Hand-E gOBJ 1/2) when the
fingers stop more than `detect_tolerance_mm` short of the target with the load at the grip force.
The fingers then keep squeezing with the grip force; a part that slips out afterwards lets them run
on to the target, and `object_detected` drops (gOBJ 3), which behaviours use to notice a lost part.
Fingertips have friction (`finger_friction`).
Faults (world.faults): `gripper_fault` (str: the job fails with DeviceFault and state reports it).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import pybullet as p
from pydantic import Field

from drivers.errors import DeviceFault, InvalidCommand
from drivers.interfaces import DeviceOptions, Gripper
from drivers.job import FailedJob, Job
from drivers.types import GripperState

from ..world import SimWorld, world_from_resources
from ..world_config import GripperTool

STALL_SPEED = 0.002  # m/s: fingers slower than this are stalled
STALL_TIME = 0.06  # s
CONTACT_LOAD = 0.9  # fraction of the grip force at which the fingers count as stopped on a part
LOST_LOAD = 0.2  # fraction of the grip force below which a held part has gone
RELEASE_TIME = 0.015  # s without the squeeze before a stuck part is let go
STICK_SPEED = 0.02  # m/s: a part sliding slower than this relative to the pads sticks again
PAD_HALF_WIDTH = 0.01  # m: half the 20 mm pad, the lever of the friction moment about the closing axis
SUPPORT_GAP = 0.5e-3  # m: a body this close beneath a part when it sticks is what it rests on
SUPPORT_KEEP = 1e-3  # m: ... and stays its support until the part is further than this from it
SUPPORT_COS = 0.5  # a support is beneath: the normal from it to the part within 60 deg of up
# the solver's turn of a squeezed part about the closing axis since first touch that the seating
# undoes: up to 14 deg measured (the sort-and-pack stairs pitched on the table, one end 4 mm
# into it, the gel's view then missing the pattern); a bigger turn is left as it is
TWIST_UNDO_MAX = math.radians(20.0)


def _twist(r: np.ndarray, axis: np.ndarray) -> float:
    """Angle (rad) of the twist of rotation `r` about the unit `axis` (swing-twist split)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(r).as_quat()
    proj = float(np.dot([x, y, z], axis))
    return 2.0 * math.atan2(proj, w)


class SimGripper(Gripper):
    class Options(DeviceOptions):
        pad_stiffness_n_per_mm: float = Field(1000.0, gt=1.0, le=1e4,
                                              description="finger pad contact stiffness (N/mm)")
        pad_damping: float = Field(1000.0, ge=0.0, description="finger pad contact damping (N s/m)")
        mechanism_force: float = Field(2000.0, gt=0.0,
                                       description="servo force holding each finger on the rack (N)")
        max_sink_mm: float = Field(0.45, gt=0.0, le=2.0,
                                   description="deepest the pads sink into a held part (mm)")
        force_gain: float = Field(0.5, gt=0.0, le=1.0,
                                  description="fraction of the force error corrected per physics step")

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
        self.k_pad = options.pad_stiffness_n_per_mm * 1000.0
        for j in self.fingers:
            p.changeDynamics(w.arm_body, j, lateralFriction=self.cfg.finger_friction,
                             contactStiffness=self.k_pad, contactDamping=options.pad_damping,
                             physicsClientId=w.client)
        self.palm = w.link_ids["tool_body"]
        self.rng = w.child_rng(f"gripper:{name}")
        self.s = self.width_true()  # motor position = commanded opening of the mechanism (m)
        self.s_rate = 0.0
        self.target = self.s
        self.speed = self.cfg.min_speed
        self.force = self.cfg.min_force
        self.job: Job | None = None
        self.latency_left = 0.0
        self.stalled_for = 0.0
        self.object_detected = False
        self.moving = False
        self.load = 0.0
        self.trim = [0.0, 0.0]
        self.width_f: float | None = None  # smoothed opening (m) for the stall test  # integral correction of each finger's servo target (m)
        self.held: int | None = None  # body held by static friction (world.attached)
        self.support: set[int] = set()  # bodies the held part rested on when it stuck (_supports)
        self.s_min = 0.0
        self.hold_constraint: int | None = None
        self.slip_for = 0.0
        self.open_for = 0.0
        self.grasp_load = 0.0  # filtered load (N) static friction carries
        self.first_touch: dict[int, np.ndarray] = {}  # body -> its rotation in the palm at first touch
        self.slips = 0
        w.add_controller(self._control)
        w.add_monitor(self._after_step)
        self._command_motors()

    # --- measurements ---------------------------------------------------------------------------
    def width_true(self) -> float:
        w = self.world
        return float(sum(s[0] for s in p.getJointStates(w.arm_body, self.fingers,
                                                       physicsClientId=w.client)))

    def pad_forces(self) -> tuple[float, float]:
        """Normal contact force (N) on the left and right pad from bodies other than the arm."""
        left, right = self._pad_contacts()
        return float(sum(left.values())), float(sum(right.values()))

    def _pad_contacts(self) -> tuple[dict[int, float], dict[int, float]]:
        """Per pad: body id -> normal force (N) of the bodies other than the arm touching it."""
        w = self.world
        out = []
        for j in self.fingers:
            d: dict[int, float] = {}
            for c in p.getContactPoints(bodyA=w.arm_body, linkIndexA=j, physicsClientId=w.client):
                if c[2] != w.arm_body:
                    d[c[2]] = d.get(c[2], 0.0) + c[9]
            out.append(d)
        return out[0], out[1]

    # --- the motor and the mechanism, every physics step ----------------------------------------
    def _command_motors(self) -> None:
        w = self.world
        half = self.s / 2.0
        f = self.options.mechanism_force
        # pybullet's position motors settle short of their target under a contact load (and by
        # different amounts under the two pads' unequal loads); an integral term per finger
        # makes both reach s / 2, as the rigid rack and pinion does
        q = [st[0] for st in p.getJointStates(w.arm_body, self.fingers, physicsClientId=w.client)]
        self.trim = [float(np.clip(t + 0.3 * (half - qi), -1e-3, 1e-3)) for t, qi in zip(self.trim, q)]
        p.setJointMotorControlArray(w.arm_body, self.fingers, p.POSITION_CONTROL,
                                    targetPositions=[half + self.trim[0], half + self.trim[1]],
                                    targetVelocities=[self.s_rate / 2.0] * 2, forces=[f, f],
                                    positionGains=[0.8, 0.8], velocityGains=[1.0, 1.0],
                                    physicsClientId=w.client)

    def _drive(self, dt: float) -> None:
        """Advance the motor position towards the target at the speed limit, force-limited: the
        load is regulated at the grip force through the pads' compliance (per-finger load rises
        by k_pad / 2 per metre of closing)."""
        step = self.speed * dt
        gap = self.target - self.s
        closing = gap < 0.0
        left, right = self._pad_contacts()
        self.pads = (left, right)
        self.load = 0.5 * (sum(left.values()) + sum(right.values()))
        ds = float(np.clip(gap, -step, step))
        if closing and self.load > 0.05 * self.force:
            # in contact: move so that the load approaches the grip force, never faster than
            # the speed limit and never past the target
            ds_force = self.options.force_gain * 2.0 * (self.load - self.force) / self.k_pad
            ds = float(np.clip(ds_force, -step, step))
            ds = max(ds, gap)
        if self.held is not None and closing:
            # squeezing a part it holds, the motor is stalled at its current limit with the pads
            # sunk `max_sink_mm` into the part (the gel's travel before its backing): pybullet's
            # reading of the pad forces is too erratic on a light held part to regulate on
            ds = float(np.clip(self.s_min - self.s, -step, step))
        s_new = float(np.clip(self.s + ds, 0.0, self.stroke))
        self.s_rate = (s_new - self.s) / dt if dt > 0 else 0.0
        self.s = s_new

    def _control(self, world: SimWorld, dt: float) -> None:
        job = self.job
        if job is not None and job.done:
            self.job = job = None
        if job is not None and world.faults.get("gripper_fault"):
            job.fail(DeviceFault(f"gripper fault: {world.faults['gripper_fault']}", device=self.name))
            self.job = job = None
            self.moving = False
            self.target, self.s_rate = self.s, 0.0  # a faulted Hand-E stops where it is
        if job is not None and self.latency_left > 0.0:
            self.latency_left -= dt
            self.s_rate = 0.0
        else:
            self._drive(dt)
            self._watch(job, world, dt)
        self._friction_hold(dt)
        self._command_motors()

    def _watch(self, job: Job | None, world: SimWorld, dt: float) -> None:
        """Object detection and job completion (Hand-E gOBJ), and a held part lost later."""
        tol = self.cfg.detect_tolerance_mm / 1000.0
        width = self.width_true()
        # opening speed from the smoothed width: the finger servos jitter by microns step to step
        # against a held part, which a joint-velocity test would read as moving
        prev = self.width_f
        self.width_f = width if prev is None else prev + 0.2 * (width - prev)
        v = 0.0 if prev is None or dt <= 0 else abs(self.width_f - prev) / dt
        short = abs(self.target - width) > tol
        if job is None:
            if self.object_detected and self.load < LOST_LOAD * self.force and not short:
                self.object_detected = False  # ran on to the target: the part is gone
            return
        self.moving = True
        # a part the pads already hold has stopped the fingers (gOBJ), whatever pybullet's split
        # of the squeeze between the pads reads
        loaded = self.load >= CONTACT_LOAD * self.force or self.held is not None
        # the motor of a part the pads hold has stopped once it reached its squeeze position:
        # that is the stall, whatever the finger servos' jitter against the part (on the scene's
        # cube the smoothed width kept moving > 2 mm/s and the grasp never completed)
        motor_stopped = self.held is not None and abs(self.s - self.s_min) < 1e-7
        if short and loaded and (v < STALL_SPEED or motor_stopped):
            self.stalled_for += dt
        else:
            self.stalled_for = 0.0
        if self.stalled_for > STALL_TIME:
            # stopped on an object: keep squeezing with the grip force where it is; the part is
            # at rest between the pads, so static friction holds it from now on
            if self.held is None:
                left, right = getattr(self, "pads", ({}, {}))
                both = [b for b in left if b in right and b not in world.attached
                        and p.getDynamicsInfo(b, -1, physicsClientId=world.client)[0] > 0.0]
                if len(both) == 1:
                    self._attach(both[0])
            self.object_detected = True
            self.moving = False
            self.job = None
            job.succeed(self.state())
        elif not short and self.s == self.target and v < STALL_SPEED * 5:
            self.moving = False
            self.object_detected = False
            self.job = None
            job.succeed(self.state())

    # --- static friction between the pads and a squeezed part -----------------------------------
    def friction_capacity(self, body: int) -> float:
        """Tangential force (N) the two pads can transmit to `body` before it slips: 2 mu F,
        with pybullet's combined friction (product of the two surfaces')."""
        w = self.world
        mu = self.cfg.finger_friction * p.getDynamicsInfo(body, -1, physicsClientId=w.client)[1]
        # squeezing a part it holds, the motor is at its current limit: the squeeze is the grip
        # force (pybullet's reading of the pads jumps from step to step)
        squeeze = self.force if (self.held == body and not self._opening()) else self.load
        return 2.0 * mu * squeeze

    def _opening(self) -> bool:
        return self.target > self.s + 1e-5

    def _friction_hold(self, dt: float) -> None:
        """Stick-slip friction of the grasp. pybullet's contacts cannot hold a light part
        squeezed by a force hundreds of times its weight (a 28 g cube at 60 N creeps, jitters and
        is pushed through by the pads), so static friction is a fixed constraint, as the suction
        cup's hold: once both pads squeeze the same dynamic body at the grip force and it is at
        rest in the hand, it sticks (frictionless pads then only push; the constraint is the
        friction). Its reaction is the load on the grasp; a load in the pads' plane above the
        friction capacity 2 mu F for more than a step makes the part slip (constraint removed,
        contact friction acts by physics); it sticks again, at its new pose in the hand, once it
        has stopped sliding. The squeeze gone for `RELEASE_TIME` (opening) lets it go."""
        w = self.world
        left, right = getattr(self, "pads", ({}, {}))
        squeezed = [b for b in left if b in right and b not in w.attached
                    and p.getDynamicsInfo(b, -1, physicsClientId=w.client)[0] > 0.0]
        for b in set(left) | set(right):
            if b not in self.first_touch and b != self.held:
                self.first_touch[b] = self._orientation_in_palm(b)
        gripping = self.load >= LOST_LOAD * self.force or not self._opening()
        if self.held is not None:
            # the pads let go (opening, or the part pulled out) when the squeeze is gone for a
            # few steps; one step without a contact point is solver noise, not a release
            if (self.held not in left and self.held not in right) or not gripping:
                self.open_for += dt
                if self.open_for > RELEASE_TIME:
                    self._release_hold()
                return
            self.open_for = 0.0
            cap = self.friction_capacity(self.held)
            f = np.asarray(p.getConstraintState(self.hold_constraint, physicsClientId=w.client),
                           dtype=float)
            # the load friction has to carry: the force in the pads' plane (the closing-axis
            # component is the pads' own squeeze, carried by the mechanism) plus the moment
            # about the closing axis over the pad's half width
            n = w.link_pose(self.palm)[:3, 1]              # closing axis (tool y) in the world
            tangential = f[:3] - n * float(n @ f[:3])
            load = float(np.linalg.norm(tangential) + abs(float(n @ f[3:6])) / PAD_HALF_WIDTH)
            # the solver's reaction alternates step to step: compare a short average
            # (while it still rests on its support, that carries its weight, not the grasp)
            self.grasp_load += 0.3 * ((0.0 if self.support else load) - self.grasp_load)
            self.slip_for = self.slip_for + dt if self.grasp_load > cap else 0.0
            if self.slip_for > 1.5 * dt:
                self._release_hold()
                self.slips += 1
            else:
                p.changeConstraint(self.hold_constraint, maxForce=max(2.0 * cap, 1.0),
                                   physicsClientId=w.client)
        elif (self.load >= CONTACT_LOAD * self.force and len(squeezed) == 1 and self._still()
              and self._sliding_speed(squeezed[0]) < STICK_SPEED):
            self._attach(squeezed[0])

    def _supports(self, body: int) -> set[int]:
        """The bodies `body` rests on as it sticks: beneath it (the normal from the other body to
        it within 60 deg of up) and touching it or within `SUPPORT_GAP`. Not only the bodies with
        a contact point at that step: a part on the table is often a fraction of a millimetre
        above it at the step it sticks (0.03-0.15 mm on the sort-and-pack cell's stairs), and the
        step after it touches the table again."""
        w = self.world
        up = np.array([0.0, 0.0, 1.0])    # the world's gravity is along -z (SimWorld)
        out = set()
        for i in range(p.getNumBodies(physicsClientId=w.client)):
            b = p.getBodyUniqueId(i, physicsClientId=w.client)
            if b in (body, w.arm_body):
                continue
            pts = p.getClosestPoints(body, b, SUPPORT_GAP, physicsClientId=w.client)
            if any(float(np.dot(c[7], up)) > SUPPORT_COS for c in pts):
                out.add(b)
        return out

    def _after_step(self, world: SimWorld, dt: float) -> None:
        # a part pressed into something (a jam on a box rim) is left to the constraint, so that
        # the contact force reaches the arm's F/T sensor instead of the part tunnelling; the
        # support it rested on when it stuck counts until the part is `SUPPORT_KEEP` from it
        if self.held is None:
            return
        if self.support:
            self.support = {b for b in self.support
                            if p.getClosestPoints(self.held, b, SUPPORT_KEEP, physicsClientId=world.client)}
        if not any(c[2] != world.arm_body and c[2] not in self.support and c[8] < 0.0
                   for c in p.getContactPoints(bodyA=self.held, physicsClientId=world.client)):
            self._snap()

    def _sliding_speed(self, body: int) -> float:
        """Speed (m/s) of `body` relative to the palm."""
        t, v, om = self._palm_com()
        pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=self.world.client)
        vb, _ = p.getBaseVelocity(body, physicsClientId=self.world.client)
        return float(np.linalg.norm(np.asarray(vb) - v - np.cross(om, np.asarray(pos) - t[:3, 3])))

    def _still(self) -> bool:
        w = self.world
        states = p.getJointStates(w.arm_body, self.fingers, physicsClientId=w.client)
        return abs(states[0][1]) + abs(states[1][1]) < STALL_SPEED

    def _attach(self, body: int) -> None:
        from scipy.spatial.transform import Rotation

        w = self.world
        width = self._centre_between_pads(body)
        self.s_min = 0.0
        if width is not None and width > 0.0:
            sink = min(self.force / self.k_pad, self.options.max_sink_mm * 1e-3)
            self.s_min = float(np.clip(width - 2.0 * self.options.max_sink_mm * 1e-3, 0.0, self.stroke))
            self.s = float(np.clip(max(self.s, width - 2.0 * sink), 0.0, self.stroke))
        # constraint frames are relative to the links' centre-of-mass frames
        t_com = self._palm_com()[0]
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=w.client)
        t_b = np.eye(4)
        t_b[:3, :3] = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        t_b[:3, 3] = pos
        rel = np.linalg.inv(t_com) @ t_b
        self.hold_rel = rel
        w.gripper_squeeze_n = self.force      # what the pads squeeze a held part with (sim.tactile)
        self.hold_constraint = p.createConstraint(
            w.arm_body, self.palm, body, -1, p.JOINT_FIXED, [0, 0, 0],
            parentFramePosition=rel[:3, 3].tolist(), childFramePosition=[0, 0, 0],
            parentFrameOrientation=Rotation.from_matrix(rel[:3, :3]).as_quat().tolist(),
            childFrameOrientation=[0, 0, 0, 1], physicsClientId=w.client)
        p.changeConstraint(self.hold_constraint, maxForce=max(2.0 * self.friction_capacity(body), 1.0),
                           physicsClientId=w.client)
        self.held, self.slip_for, self.grasp_load = body, 0.0, 0.0
        self.support = self._supports(body)
        w.attached[body] = self.hold_constraint
        # while the part sticks, the constraint is the pads' friction: the contacts only push
        for j in self.fingers:
            p.changeDynamics(w.arm_body, j, lateralFriction=0.0, physicsClientId=w.client)

    def _palm_com(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World <- palm centre-of-mass frame (4x4), its linear and angular velocity."""
        w = self.world
        ls = p.getLinkState(w.arm_body, self.palm, computeLinkVelocity=1, computeForwardKinematics=1,
                            physicsClientId=w.client)
        t = np.eye(4)
        t[:3, :3] = np.array(p.getMatrixFromQuaternion(ls[1])).reshape(3, 3)
        t[:3, 3] = ls[0]
        return t, np.asarray(ls[6]), np.asarray(ls[7])

    def _snap(self) -> None:
        """Put the stuck part back at its pose in the hand. pybullet's penetration recovery
        (split impulse) of the pads' contacts acts outside the constraint solver and walks a
        light part off its constrained pose (0.5 mm per step on a 28 g cube), so the stuck part
        is kept where static friction holds it, moving with the palm."""
        w = self.world
        t, v, om = self._palm_com()
        m = t @ self.hold_rel
        from scipy.spatial.transform import Rotation

        p.resetBasePositionAndOrientation(self.held, m[:3, 3].tolist(),
                                          Rotation.from_matrix(m[:3, :3]).as_quat().tolist(),
                                          physicsClientId=w.client)
        r = m[:3, 3] - t[:3, 3]
        p.resetBaseVelocity(self.held, (v + np.cross(om, r)).tolist(), om.tolist(),
                            physicsClientId=w.client)

    def _centre_between_pads(self, body: int) -> float | None:
        """Seat a squeezed part as two flat, parallel, equally stiff pads do: a flat face of the
        part pressed by a pad ends flush with it (the squeeze's torque turns it), and the part
        ends centred between the pads (equal forces, equal sinking). pybullet's soft contacts
        settle neither (a cube stuck 0.6 deg off flush and 0.5 mm off centre, with 40 N on one
        pad and 80 N on the other), so before the part sticks it is turned flush (only when a
        pad touches a flat patch of it: a cylinder's line contact is left as it is) and moved
        along the closing axis to the middle. Its rotation about the closing axis, which the pads
        do not constrain, is kept."""
        w = self.world
        n = w.link_pose(self.palm)[:3, 1]        # closing axis, towards the left finger
        mid = float(n @ w.link_pose(self.palm)[:3, 3])
        faces = []
        for j in self.fingers:
            pts = np.array([c[6] for c in p.getContactPoints(bodyA=w.arm_body, linkIndexA=j, bodyB=body,
                                                                physicsClientId=w.client)])
            faces.append(pts)
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=w.client)
        pos = np.asarray(pos, dtype=float)
        rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        normals = []
        for sign, pts in zip((1.0, -1.0), faces):
            if len(pts) >= 3:
                c = pts - pts.mean(axis=0)
                _, sv, vt = np.linalg.svd(c)
                if sv[1] > 1e-3 * math.sqrt(len(pts)):     # a patch, not a line of contact
                    nf = vt[2] if vt[2] @ n * sign > 0 else -vt[2]
                    normals.append(sign * nf)
        if normals:
            nf = np.mean(normals, axis=0)
            nf /= np.linalg.norm(nf)
            axis = np.cross(nf, n)
            ang = math.asin(min(1.0, float(np.linalg.norm(axis))))
            if ang > 1e-5 and ang < math.radians(10.0):
                from scipy.spatial.transform import Rotation

                r = Rotation.from_rotvec(axis / np.linalg.norm(axis) * ang).as_matrix()
                rot = r @ rot
                faces = [(r @ (pts - pos).T).T + pos if len(pts) else pts for pts in faces]
        # a squeeze (forces along n) has no moment about n: undo what the solver turned about it
        # since the part was first touched
        r0 = self.first_touch.get(body)
        if r0 is not None and not normals:
            # no flat patch (a cylinder on two line contacts): the pad pushing it before the other
            # arrives tips it over on the table (measured: 30.8 mm between the pads for a 30.2 mm
            # cylinder, the gel touching only its lower edge). Two parallel pads squeezing a
            # tilted cylinder (top on one, bottom on the other) form a couple that rights it:
            # undo the tilt since first touch, keep its turn about the approach axis
            t_palm = self._palm_com()[0][:3, :3]
            r_d = (t_palm.T @ rot) @ r0.T                # rotation since first touch, palm frame
            a_p = t_palm.T @ w.link_pose(self.palm)[:3, 2]   # approach axis, palm frame
            from scipy.spatial.transform import Rotation

            keep = Rotation.from_rotvec(_twist(r_d, a_p) * a_p).as_matrix()
            swing = keep @ r_d.T                         # palm frame: removes the tilt
            if Rotation.from_matrix(swing).magnitude() < math.radians(10.0):
                r = t_palm @ swing @ t_palm.T
                rot = r @ rot
                faces = [(r @ (pts - pos).T).T + pos if len(pts) else pts for pts in faces]
        if r0 is not None:
            t_palm = self._palm_com()[0][:3, :3]
            r_d = (t_palm.T @ rot) @ r0.T                # rotation since first touch, palm frame
            n_p = t_palm.T @ n
            twist = _twist(r_d, n_p)
            if abs(twist) < TWIST_UNDO_MAX:
                from scipy.spatial.transform import Rotation

                r = Rotation.from_rotvec(-twist * n).as_matrix()
                rot = r @ rot
                faces = [(r @ (pts - pos).T).T + pos if len(pts) else pts for pts in faces]
        width = None
        if len(faces[0]) and len(faces[1]):
            part_mid = 0.5 * (float(np.mean(faces[0] @ n)) + float(np.mean(faces[1] @ n)))
            width = float(np.mean(faces[0] @ n)) - float(np.mean(faces[1] @ n))
            pos = pos - (part_mid - mid) * n
        from scipy.spatial.transform import Rotation

        p.resetBasePositionAndOrientation(body, pos.tolist(), Rotation.from_matrix(rot).as_quat().tolist(),
                                          physicsClientId=w.client)
        return width

    def _orientation_in_palm(self, body: int) -> np.ndarray:
        orn = p.getBasePositionAndOrientation(body, physicsClientId=self.world.client)[1]
        rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return self._palm_com()[0][:3, :3].T @ rot

    def _release_hold(self) -> None:
        w = self.world
        if self.hold_constraint is not None:
            p.removeConstraint(self.hold_constraint, physicsClientId=w.client)
        w.gripper_squeeze_n = None
        if self.held is not None:
            w.attached.pop(self.held, None)
            for j in self.fingers:  # sliding (or released): contact friction again
                p.changeDynamics(w.arm_body, j, lateralFriction=self.cfg.finger_friction,
                                 physicsClientId=w.client)
        self.held, self.hold_constraint, self.slip_for, self.open_for = None, None, 0.0, 0.0

    # --- interface ------------------------------------------------------------------------------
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
        self.target = float(min(width, self.stroke))
        self.speed = float(np.clip(speed, self.cfg.min_speed, self.cfg.max_speed))
        self.force = float(np.clip(force, self.cfg.min_force, self.cfg.max_force))
        self.latency_left = self.cfg.command_latency_s
        self.stalled_for = 0.0
        if self.target > self.width_true():
            self.first_touch.clear()  # opening: the next squeeze starts afresh
        self.object_detected = False
        job = Job(desc, device=self.name)
        job._on_cancel = self._stop
        self.job = job
        return job

    def _stop(self) -> None:
        # a cancelled move stops where the fingers are, still holding what they hold
        self.target = self.s
        self.s_rate = 0.0
        self.job, self.moving = None, False

    def close(self) -> None:
        if self.job is not None and not self.job.done:
            self.job.cancel()
        super().close()

    def state(self) -> GripperState:
        noise = self.cfg.width_noise_mm / 1000.0 * float(self.rng.standard_normal())
        fault = self.world.faults.get("gripper_fault")
        return GripperState(width=max(0.0, self.width_true() + noise),
                            object_detected=self.object_detected, moving=self.moving,
                            fault=str(fault) if fault else None, stamp=self.world.time)

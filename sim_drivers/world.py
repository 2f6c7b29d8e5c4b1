"""The one pybullet world every simulated device of a cell lives on.

- One `p.DIRECT` client (never GUI), gravity, a fixed physics step of 1/physics_hz.
- Registered with the `SimClock` (`clock.add_stepper(world.step)`): each executive tick advances
  physics by the tick period. Sub-steps are counted against simulated time, so a tick period that
  is not a multiple of the physics step (50 Hz ticks on 240 Hz physics) does not drift.
- Per-substep controllers (`add_controller(fn)`, fn(world, dt_phys)) run BEFORE every
  `p.stepSimulation`: guarded moves, force control, bellows spring, suction hold checks, powder
  removal. Monitors (`add_monitor`) run AFTER it: sensor sampling (F/T), safety checks.
- `world.rng` is the only source of randomness; devices take child generators from it
  (`world.child_rng(name)`) so a seed repeats a run exactly.
- `world.faults` is a plain dict tests and fault campaigns write to; devices read their keys
  (documented in docs/simcell.md).

Adapters obtain the world with `world_from_resources(resources)`, which is
`resources.shared("sim_world", lambda: SimWorld(...))` on the cell config's `world` section.
The scene (table, bins, stations, parts) is built by `sim_drivers.scene.build_scene(world, scene)`
when that module exists; its return value is `world.scene`.
"""
from __future__ import annotations

import importlib
import math
import zlib
from typing import Any, Callable

import numpy as np
import pybullet as p

from .robots import Kinematics, chain, transform
from .robots.urdf import (GripperToolGeometry, SuctionToolGeometry, gripper_tcp_offset,
                          suction_tcp_offset, urdf_path)
from .world_config import GripperTool, SuctionTool, WorldConfig

Controller = Callable[["SimWorld", float], None]


def tool_geometry(tool: SuctionTool | GripperTool) -> SuctionToolGeometry | GripperToolGeometry:
    if isinstance(tool, SuctionTool):
        return SuctionToolGeometry(tube_length=tool.tube_length_mm / 1000.0,
                                   cup_radius=tool.cup_diameter_mm / 2000.0,
                                   bellows_stroke=tool.bellows_stroke_mm / 1000.0)
    return GripperToolGeometry(stroke=tool.stroke_mm / 1000.0,
                               finger_friction=tool.finger_friction)


# pybullet's default contact-breaking threshold (m): how far two bodies' bounding boxes grow
PYBULLET_CONTACT_BREAKING_THRESHOLD_M = 0.02

class SimWorld:
    """pybullet world with one arm (+ tool) and whatever the scene adds."""

    def __init__(self, config: WorldConfig | dict | None, clock: Any, seed: int = 0,
                 stations: dict | None = None):
        if not isinstance(config, WorldConfig):
            config = WorldConfig.model_validate(config or {})
        self.config = config
        self.clock = clock
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.physics_hz = float(config.physics_hz)
        self.dt_phys = 1.0 / self.physics_hz
        self.time = 0.0
        self.substeps = 0
        self.faults: dict[str, Any] = {}
        self.bodies: dict[str, int] = {}
        self.attached: dict[int, int] = {}  # held body id -> constraint id (suction/gripper)
        self.safety: Any = None  # the cell's safety section, set by the arm adapter
        # named station poses ({position, rpy_deg}); world_from_resources fills them from the cell
        # config, the scene may add/replace its own (where it actually built the stations)
        self.stations: dict[str, dict] = {}
        self.io_inputs: dict[str, bool] = {}  # sim.io inputs (simulator side drives them)
        self.io_outputs: dict[str, bool] = {}
        self._controllers: list[Controller] = []
        self._monitors: list[Controller] = []
        # what substep runs: snapshots taken when the lists change (a callback may remove itself)
        self._run_controllers: tuple[Controller, ...] = ()
        self._run_monitors: tuple[Controller, ...] = ()
        self._closed = False
        self._servo_args: tuple[list, list, list] | None = None
        self._sent_targets: bytes | None = None  # the last servo setpoint sent (set_joint_targets)

        self.client = p.connect(p.DIRECT)
        cid = self.client
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0, 0, config.gravity, physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=self.dt_phys, numSubSteps=0,
                                    numSolverIterations=config.solver_iterations,
                                    deterministicOverlappingPairs=1, physicsClientId=cid)
        # Bullet keeps the contact-breaking threshold in a process-wide global, not per client:
        # every world sets its own (pybullet's default unless configured) and close() puts the
        # default back, so one world's setting never leaks into the next (tests, planning clients)
        self._breaking_threshold = (config.contact_breaking_threshold_m
                                    if config.contact_breaking_threshold_m is not None
                                    else PYBULLET_CONTACT_BREAKING_THRESHOLD_M)
        p.setPhysicsEngineParameter(contactBreakingThreshold=self._breaking_threshold,
                                    physicsClientId=cid)
        floor = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        self.bodies["floor"] = p.createMultiBody(0, floor, basePosition=(0, 0, config.floor_z),
                                                 physicsClientId=cid)
        for name, st in (stations or {}).items():
            self.stations[name] = st.model_dump() if hasattr(st, "model_dump") else dict(st)
        self._load_arm()
        self.scene = self._build_scene()
        self.sleep_static_bodies()
        self._t0 = clock.now() if clock is not None else 0.0
        if clock is not None:
            clock.add_stepper(self.step)

    # --- construction -------------------------------------------------------------------------
    def _load_arm(self) -> None:
        arm = self.config.arm
        self.arm_model = arm.model
        self.spec = chain(arm.model)
        self.tool_config = arm.tool
        self.tool_geometry = tool_geometry(arm.tool)
        path = urdf_path(arm.model, self.tool_geometry)
        base_q = p.getQuaternionFromEuler([math.radians(a) for a in arm.base.rpy_deg])
        self.base_matrix = transform(arm.base.position,
                                     [math.radians(a) for a in arm.base.rpy_deg])
        self.arm_body = p.loadURDF(str(path), basePosition=arm.base.position,
                                   baseOrientation=base_q, useFixedBase=True,
                                   flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=self.client)
        self.bodies["arm"] = self.arm_body
        self.joint_ids: dict[str, int] = {}
        self.link_ids: dict[str, int] = {}
        for j in range(p.getNumJoints(self.arm_body, physicsClientId=self.client)):
            info = p.getJointInfo(self.arm_body, j, physicsClientId=self.client)
            self.joint_ids[info[1].decode()] = j
            self.link_ids[info[12].decode()] = j
        self.arm_joints = [self.joint_ids[j.name] for j in self.spec.joints]
        self.tool_link = self.link_ids["tcp"]
        self.ft_joint = self.joint_ids["ft_joint"]
        p.enableJointForceTorqueSensor(self.arm_body, self.ft_joint, True,
                                       physicsClientId=self.client)
        if isinstance(self.tool_geometry, SuctionToolGeometry):
            tcp_offset = suction_tcp_offset(self.tool_geometry)
            self.cup_joint = self.joint_ids["cup_joint"]
            self.cup_link = self.link_ids["cup"]
            self.finger_links: set[int] = set()
            # the bellows is a spring applied by torque each step: free the default motor
            p.setJointMotorControl2(self.arm_body, self.cup_joint, p.VELOCITY_CONTROL, force=0,
                                    physicsClientId=self.client)
            self.add_controller(self._bellows)
        else:
            tcp_offset = gripper_tcp_offset(self.tool_geometry)
            self.cup_joint = None
            self.cup_link = None
            self.finger_links = {self.link_ids["finger_left"], self.link_ids["finger_right"]}
        self.tool_matrix = transform((0.0, 0.0, tcp_offset))
        self.kinematics = Kinematics(arm.model, tool=self.tool_matrix, base=self.base_matrix)
        home = (np.radians(arm.home_deg) if arm.home_deg is not None
                else np.asarray(self.spec.home, dtype=float))
        self.home = home
        for jid, q in zip(self.arm_joints, home):
            p.resetJointState(self.arm_body, jid, float(q), physicsClientId=self.client)
        # hold the home pose until an arm adapter takes over
        self.set_joint_targets(home, np.zeros(6))

    def _bellows(self, world: "SimWorld", dt: float) -> None:
        """Suction-cup bellows: a linear spring-damper along the cup axis (rest = extended)."""
        tool = self.tool_config
        q, qd = p.getJointState(self.arm_body, self.cup_joint, physicsClientId=self.client)[:2]
        force = -tool.bellows_stiffness * q - tool.bellows_damping * qd
        p.setJointMotorControl2(self.arm_body, self.cup_joint, p.TORQUE_CONTROL, force=force,
                                physicsClientId=self.client)

    def bellows_compression(self) -> float:
        """How far (m) the cup is pushed in (0 = free)."""
        if self.cup_joint is None:
            return 0.0
        return -p.getJointState(self.arm_body, self.cup_joint, physicsClientId=self.client)[0]

    def set_joint_targets(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Joint servo setpoint (runs every physics step: the constant lists are built once).
        A setpoint bit-for-bit equal to the last one sent is not sent again (an arm at rest
        repeats it every step): pybullet's motors keep their targets until told otherwise."""
        if isinstance(q, np.ndarray) and isinstance(qd, np.ndarray):
            key = q.tobytes() + qd.tobytes()
            if key == self._sent_targets:
                return
            self._sent_targets = key
        else:
            self._sent_targets = None
        servo = self._servo_args
        if servo is None:
            arm = self.config.arm
            servo = self._servo_args = ([j.effort for j in self.spec.joints],
                                        [arm.position_gain] * 6, [arm.velocity_gain] * 6)
        p.setJointMotorControlArray(
            self.arm_body, self.arm_joints, p.POSITION_CONTROL,
            targetPositions=q.tolist() if isinstance(q, np.ndarray) else [float(v) for v in q],
            targetVelocities=qd.tolist() if isinstance(qd, np.ndarray) else [float(v) for v in qd],
            forces=servo[0], positionGains=servo[1], velocityGains=servo[2],
            physicsClientId=self.client)

    def _build_scene(self) -> Any:
        if self.config.scene is None:
            return None
        try:
            scene_mod = importlib.import_module("sim_drivers.scene")
        except ModuleNotFoundError as e:
            if e.name not in ("sim_drivers.scene",):
                raise  # the scene exists but one of its own imports is missing: say so
            return None
        return scene_mod.build_scene(self, dict(self.config.scene))

    def sleep_static_bodies(self) -> int:
        """Put every fixed body (mass 0, no joints: floor, table, bins, brush rack, flipper walls)
        to sleep, with wake-up off. Returns how many.

        Why: pybullet never lets a multibody sleep unless asked, so a fixed body stays "active" and
        Bullet keeps running the narrow phase between it and every *sleeping* part resting on it
        (a settled pile in a bin: ~0.11 ms of the 0.14 ms physics step, measured). Bullet skips a
        pair only when neither body is active. A fixed body does not move, so skipping its pairs
        with sleeping parts changes nothing: the contact manifolds stay as they were, an active
        body (the arm, a held or falling part) is still tested against it, and a part that is woken
        is tested again in the same step. Call it again after adding fixed bodies."""
        cid = self.client
        n = 0
        for i in range(p.getNumBodies(physicsClientId=cid)):
            b = p.getBodyUniqueId(i, physicsClientId=cid)
            if b == self.arm_body or p.getNumJoints(b, physicsClientId=cid) != 0:
                continue
            if p.getDynamicsInfo(b, -1, physicsClientId=cid)[0] != 0.0:
                continue
            for state in (p.ACTIVATION_STATE_ENABLE_SLEEPING, p.ACTIVATION_STATE_DISABLE_WAKEUP,
                          p.ACTIVATION_STATE_SLEEP):
                p.changeDynamics(b, -1, activationState=state, physicsClientId=cid)
            n += 1
        return n

    # --- randomness ---------------------------------------------------------------------------
    def child_rng(self, name: str) -> np.random.Generator:
        """A generator for one device, derived from the world seed and the device name only, so
        adding a device does not shift the random streams of the others."""
        return np.random.default_rng([self.seed, zlib.crc32(name.encode())])

    # --- stepping -----------------------------------------------------------------------------
    def add_controller(self, fn: Controller) -> None:
        """fn(world, dt_phys) runs before every physics sub-step."""
        self._controllers.append(fn)
        self._run_controllers = tuple(self._controllers)

    def add_monitor(self, fn: Controller) -> None:
        """fn(world, dt_phys) runs after every physics sub-step (sensor sampling, safety)."""
        self._monitors.append(fn)
        self._run_monitors = tuple(self._monitors)

    def remove_controller(self, fn: Controller) -> None:
        if fn in self._controllers:
            self._controllers.remove(fn)
        if fn in self._monitors:
            self._monitors.remove(fn)
        self._run_controllers, self._run_monitors = tuple(self._controllers), tuple(self._monitors)

    def step(self, dt: float) -> None:
        """Advance by dt (s): as many physics sub-steps as keep world.time on the clock."""
        # world.time counts from the world's creation; the clock may have been running before
        target = self.time + dt if self.clock is None else self.clock.now() - self._t0 + dt
        n = int(round((target - self.time) * self.physics_hz))
        for _ in range(max(n, 0)):
            self.substep()

    def substep(self) -> None:
        dt = self.dt_phys
        for fn in self._run_controllers:
            fn(self, dt)
        p.stepSimulation(physicsClientId=self.client)
        self.substeps += 1
        self.time = self.substeps * dt
        for fn in self._run_monitors:
            fn(self, dt)

    # --- queries ------------------------------------------------------------------------------
    def joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        states = p.getJointStates(self.arm_body, self.arm_joints, physicsClientId=self.client)
        return (np.array([s[0] for s in states]), np.array([s[1] for s in states]))

    def link_pose(self, link: int) -> np.ndarray:
        ls = p.getLinkState(self.arm_body, link, computeForwardKinematics=True,
                            physicsClientId=self.client)
        a, b, c, d, e, f, g, h, i = p.getMatrixFromQuaternion(ls[5])
        x, y, z = ls[4]
        # one array from the floats (the suction model asks every physics step while holding)
        return np.array(((a, b, c, x), (d, e, f, y), (g, h, i, z), (0.0, 0.0, 0.0, 1.0)))

    def tcp_pose(self) -> np.ndarray:
        """Measured TCP (4x4, world) from the actual joint positions (rigid tool)."""
        q, _ = self.joint_state()
        return self.kinematics.fk(q)

    def contact_force(self) -> float:
        """Total normal contact force (N) on the arm + tool and on anything it holds, from
        bodies other than those (what a robot's collision detection would feel). A body held
        by suction (world.attached) or squeezed between two gripper fingers is part of the tool:
        its contacts with the tool do not count, its contacts with the rest of the world do."""
        cid, arm = self.client, self.arm_body
        arm_contacts = p.getContactPoints(bodyA=arm, physicsClientId=cid)
        if not self.attached and not self.finger_links:   # the same sum, without the sets
            total = 0.0
            for c in arm_contacts:
                if c[2] != arm:
                    total += c[9]
            return total
        held = set(self.attached)
        if self.finger_links:
            touching: dict[int, set[int]] = {}
            for c in arm_contacts:
                if c[3] in self.finger_links:
                    touching.setdefault(c[2], set()).add(c[3])
            held |= {b for b, links in touching.items() if len(links) >= 2}
        # runs every physics step: the same sums in the same order, with the excluded bodies
        # (the arm and what it holds) in one set
        skip = held | {arm}
        total = 0.0
        for c in arm_contacts:
            if c[2] not in skip:
                total += c[9]
        for body in held:
            for c in p.getContactPoints(bodyA=body, physicsClientId=cid):
                if c[2] not in skip:
                    total += c[9]
        return total

    def body_mass(self, body: int) -> float:
        """Total mass (kg) of a body, all links (includes powder mass the scene sets)."""
        m = p.getDynamicsInfo(body, -1, physicsClientId=self.client)[0]
        for j in range(p.getNumJoints(body, physicsClientId=self.client)):
            m += p.getDynamicsInfo(body, j, physicsClientId=self.client)[0]
        return m

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                if self._breaking_threshold != PYBULLET_CONTACT_BREAKING_THRESHOLD_M:
                    p.setPhysicsEngineParameter(
                        contactBreakingThreshold=PYBULLET_CONTACT_BREAKING_THRESHOLD_M,
                        physicsClientId=self.client)
                p.disconnect(self.client)
            except p.error:
                pass


def _section(obj: Any, key: str) -> Any:
    if obj is None:
        return None
    if isinstance(obj, dict):
        return obj.get(key)
    return getattr(obj, key, None)


def world_from_resources(resources: Any) -> SimWorld:
    """The cell's shared world (created on first use from the cell config's `world` section)."""
    def make() -> SimWorld:
        cfg = resources.config
        world_cfg = _section(cfg, "world")
        if hasattr(world_cfg, "model_dump"):
            world_cfg = world_cfg.model_dump()
        # the run's seed (build_cell: `cell run --seed`, campaigns; it defaults to the cell
        # config's), so that another seed gives another pile
        seed = getattr(resources, "seed", None)
        if seed is None:
            seed = _section(cfg, "seed")
        world = SimWorld(world_cfg or {}, resources.clock, seed=int(seed or 0),
                         stations=_section(cfg, "stations"))
        world.safety = _section(cfg, "safety")
        return world
    return resources.shared("sim_world", make)

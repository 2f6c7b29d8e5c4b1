"""`DensoArm(Arm)`: a Denso RC8 arm (VS060 in chapter 3) over our own b-CAP client.

Session as in DENSO's samples (ShoheiKobata/orin_bcap_python_samples `04_00_Move.py`):
Service_Start, Controller_Connect("", provider, machine, ""), Controller_GetRobot(h, "Arm"),
Robot_Execute TakeArm, Motor [1, 0], ExtSpeed; Robot_Move comp 1 (PTP) / 2 (linear); CurPos and
CurJnt for state; Motor [0, 0], GiveArm, Robot_Release, Controller_Disconnect, Service_Stop.

Design:
- Discrete moves use Robot_Move with option "NEXT" so the call returns at once, and the job polls
  Robot_Execute "MotionComplete" [-1, 1] (0 moving, 1 stopped; taken from a third-party ROS
  script, UNVERIFIED against DENSO's manual: `motion_complete_cmd`/`motion_complete_arg`).
  With `move_next: false` the Move call blocks and the controller's S_EXECUTING keep-alives are
  read until the final reply (in a worker thread, so `poll()` still never blocks).
- Trajectories stream through slave mode (slvChangeMode 0x202 = mode 2 J-type, slvMove every
  8 ms, slvChangeMode 0), per `05_00_slvMove.py` and denso_robot_ros.
- During a stream `state()` makes no b-CAP call: each slvMove reply carries the current position
  (slvRecvFormat `slave_recv_format`, default 4 = P + J: the pose and the joints, so both the
  TCP pose and the joint values come with every cycle), and state() answers from the newest one,
  velocities by differencing successive replies. The tick's CurPos + CurJnt had queued on the
  link between two set-points and made them late at the arm (HIL Localize + Pick). The reply
  layout of format 4 (a VARIANT array [P, J]) is UNVERIFIED against DENSO's manual (the ROS
  driver's receive-format constants only); `slave_recv_format: null` keeps the mode's own reply
  (P or J) and the b-CAP reads.
- Guarded moves and force paths also stream in slave mode (P-type), stepping the set-point each
  cycle and closing the force loop on an attached `ForceTorque` device (`attach_force_sensor`, or
  `force_sensor: <device name>` looked up in `resources.get("devices")`): the RC8 has no force
  input of its own in our cell. The loop is as SimArm's (tare at the start, Z admittance).
- IK/FK are asked of the controller (Robot_Execute "P2J"/"J2P"; command names UNVERIFIED,
  configurable), so the adapter carries no kinematic model that could disagree with the robot.
- Errors: negative HRESULT -> DeviceFault/InvalidCommand carrying the code; timeouts ->
  DeviceTimeout; malformed replies -> ProtocolError; after either the link is reopened on the
  next call (`reconnect: true`): a fresh TCP session, TakeArm and Motor again.
"""
from __future__ import annotations

import collections
import math
import threading
import time
from typing import Literal, Sequence

import numpy as np
from pydantic import Field

from drivers.errors import (DeviceFault, DeviceTimeout, Disconnected, DriverError,
                            InvalidCommand, ProtectiveStop, SafetyLimit)
from drivers.interfaces import Arm, DeviceOptions, ForceTorque
from drivers.job import FailedJob, Job
from drivers.rt import FairRLock, set_other_thread_rt_priority
from drivers.types import ArmState, ContactResult, JointTrajectory, Pose

from . import bcap
from .poses import deg_to_joints, format_pose, joints_to_deg, p_to_pose, pose_to_p


class DensoOptions(DeviceOptions):
    host: str = "192.168.0.1"
    port: int = bcap.DEFAULT_PORT
    timeout_s: float = Field(1.0, gt=0)  # per reply
    exec_timeout_s: float = 120.0     # whole call incl. S_EXECUTING (blocking moves)
    provider: str = "CaoProv.DENSO.VRC"   # "CaoProv.DENSO.VRC9" on an RC9
    machine: str = "localhost"
    robot_name: str = "Arm"
    take_arm: list[int] = [0, 0]      # samples send [0, 0]; the ROS driver [arm_group, 1]
    handle_vt: Literal["I4", "UI4"] = "I4"  # "UI4" as the ROS driver does (which one: unverified)
    euler: str = "xyz"
    base_position: list[float] = Field([0.0, 0.0, 0.0], min_length=3, max_length=3)  # m
    base_rpy_deg: list[float] = Field([0.0, 0.0, 0.0], min_length=3, max_length=3)
    max_joint_speed: float = Field(3.0, gt=0)  # rad/s at ExtSpeed 100 % (datasheet unchecked)
    max_linear_speed: float = Field(1.0, gt=0)    # m/s at ExtSpeed 100 %
    accel_percent: float = 50.0
    move_next: bool = True
    motion_complete_cmd: str = "MotionComplete"
    motion_complete_arg: list[int] = [-1, 1]
    p2j_cmd: str = "P2J"
    j2p_cmd: str = "J2P"
    slave_mode: int = 0x202
    slave_cycle_s: float = Field(0.008, gt=0)
    # slvRecvFormat before a stream: 4 = P + J in every slvMove reply (state() answers from it);
    # None: not sent, the reply is the mode's pose type and state() reads CurPos/CurJnt
    slave_recv_format: int | None = Field(4, ge=0)
    slave_state_max_age_s: float = Field(0.1, gt=0)  # an older slvMove reply: read over b-CAP
    # SCHED_FIFO priority (drivers/rt.py) of the slave-mode stream thread, as ur_rtde's
    # rt_priority; None: the default scheduler. Refused by the OS (no CAP_SYS_NICE): the thread
    # stays as it was and `stream_rt_error` says why
    rt_priority: int | None = Field(None, ge=1, le=99)
    joint_lower_deg: list[float] = Field([-170, -120, 19, -270, -120, -360], min_length=6,
                                         max_length=6)  # placeholders for VS060,
    joint_upper_deg: list[float] = Field([170, 120, 160, 270, 120, 360], min_length=6,
                                         max_length=6)  # check the datasheet
    reconnect: bool = True
    max_contact_force: float = 150.0
    force_sensor: str | None = None   # F/T device name (resources.get("devices")[name])
    # frame of that device's force: "world" (already rotated), or "tool" (a wrist sensor whose
    # axes are the TCP's, e.g. an ATI Net F/T: rotated here by the TCP orientation, which
    # guarded moves and force paths keep constant)
    force_frame: Literal["world", "tool"] = "world"
    guard_accel: float = Field(0.5, gt=0)  # m/s^2 speed ramp of a guarded move (as sim.arm's)
    force_filter_hz: float = Field(20.0, ge=0)  # low-pass on the force in the loops (as sim.arm)
    # HRESULTs meaning "stopped for safety" (collision detection / protective stop). The RC8's own
    # codes were not available to us; the default is the emulator's. UNVERIFIED, configurable.
    protective_stop_codes: list[str] = ["0x83500007"]
    clear_error_cmd: str = "ClearError"   # Controller_Execute command (UNVERIFIED name)
    force_kp: float = 0.004           # m/s per N, Z admittance of force_path
    force_max_speed: float = 0.05     # m/s along Z
    force_contact_fraction: float = 0.2
    force_contact_lost_s: float = 0.3
    force_settle_s: float = 0.2
    settle_timeout_s: float = 1.0     # after a stream: wait this long at most for standstill
    settle_tolerance_rad: float = 1e-4  # joint change per 20 ms that counts as standing still
    settle_samples: int = Field(3, ge=1)  # ... so many samples in a row
    trajectory_tolerance_rad: float = 2e-3


def _rpy_pose(xyz: Sequence[float], rpy_deg: Sequence[float]) -> Pose:
    return Pose.from_xyz_rpy(*xyz, *(math.radians(a) for a in rpy_deg))


class DensoArm(Arm):
    Options = DensoOptions
    VELOCITY_WINDOW_S = 0.04  # state() in a stream: velocities over this much of the replies

    def __init__(self, name: str, options: DensoOptions | None = None, resources=None):
        super().__init__(name)
        self.opt = options or DensoOptions()
        self.resources = resources
        self.base = _rpy_pose(self.opt.base_position, self.opt.base_rpy_deg)
        self.client: bcap.BCAPClient | None = None
        self._h_ctrl = None
        self._h_robot = None
        # one b-CAP request at a time, across threads; with a SCHED_FIFO stream thread, handed
        # over in arrival order (an RLock let the stream re-take it before a waiting tick:
        # drivers/rt.py FairRLock)
        self._io = FairRLock() if self.opt.rt_priority else threading.RLock()
        self._job: Job | None = None
        self._streaming = threading.Event()
        self._force: ForceTorque | None = None
        self._last_q = np.zeros(6)
        self._last_pos = np.zeros(3)
        self._last_stamp = 0.0
        self._pstop = False  # latched when the controller answers with a protective-stop code
        # the newest slvMove reply of a stream (format P + J): (monotonic time, pose, q), and the
        # one before (for velocities); state() answers from it while a stream runs
        self._slave_state: tuple[float, Pose, np.ndarray] | None = None
        self._slave_hist: collections.deque = collections.deque(maxlen=16)
        self._first_reply = threading.Event()
        # every stream's timing, summed up (the HIL tests and bench/hil.py report it; see
        # _SlaveStreamJob): streams, cycles, starved cycles, longest gaps and waits
        self.stream_stats = {"streams": 0, "cycles": 0, "starved_cycles": 0,
                             "max_send_gap_s": 0.0, "max_lock_wait_s": 0.0,
                             "max_outside_s": 0.0, "calls_between_setpoints": {}}
        self.guarded_log: collections.deque = collections.deque(maxlen=20)
        self.slave_state_reads = 0   # state() answered from a slvMove reply
        self.bcap_state_reads = 0    # state() over CurPos + CurJnt
        self.stream_rt_error: str | None = None

    # --- lifecycle -------------------------------------------------------------------------
    def _handle(self, h):
        if self.opt.handle_vt.upper() == "UI4" and isinstance(h, int):
            return bcap.Variant(bcap.VT_UI4, h & 0xFFFFFFFF)
        return h

    def connect(self) -> None:
        with self._io:
            self.client = bcap.BCAPClient(self.opt.host, self.opt.port, self.opt.timeout_s,
                                          self.opt.exec_timeout_s, device=self.name)
            self.client.connect()
            c = self.client
            c.service_start("")
            self._h_ctrl = self._handle(c.controller_connect("", self.opt.provider,
                                                             self.opt.machine, ""))
            self._h_robot = self._handle(c.controller_getrobot(self._h_ctrl,
                                                               self.opt.robot_name, ""))
            # after a reconnect the controller may not have noticed our old session is gone and
            # still hold the arm for it: retry TakeArm for up to one reply timeout
            deadline = time.monotonic() + self.opt.timeout_s
            while True:
                try:
                    c.robot_execute(self._h_robot, "TakeArm", list(self.opt.take_arm))
                    break
                except DeviceFault:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.02)
            c.robot_execute(self._h_robot, "Motor", [1, 0])
            self.connected = True

    def _ensure(self) -> bcap.BCAPClient:
        if self.client is None or not self.client.connected:
            if not self.opt.reconnect or self.client is None:
                raise Disconnected("b-CAP link is closed", device=self.name)
            self.connect()
        return self.client  # type: ignore[return-value]

    def _exec(self, command: str, param=None, timeout: float | None = None):
        if self._streaming.is_set() and threading.current_thread().name != "denso-slave":
            # a call of another thread that queues between two set-points of the stream
            c = self.stream_stats["calls_between_setpoints"]
            c[command] = c.get(command, 0) + 1
        with self._io:
            try:
                return self._ensure().robot_execute(self._h_robot, command, param, timeout)
            except DeviceFault as e:
                raise self._typed(e) from None

    def _typed(self, e: DeviceFault) -> DriverError:
        """A controller error whose code says "protective stop" becomes ProtectiveStop."""
        if str(e.code).upper() in {c.upper() for c in self.opt.protective_stop_codes}:
            self._pstop = True
            return ProtectiveStop(e.message, device=self.name, code=e.code)
        return e

    def close(self) -> None:
        self._streaming.clear()
        if self.client is not None and self.client.connected:
            for fn in (lambda: self.client.robot_halt(self._h_robot, ""),
                       lambda: self.client.robot_execute(self._h_robot, "Motor", [0, 0]),
                       lambda: self.client.robot_execute(self._h_robot, "GiveArm", None),
                       lambda: self.client.robot_release(self._h_robot),
                       lambda: self.client.controller_disconnect(self._h_ctrl),
                       lambda: self.client.service_stop()):
                try:
                    with self._io:
                        fn()
                except DriverError:
                    break  # the link is gone; the controller releases the arm on disconnect
        if self.client is not None:
            self.client.close()
        self.connected = False

    # --- state and kinematics ----------------------------------------------------------------
    def _slave_reply(self, reply) -> None:
        """Keep the position a slvMove reply carries (format P + J; see slave_recv_format)."""
        if not self._uses_replies:
            return
        if not (isinstance(reply, list) and len(reply) >= 2 and isinstance(reply[0], list)
                and isinstance(reply[1], list) and len(reply[0]) >= 6 and len(reply[1]) >= 6):
            raise bcap.ProtocolError(f"slvMove reply is not [P, J] (slvRecvFormat "
                                     f"{self.opt.slave_recv_format}): {reply!r:.80}",
                                     device=self.name)
        pose = self.base @ p_to_pose(reply[0], self.opt.euler)
        self._slave_state = (time.monotonic(), pose, deg_to_joints(reply[1]))
        self._slave_hist.append(self._slave_state)
        self._first_reply.set()

    @property
    def _uses_replies(self) -> bool:
        f = self.opt.slave_recv_format
        return f is not None and (f & 0xF) == 4

    def _state_from_stream(self) -> ArmState | None:
        if not self._streaming.is_set() or not self._uses_replies:
            return None
        if self._slave_state is None and threading.current_thread().name != "denso-slave":
            # the stream is starting: its first reply is a cycle away, CurPos + CurJnt now
            # would queue in front of its first set-points
            self._first_reply.wait(self.opt.slave_state_max_age_s)
        cur = self._slave_state
        if cur is None or time.monotonic() - cur[0] > self.opt.slave_state_max_age_s:
            return None
        t, pose, q = cur
        # velocities over about VELOCITY_WINDOW_S of replies: one cycle's difference is as
        # noisy as the reply times are (and the controller's cycle and ours are not in phase)
        # a copy made in one C call: the stream thread appends meanwhile (iterating the deque
        # itself raised "deque mutated during iteration" in a HIL run)
        hist = tuple(self._slave_hist)
        prev = next((h for h in reversed(hist) if t - h[0] >= self.VELOCITY_WINDOW_S), None)
        if prev is None and len(hist) > 1:
            prev = hist[0]
        if prev is not None and 0 < t - prev[0] < 1.0:
            dt = t - prev[0]
            qd = (q - prev[2]) / dt
            v = float(np.linalg.norm(np.subtract(pose.position, prev[1].position))) / dt
        else:
            qd, v = np.zeros(6), 0.0
        self.slave_state_reads += 1
        return ArmState(pose, tuple(q), tuple(qd), v, self._pstop, t)

    def state(self) -> ArmState:
        """The arm's state: from the newest slvMove reply while a stream runs (no b-CAP call, so
        the tick does not hold the link between two set-points), else CurPos + CurJnt."""
        st = self._state_from_stream()
        if st is not None:
            return st
        self.bcap_state_reads += 1
        p = self._exec("CurPos")
        j = self._exec("CurJnt")
        if not isinstance(p, list) or len(p) < 6 or not isinstance(j, list) or len(j) < 6:
            raise bcap.ProtocolError("CurPos/CurJnt reply is not a list of 6+ values",
                                     device=self.name)
        now = time.monotonic()
        q = deg_to_joints(j)
        pose = self.base @ p_to_pose(p, self.opt.euler)
        pos = np.asarray(pose.position)
        dt = now - self._last_stamp
        # speeds by differencing successive reads (b-CAP has no velocity read-out we verified)
        if 0 < dt < 1.0:
            qd = (q - self._last_q) / dt
            v = float(np.linalg.norm(pos - self._last_pos)) / dt
        else:
            qd, v = np.zeros(6), 0.0
        self._last_q, self._last_pos, self._last_stamp = q, pos, now
        return ArmState(pose, tuple(q), tuple(qd), v, self._pstop, now)

    def forward_kinematics(self, q: Sequence[float]) -> Pose:
        p = self._exec(self.opt.j2p_cmd, joints_to_deg(q))
        return self.base @ p_to_pose(p, self.opt.euler)

    def inverse_kinematics(self, pose: Pose, seed: Sequence[float] | None = None
                           ) -> np.ndarray | None:
        p = pose_to_p(self.base.inverse() @ pose, self.opt.euler) + [-1.0]
        try:
            j = self._exec(self.opt.p2j_cmd, p)
        except DeviceFault:
            return None
        return deg_to_joints(j)

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return (np.radians(self.opt.joint_lower_deg), np.radians(self.opt.joint_upper_deg))

    def joint_speed_limits(self) -> np.ndarray:
        return np.full(6, self.opt.max_joint_speed)

    # --- motions ---------------------------------------------------------------------------
    def _percent(self, speed: float, vmax: float) -> float:
        return float(min(100.0, max(1.0, 100.0 * speed / vmax)))

    def _move(self, description: str, comp: int, pose_str: str, percent: float) -> Job:
        if self._job is not None and not self._job.done:
            self._job.cancel()
        job = _DensoMoveJob(self, description)
        try:
            self._exec("ExtSpeed", [percent, self.opt.accel_percent, self.opt.accel_percent])
            if self.opt.move_next:
                with self._io:
                    try:
                        self._ensure().robot_move(self._h_robot, comp, pose_str, "NEXT")
                    except DeviceFault as e:
                        raise self._typed(e) from None
            else:
                job.start_blocking(comp, pose_str)
        except DriverError as e:
            job.fail(e)
        self._job = job
        return job

    def move_joints(self, q: Sequence[float], speed: float, accel: float) -> Job:
        lo, hi = self.joint_limits()
        qa = np.asarray(q, dtype=float)
        if np.any(qa < lo) or np.any(qa > hi):
            return FailedJob("move_joints", InvalidCommand(
                f"joint target {np.round(qa, 3).tolist()} outside the limits"), self.name)
        return self._move("move_joints", 1, format_pose("J", joints_to_deg(qa)),
                          self._percent(speed, self.opt.max_joint_speed))

    def move_linear(self, pose: Pose, speed: float, accel: float) -> Job:
        p = pose_to_p(self.base.inverse() @ pose, self.opt.euler)
        return self._move("move_linear", 2, format_pose("P", p, -1),
                          self._percent(speed, self.opt.max_linear_speed))

    def execute_trajectory(self, trajectory: JointTrajectory) -> Job:
        lo, hi = self.joint_limits()
        pos = np.asarray(trajectory.positions, dtype=float)
        if np.any(pos < lo) or np.any(pos > hi):
            return FailedJob("execute_trajectory", InvalidCommand(
                "trajectory breaks a joint limit"), self.name)

        def setpoints():
            t = 0.0
            while t < trajectory.duration:
                t += self.opt.slave_cycle_s
                yield joints_to_deg(trajectory.sample(t)), None

        final = pos[-1]

        def finish() -> ArmState:
            st = self.state()
            err = float(np.max(np.abs(np.asarray(st.joint_positions) - final)))
            if err > self.opt.trajectory_tolerance_rad:
                raise DeviceTimeout(f"trajectory end not reached: {err:.4f} rad off after "
                                    f"{self.opt.settle_timeout_s:.1f} s", device=self.name)
            return st

        return self._stream("execute_trajectory", setpoints(), joint_mode=True, finish=finish)

    def attach_force_sensor(self, ft: ForceTorque) -> None:
        """The F/T device whose readings stop a guarded move (world-frame force expected)."""
        self._force = ft

    def guarded_move(self, direction: Sequence[float], speed: float, max_distance: float,
                     force_threshold: float) -> Job:
        if self._force_source() is None:
            return FailedJob("guarded_move", InvalidCommand(
                "guarded_move on the Denso arm needs a force sensor: set options.force_sensor "
                "or call attach_force_sensor(ft) (the RC8 has no force input in this cell)"),
                self.name)
        d = np.asarray(direction, dtype=float)
        if np.linalg.norm(d) < 1e-9:
            return FailedJob("guarded_move", InvalidCommand("zero direction"), self.name)
        d = d / np.linalg.norm(d)
        start = self.state().tcp_pose
        ft = self._force
        force = self._world_force(start)
        bias = force(ft.wrench())  # tare at the start, as SimArm does
        result: dict = {}

        def setpoints():
            s = v = 0.0
            dt = self.opt.slave_cycle_s
            alpha = self._filter_alpha()
            f_along = 0.0
            while s < max_distance:
                w = ft.wrench()
                # low-passed like sim.arm's force loop: one jerk of the tool is not a contact
                f_along += alpha * (-float(np.dot(force(w) - bias, d)) - f_along)
                if f_along > self.opt.max_contact_force:
                    raise ProtectiveStop(f"contact force {f_along:.0f} N above the limit")
                if f_along >= force_threshold:
                    result["contact"] = (True, w, s)
                    result["f"] = f_along
                    return
                # ramp up to speed: a step in velocity shakes the tool, and the wrist sensor
                # reads the shake as a contact
                v = min(speed, v + self.opt.guard_accel * dt)
                s = min(max_distance, s + v * dt)
                target = self.base.inverse() @ start.translated(*(d * s))
                yield pose_to_p(target, self.opt.euler) + [-1.0], s
            result["contact"] = (False, ft.wrench(), s)

        def finish() -> ContactResult:
            contact, w, s_cmd = result.get("contact", (False, ft.wrench(), 0.0))
            pose = self.state().tcp_pose
            travelled = float(np.dot(np.subtract(pose.position, start.position), d))
            # what each guarded move ended with (diagnosis of early contacts in the HIL tests)
            self.guarded_log.append({"contact": contact, "commanded_m": round(s_cmd, 4),
                                     "travelled_m": round(travelled, 4),
                                     "max_distance_m": max_distance,
                                     "force_n": round(result.get("f", 0.0), 2),
                                     "threshold_n": force_threshold})
            return ContactResult(contact, pose, w, travelled)

        return self._stream("guarded_move", setpoints(), joint_mode=False, finish=finish)

    def force_path(self, waypoints_xy: np.ndarray, normal_force: float, speed: float,
                   time_limit: float, max_depth: float = 0.02) -> Job:
        """Hybrid force/position brushing in slave mode: XY set-points follow the path at
        `speed`, Z is an admittance on the F/T reading (the RC8 has no force control of its
        own in this cell), one slvMove per 8 ms cycle."""
        ft = self._force_source()
        wp = np.asarray(waypoints_xy, dtype=float).reshape(-1, 2)
        if ft is None:
            return FailedJob("force_path", InvalidCommand(
                "force_path on the Denso arm needs a force sensor: set options.force_sensor "
                "or call attach_force_sensor(ft)"), self.name)
        if len(wp) == 0:
            return FailedJob("force_path", InvalidCommand("force path without waypoints"),
                             self.name)
        if normal_force > self.opt.max_contact_force:
            return FailedJob("force_path", SafetyLimit(
                f"normal force {normal_force} N above the limit {self.opt.max_contact_force} N"),
                self.name)
        start = self.state().tcp_pose
        pts = np.vstack([start.position[:2], wp])
        cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        force = self._world_force(start)
        bias = force(ft.wrench())
        dt, o = self.opt.slave_cycle_s, self.opt
        stats = {"f": [], "contact": 0, "n": 0, "s": 0.0, "t": 0.0}

        def setpoints():
            z0 = z = start.position[2]
            s = t = 0.0
            lost = 0.0
            alpha = self._filter_alpha()
            f = None
            while s < cum[-1] and t < time_limit:
                # pressing force: the surface pushes the tool up (+Z), i.e. -F . (0, 0, -1)
                raw = float((force(ft.wrench()) - bias)[2])
                f = raw if f is None else f + alpha * (raw - f)
                if f > o.max_contact_force:
                    raise ProtectiveStop(f"contact force {f:.0f} N above the limit")
                in_contact = f > o.force_contact_fraction * normal_force
                lost = 0.0 if in_contact or t < o.force_settle_s else lost + dt
                if lost > o.force_contact_lost_s:
                    raise DeviceFault(f"force path lost contact for {lost:.2f} s")
                vz = float(np.clip(o.force_kp * (normal_force - f), -o.force_max_speed,
                                   o.force_max_speed))
                z -= vz * dt
                if z0 - z > max_depth:
                    raise InvalidCommand(f"force path went {z0 - z:.3f} m below its start "
                                         f"(max_depth {max_depth})")
                if t >= o.force_settle_s:  # press first, then travel
                    s = min(cum[-1], s + speed * dt)
                i = min(int(np.searchsorted(cum, s, side="right") - 1), len(pts) - 2)
                a = (s - cum[i]) / max(cum[i + 1] - cum[i], 1e-12)
                xy = pts[i] + a * (pts[i + 1] - pts[i])
                t += dt
                stats["f"].append(f)
                stats["n"] += 1
                stats["contact"] += int(in_contact)
                stats["s"], stats["t"] = s, t
                target = self.base.inverse() @ Pose((xy[0], xy[1], z), start.quaternion)
                yield pose_to_p(target, o.euler) + [-1.0], s

        def finish() -> dict:
            n = max(stats["n"], 1)
            return {"duration_s": stats["t"], "mean_force_n": float(np.mean(stats["f"] or [0.0])),
                    "path_length_m": float(stats["s"]), "contact_fraction": stats["contact"] / n}

        return self._stream("force_path", setpoints(), joint_mode=False, finish=finish)

    def _filter_alpha(self) -> float:
        """First-order low-pass gain per slave cycle for `force_filter_hz` (0: no filter)."""
        hz = self.opt.force_filter_hz
        return 1.0 if not hz else 1.0 - math.exp(-2 * math.pi * hz * self.opt.slave_cycle_s)

    def _world_force(self, at: Pose):
        """Wrench -> world-frame force vector, for the sensor frame in `force_frame`."""
        if self.opt.force_frame == "world":
            return lambda w: np.asarray(w.force, dtype=float)
        R = at.as_matrix()[:3, :3]
        return lambda w: R @ np.asarray(w.force, dtype=float)

    def _force_source(self) -> ForceTorque | None:
        if self._force is None and self.opt.force_sensor and self.resources is not None:
            devices = self.resources.get("devices") or {}
            self._force = devices.get(self.opt.force_sensor)
        return self._force

    def _stream(self, description: str, setpoints, joint_mode: bool, finish=None) -> Job:
        if self._job is not None and not self._job.done:
            self._job.cancel()
        job = _SlaveStreamJob(self, description, setpoints, joint_mode, finish)
        self._job = job
        job.start()
        if self.opt.rt_priority:
            self.stream_rt_error = set_other_thread_rt_priority(job._thread,
                                                                self.opt.rt_priority)
        return job

    def stop(self) -> None:
        job = self._job
        if job is not None and not job.done:
            job.cancel()
        else:
            self._halt()

    def _halt(self) -> None:
        self._streaming.clear()
        with self._io:
            c = self._ensure()
            c.robot_halt(self._h_robot, "")

    def reset_protective_stop(self) -> None:
        """Clear the controller error (Controller_Execute `clear_error_cmd`), then take the arm
        and switch the motor on again."""
        with self._io:
            self._ensure().call(bcap.ID_CONTROLLER_EXECUTE,
                                [self._h_ctrl, self.opt.clear_error_cmd, None],
                                f"Controller_Execute {self.opt.clear_error_cmd}")
        self._pstop = False
        self._exec("TakeArm", list(self.opt.take_arm))
        self._exec("Motor", [1, 0])

    def motion_complete(self) -> bool:
        r = self._exec(self.opt.motion_complete_cmd, list(self.opt.motion_complete_arg))
        return bool(r)


class _DensoMoveJob(Job):
    """A Robot_Move in progress: polled with MotionComplete (NEXT) or a blocking worker."""

    def __init__(self, arm: DensoArm, description: str):
        super().__init__(description, on_cancel=self._stop, device=arm.name)
        self.arm = arm
        self._worker: threading.Thread | None = None

    def start_blocking(self, comp: int, pose_str: str) -> None:
        def run():
            try:
                with self.arm._io:
                    self.arm._ensure().robot_move(self.arm._h_robot, comp, pose_str, "")
                self.succeed(self.arm.state())
            except DeviceFault as e:
                self.fail(self.arm._typed(e))
            except DriverError as e:
                self.fail(e)

        # a blocking Move owns the connection until it ends; cancel uses a second connection
        self._worker = threading.Thread(target=run, daemon=True, name="denso-move")
        self._worker.start()

    def update(self) -> None:
        if self._worker is not None:
            return  # the worker finishes the job
        if self.arm.motion_complete():
            self.succeed(self.arm.state())

    def _stop(self) -> None:
        if self._worker is not None:
            # the Move call holds the link; open a short second session to halt the arm
            o = self.arm.opt
            c = bcap.BCAPClient(o.host, o.port, o.timeout_s, device=self.arm.name)
            c.connect()
            try:
                c.service_start("")
                h = c.controller_connect("", o.provider, o.machine, "")
                r = c.controller_getrobot(h, o.robot_name, "")
                c.robot_halt(r, "")
            finally:
                c.close()
            self._worker.join(timeout=o.timeout_s * 3)
            return
        self.arm._halt()
        deadline = time.monotonic() + 5.0
        while not self.arm.motion_complete():
            if time.monotonic() > deadline:
                raise DeviceTimeout("arm did not report standstill after halt",
                                    device=self.arm.name)
            time.sleep(0.01)


class _SlaveStreamJob(Job):
    """Streams slvMove set-points at the slave cycle from a worker thread."""

    def __init__(self, arm: DensoArm, description: str, setpoints, joint_mode: bool, finish):
        super().__init__(description, on_cancel=self._stop, device=arm.name)
        self.arm, self.setpoints, self.joint_mode, self.finish = arm, setpoints, joint_mode, finish
        self._cancel = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="denso-slave")
        self.cycles = 0
        # the stream's own timing: wall time between two slvMove sends (mode 2: the
        # controller's pacing plus our set-point computation plus any wait for the link), the
        # longest wait for the link, and the longest set-point computation (the generator:
        # force loop, IK-free pose arithmetic)
        self.max_send_gap_s = 0.0
        self.max_lock_wait_s = 0.0
        self.max_compute_s = 0.0
        # cycles whose set-point computation (the generator: force loop, pose arithmetic) took
        # longer than one slave cycle of wall time while this thread used less than a quarter of
        # that in CPU: it was runnable but not running (no core, or no GIL)
        self.starved_cycles = 0

    def start(self) -> None:
        self._thread.start()

    def _move(self, values) -> None:
        a = self.arm
        t0 = time.monotonic()
        with a._io:
            wait = time.monotonic() - t0
            self.max_lock_wait_s = max(self.max_lock_wait_s, wait)
            a.stream_stats["max_lock_wait_s"] = max(a.stream_stats["max_lock_wait_s"], wait)
            try:
                reply = a._ensure().robot_execute(a._h_robot, "slvMove", list(values))
            except DeviceFault as e:
                raise a._typed(e) from None
        a._slave_reply(reply)

    def _run(self) -> None:
        a = self.arm
        mode = a.opt.slave_mode
        mode = (mode & ~0xF) | (2 if self.joint_mode else 1)
        try:
            if a.opt.slave_recv_format is not None:
                a._exec("slvRecvFormat", int(a.opt.slave_recv_format))
            a._slave_state = None
            a._slave_hist.clear()
            a._first_reply.clear()
            if a._uses_replies:
                a._streaming.set()  # from here the tick's state() waits for the first reply
            a._exec("slvChangeMode", mode)
            a._streaming.set()
            try:
                nxt = time.monotonic()
                last_send = None
                cycle = a.opt.slave_cycle_s
                st = a.stream_stats
                st["streams"] += 1
                t_c, cpu_c = time.monotonic(), time.thread_time()
                for values, _ in self.setpoints:  # the set-point is computed here
                    if self._cancel.is_set():
                        break
                    now, cpu_now = time.monotonic(), time.thread_time()
                    outside = now - t_c  # computing it, plus any wait for a core or the GIL
                    self.max_compute_s = max(self.max_compute_s, outside)
                    st["max_outside_s"] = max(st["max_outside_s"], outside)
                    if outside > cycle and (cpu_now - cpu_c) < 0.25 * outside:
                        self.starved_cycles += 1
                        st["starved_cycles"] += 1
                    if last_send is not None:
                        gap = now - last_send
                        self.max_send_gap_s = max(self.max_send_gap_s, gap)
                        st["max_send_gap_s"] = max(st["max_send_gap_s"], gap)
                    last_send = now
                    self._move(values)
                    st["cycles"] += 1
                    self.cycles += 1
                    nxt += cycle  # mode 2 paces itself; this covers modes 0/1
                    delay = nxt - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    t_c, cpu_c = time.monotonic(), time.thread_time()
            except DriverError as e:
                a._streaming.clear()
                try:
                    a._exec("slvChangeMode", 0)
                except DriverError:
                    pass  # the first error is the one to report
                raise e
            a._streaming.clear()
            a._exec("slvChangeMode", 0)
            if not self._cancel.is_set():
                self._settle()
                self.succeed(self.finish() if self.finish else a.state())
        except DriverError as e:
            self.fail(e)
        finally:
            a._streaming.clear()

    def _settle(self) -> None:
        """Wait (bounded by settle_timeout_s) until the joints stop moving: the controller may
        still be tracking the last set-point. Standing still means `settle_samples` samples in
        a row (20 ms apart) without motion, so one late state (a controller, or in HIL a world,
        that did not advance for 20 ms) is not taken for the end of the motion."""
        a = self.arm
        deadline = time.monotonic() + a.opt.settle_timeout_s
        last = np.asarray(a.state().joint_positions)
        still = 0
        while time.monotonic() < deadline and not self._cancel.is_set():
            time.sleep(0.02)
            q = np.asarray(a.state().joint_positions)
            still = still + 1 if float(np.max(np.abs(q - last))) < a.opt.settle_tolerance_rad \
                else 0
            if still >= a.opt.settle_samples:
                return
            last = q

    def _stop(self) -> None:
        self._cancel.set()
        if threading.current_thread() is self._thread:
            # cancelled from inside the stream (a safety wrapper around the F/T the loop reads
            # stops every arm): the loop ends at its next cycle; halt now, do not join ourselves
            self.arm._halt()
            return
        self._thread.join(timeout=2.0)
        if self._thread.is_alive():
            raise DeviceTimeout("slave-mode stream did not stop", device=self.arm.name)
        self.arm._halt()

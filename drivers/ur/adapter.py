"""`URArm(Arm)`: a UR e-Series arm (UR5e in chapters 5-6) through our own RTDE client, our
URScript control program (uploaded on the secondary interface, 30002) and the dashboard (29999).

Data flow:
- State: the RTDE output stream at 500 Hz (125 Hz on CB3) fills `latest` from the client's reader
  thread; `state()` only reads it, so it never blocks.
- Commands: written into RTDE input registers (command id, sequence number, arguments as doubles;
  docs/drivers_arm.md has the table). An input package goes out with every state package received,
  carrying a watchdog counter: if this process stops, the program stops the arm after
  `watchdog_s`. The program acknowledges through output registers (ack sequence, status, error
  code, a per-cycle counter that reveals missed packages, and a magic word while it runs).
- Jobs poll the acknowledgement: unacknowledged after `ack_timeout_s` -> DeviceTimeout; a failed
  status -> DeviceFault with the program's error code; protective stop -> ProtectiveStop;
  a lost/garbled stream -> the client's latched Disconnected/DeviceTimeout/ProtocolError.
- `execute_trajectory` streams servoJ set-points, one per received state package (500 Hz).
- `cancel()`/`stop()` send STOP and wait (bounded) for its acknowledgement and standstill.
- Safety limits from the options (workspace box, TCP speed, contact force) are checked before a
  command is sent.
- `reconnect()` re-opens RTDE and the dashboard and re-uploads the program after a drop.

Sources: see drivers/ur/rtde.py, dashboard.py, urscript.py.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Any, Callable, Literal, Sequence

import numpy as np
from pydantic import Field

from drivers.errors import (DeviceFault, DeviceTimeout, Disconnected, DriverError,
                            InvalidCommand, ProtectiveStop, SafetyLimit)
from drivers.interfaces import Arm, DeviceOptions
from drivers.job import FailedJob, Job
from drivers.types import ArmState, ContactResult, JointTrajectory, Pose, Wrench

from . import rtde, urscript as us
from .dashboard import DashboardClient
from .kinematics import UR_DH, URKinematics, pose_to_rotvec6, rotvec6_to_pose

OUTPUT_FIELDS = ["timestamp", "actual_q", "actual_qd", "actual_TCP_pose", "actual_TCP_speed",
                 "actual_TCP_force", "robot_mode", "safety_mode", "safety_status_bits",
                 "runtime_state"]


class UROptions(DeviceOptions):
    host: str = "192.168.0.10"
    rtde_port: int = rtde.DEFAULT_PORT
    dashboard_port: int = 29999
    script_port: int = 30002          # secondary interface; 30001 (primary) also runs scripts
    frequency_hz: float | None = None  # None: 500 on e-Series (major >= 5), 125 on CB3
    register_offset: Literal[0, 24] = 0  # 0, or 24 to use the upper register half
    timeout_s: float = Field(1.0, gt=0)  # connect / request replies
    stream_timeout_s: float = 0.2      # no state package for this long -> DeviceTimeout
    # SCHED_FIFO priority of the RTDE reader thread (drivers/rt.py; as ur_rtde's rt_priority);
    # None: the default scheduler. Needs CAP_SYS_NICE; without it the reason is in client.rt_error
    rt_priority: int | None = Field(None, ge=1, le=99)
    ack_timeout_s: float = 0.25        # command not acknowledged -> DeviceTimeout
    program_timeout_s: float = 2.0     # program must report its magic word within this
    power_timeout_s: float = 10.0
    watchdog_s: float = 0.1
    power_on: bool = True              # dashboard power on + brake release in connect()
    upload_program: bool = True
    stop_timeout_s: float = 2.0
    stop_decel: float = 2.0
    model: Literal["ur3e", "ur5e", "ur10e"] = "ur5e"
    dh: list[float] | None = Field(None, min_length=6, max_length=6)  # d1 a2 a3 d4 d5 d6 (m)
    base_position: list[float] = Field([0.0, 0.0, 0.0], min_length=3, max_length=3)  # m
    base_rpy_deg: list[float] = Field([0.0, 0.0, 0.0], min_length=3, max_length=3)
    tcp_position: list[float] = Field([0.0, 0.0, 0.0], min_length=3, max_length=3)  # flange
    tcp_rpy_deg: list[float] = Field([0.0, 0.0, 0.0], min_length=3, max_length=3)
    joint_lower: list[float] = Field([-2 * math.pi] * 6, min_length=6, max_length=6)
    joint_upper: list[float] = Field([2 * math.pi] * 6, min_length=6, max_length=6)
    max_joint_speed: float = 3.14
    workspace_min: list[float] | None = Field(None, min_length=3, max_length=3)  # world, m
    workspace_max: list[float] | None = Field(None, min_length=3, max_length=3)
    max_tcp_speed: float = Field(1.0, gt=0)
    max_contact_force: float = Field(150.0, gt=0)
    settle_tolerance: float = 2e-3     # rad, end of a streamed trajectory


def _rpy_pose(xyz: Sequence[float], rpy_deg: Sequence[float]) -> Pose:
    return Pose.from_xyz_rpy(*xyz, *(math.radians(a) for a in rpy_deg))


class URArm(Arm):
    Options = UROptions

    def __init__(self, name: str, options: UROptions | None = None, resources: Any = None):
        super().__init__(name)
        self.opt = options or UROptions()
        self.resources = resources
        o = self.opt
        dh = tuple(o.dh) if o.dh else UR_DH[o.model]
        self.base = _rpy_pose(o.base_position, o.base_rpy_deg)
        self.kin = URKinematics(dh, self.base, _rpy_pose(o.tcp_position, o.tcp_rpy_deg),
                                np.array(o.joint_lower), np.array(o.joint_upper))
        self._R_base = self.base.rotation_matrix()
        self.client: rtde.RTDEClient | None = None
        self.dashboard: DashboardClient | None = None
        self._in_recipe: rtde.Recipe | None = None
        self._lock = threading.Lock()
        self._seq = 0
        self._watchdog = 0
        self._cmd = (us.CMD_NONE, 0, [0.0] * us.N_IN_DOUBLES)
        self._streamer: Callable[[dict], None] | None = None
        self._job: Job | None = None
        self._last_cycle: int | None = None
        self.missed_cycles = 0
        self.packages = 0
        R = o.register_offset
        self._reg = {k: f"output_int_register_{R + v}" for k, v in
                     (("ack", us.OUT_ACK_SEQ), ("status", us.OUT_STATUS), ("error", us.OUT_ERROR),
                      ("cycle", us.OUT_CYCLE), ("magic", us.OUT_MAGIC))}
        self._reg["in_seq"] = f"input_int_register_{R + us.IN_SEQ}"  # echo of what we sent
        self._out_d = [f"output_double_register_{R + i}" for i in range(us.N_OUT_DOUBLES)]
        self._in_names = us.input_register_names(R)

    # --- lifecycle -------------------------------------------------------------------------
    def connect(self) -> None:
        o = self.opt
        c = rtde.RTDEClient(o.host, o.rtde_port, o.timeout_s, o.stream_timeout_s, self.name)
        c.rt_priority = o.rt_priority
        self.client = c
        c.connect()
        try:
            c.negotiate(rtde.PROTOCOL_VERSION)
            major = c.get_controller_version()[0]
            freq = o.frequency_hz or (500.0 if major >= 5 else 125.0)
            c.setup_outputs(OUTPUT_FIELDS + us.output_register_names(o.register_offset)
                            + [self._reg["in_seq"]], freq)
            self._in_recipe = self._setup_inputs(c)
            c.on_data = self._on_data
            c.start()
            self._wait(lambda: c.latest is not None, o.timeout_s, "first RTDE data package")
            self.dashboard = DashboardClient(o.host, o.dashboard_port, o.timeout_s, self.name)
            self.dashboard.connect()
            if o.power_on:
                self._power_up()
            if o.upload_program:
                self.upload_program()
        except DriverError:
            self.close()
            raise
        self.connected = True

    def _setup_inputs(self, c: rtde.RTDEClient) -> rtde.Recipe:
        """Input recipe; IN_USE is retried for one timeout, since right after a reconnect the
        controller may not yet have noticed that our previous session is gone."""
        deadline = time.monotonic() + self.opt.timeout_s
        while True:
            try:
                return c.setup_inputs(self._in_names)
            except DeviceFault as e:
                if e.code != "IN_USE" or time.monotonic() > deadline:
                    raise
                time.sleep(0.05)

    def _power_up(self) -> None:
        o, d = self.opt, self.dashboard
        assert d is not None
        mode = lambda: int(self._latest()["robot_mode"])  # noqa: E731
        if mode() < 5:
            d.power_on()
            self._wait(lambda: mode() >= 5, o.power_timeout_s, "robot mode IDLE after power on")
        if mode() != 7:
            d.brake_release()
            self._wait(lambda: mode() == 7, o.power_timeout_s,
                       "robot mode RUNNING after brake release")

    def upload_program(self) -> None:
        """Send our control program to the secondary interface and wait until it runs."""
        import socket
        o = self.opt
        text = us.control_program(o.register_offset, o.watchdog_s)
        # Sequence numbers only grow: start above every seq the controller has seen (its ack and
        # the echo of our seq input register), park "no command" there, and only then start the
        # program, so that its first real command is always new to it.
        d = self._latest()
        with self._lock:
            self._seq = max(self._seq, int(d[self._reg["ack"]]), int(d[self._reg["in_seq"]])) + 1
            self._cmd = (us.CMD_NONE, self._seq, [0.0] * us.N_IN_DOUBLES)
            seq = self._seq
        self._wait(lambda: int(self._latest()[self._reg["in_seq"]]) == seq, o.timeout_s,
                   "the controller to echo our sequence register")
        try:
            with socket.create_connection((o.host, o.script_port), timeout=o.timeout_s) as s:
                s.sendall(text.encode("utf-8"))
                s.shutdown(socket.SHUT_WR)
        except OSError as e:
            raise Disconnected(f"program upload to {o.host}:{o.script_port}: {e}",
                               device=self.name) from None
        self._wait(lambda: self._latest()[self._reg["magic"]] == us.MAGIC, o.program_timeout_s,
                   "control program to start (magic word in the output register)")

    def reconnect(self) -> None:
        self.close()
        self.connect()

    def close(self) -> None:
        if self.client is not None and self.client.connected and self._latest_or_none():
            try:
                self._send_stop()
            except DriverError:
                pass
        if self.client is not None:
            self.client.close()
        if self.dashboard is not None:
            self.dashboard.close()
        self.connected = False

    # --- stream ------------------------------------------------------------------------------
    def _on_data(self, data: dict) -> None:
        """Reader thread, once per state package: bookkeeping, then send the input registers."""
        self.packages += 1
        cyc = data.get(self._reg["cycle"])
        if cyc and self._last_cycle:
            gap = cyc - self._last_cycle
            if gap > 1:
                self.missed_cycles += gap - 1
        self._last_cycle = cyc
        streamer = self._streamer
        if streamer is not None:
            streamer(data)
        with self._lock:
            self._watchdog = (self._watchdog + 1) & 0x7FFFFFFF
            cmd, seq, args = self._cmd
            wd = self._watchdog
        vals = dict(zip(self._in_names, [cmd, seq, wd] + list(args)))
        assert self.client is not None and self._in_recipe is not None
        self.client.send_inputs(self._in_recipe, vals)

    def _latest_or_none(self) -> dict | None:
        return self.client.latest if self.client is not None else None

    def _latest(self) -> dict:
        c = self.client
        if c is None:
            raise Disconnected("not connected", device=self.name)
        if c.error is not None:
            raise c.error
        if c.latest is None:
            raise Disconnected("no RTDE data yet", device=self.name)
        age = c.data_age()
        if c._streaming and age > self.opt.stream_timeout_s:  # the reader thread reports it too
            raise DeviceTimeout(f"RTDE state is {1000 * age:.0f} ms old", device=self.name)
        return c.latest

    def _wait(self, cond: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while True:
            if self.client is not None and self.client.error is not None:
                raise self.client.error
            try:
                if cond():
                    return
            except Disconnected:
                pass
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"timed out after {timeout:.2f} s waiting for {what}",
                                    device=self.name)
            time.sleep(0.002)

    def stream_stats(self) -> dict:
        """Achieved rate, period jitter and missed packages of the state stream (bench/)."""
        c = self.client
        arr = np.array(c.stats.arrivals) if c is not None else np.array([])
        d = np.diff(arr) if len(arr) > 2 else np.array([0.0])
        return {"packages": self.packages, "missed_cycles": self.missed_cycles,
                "missed_by_timestamp": c.stats.missed if c else 0,
                "rate_hz": (len(arr) - 1) / (arr[-1] - arr[0]) if len(arr) > 2 else 0.0,
                "period_p50_ms": float(np.percentile(d, 50) * 1e3),
                "period_p99_ms": float(np.percentile(d, 99) * 1e3),
                "jitter_p50_ms": float(np.percentile(np.abs(d - np.median(d)), 50) * 1e3),
                "jitter_p99_ms": float(np.percentile(np.abs(d - np.median(d)), 99) * 1e3)}

    # --- commands ----------------------------------------------------------------------------
    def _send_command(self, cmd: int, args: Sequence[float] = ()) -> int:
        a = [float(x) for x in args] + [0.0] * (us.N_IN_DOUBLES - len(args))
        with self._lock:
            self._seq = (self._seq + 1) & 0x7FFFFFFF or 1
            self._cmd = (cmd, self._seq, a[:us.N_IN_DOUBLES])
            return self._seq

    def ack(self) -> tuple[int, int, int]:
        d = self._latest()
        return int(d[self._reg["ack"]]), int(d[self._reg["status"]]), int(d[self._reg["error"]])

    def _check_safety_bits(self, d: dict) -> None:
        bits = int(d["safety_status_bits"])
        if bits & rtde.SAFETY_BIT_PROTECTIVE_STOP:
            raise ProtectiveStop("the controller reports a protective stop", device=self.name)
        if bits & rtde.SAFETY_BITS_ESTOP:
            raise SafetyLimit("the controller reports an emergency stop", device=self.name)
        if bits & rtde.SAFETY_BIT_FAULT:
            raise DeviceFault("the controller reports a safety fault", device=self.name,
                              code=int(d["safety_mode"]))

    def _command_status(self) -> tuple[dict, int, int, int]:
        """Latest state after the safety and program checks every command job makes, with the
        control program's (ack, status, error) registers."""
        d = self._latest()
        self._check_safety_bits(d)
        self._program_check(d)
        return (d, int(d[self._reg["ack"]]), int(d[self._reg["status"]]),
                int(d[self._reg["error"]]))

    def _program_check(self, d: dict) -> None:
        if d[self._reg["magic"]] != us.MAGIC:
            raise DeviceFault("the control program is not running (stopped, watchdog, or "
                              "never started)", device=self.name)

    def _start(self, description: str, cmd: int, args: Sequence[float],
               result: Callable[[dict], Any] | None = None) -> Job:
        try:
            d = self._latest()
            self._check_safety_bits(d)
            self._program_check(d)
        except DriverError as e:
            return FailedJob(description, e, self.name)
        self._cancel_running()
        job = _CommandJob(self, description, result)
        job.seq = self._send_command(cmd, args)
        job.sent_at = time.monotonic()
        self._job = job
        return job

    def _cancel_running(self) -> None:
        self._streamer = None
        j = self._job
        if j is not None and not j.done:
            j._superseded = True
            j.cancel()

    def _send_stop(self) -> None:
        self._streamer = None
        seq = self._send_command(us.CMD_STOP, [self.opt.stop_decel])
        deadline = time.monotonic() + self.opt.stop_timeout_s
        while True:
            d = self._latest()
            ack, status, _ = int(d[self._reg["ack"]]), int(d[self._reg["status"]]), 0
            still = float(np.max(np.abs(d["actual_qd"]))) < 1e-3
            if ack == seq and status == us.ST_DONE and still:
                return
            if d[self._reg["magic"]] != us.MAGIC and still:
                return  # no program: nothing is moving under our control
            if time.monotonic() > deadline:
                raise DeviceTimeout("arm did not confirm standstill after STOP",
                                    device=self.name)
            time.sleep(0.002)

    def stop(self) -> None:
        j = self._job
        if j is not None and not j.done:
            j.cancel()
        else:
            self._send_stop()

    # --- Arm interface -----------------------------------------------------------------------
    def state(self) -> ArmState:
        d = self._latest()
        pose = self.base @ rotvec6_to_pose(d["actual_TCP_pose"])
        v = float(np.linalg.norm(d["actual_TCP_speed"][:3]))
        ps = bool(int(d["safety_status_bits"]) & rtde.SAFETY_BIT_PROTECTIVE_STOP)
        return ArmState(pose, tuple(d["actual_q"]), tuple(d["actual_qd"]), v, ps,
                        float(d["timestamp"]))

    def wrench(self) -> Wrench:
        """actual_TCP_force rotated into the world frame."""
        d = self._latest()
        f = np.asarray(d["actual_TCP_force"], dtype=float)
        return Wrench(tuple(self._R_base @ f[:3]), tuple(self._R_base @ f[3:]),
                      float(d["timestamp"]))

    def _check_pose(self, pose: Pose, speed: float) -> None:
        o = self.opt
        if speed > o.max_tcp_speed:
            raise SafetyLimit(f"TCP speed {speed:.3f} m/s above the limit {o.max_tcp_speed}",
                              device=self.name)
        if o.workspace_min is not None and o.workspace_max is not None:
            p = np.asarray(pose.position)
            if np.any(p < np.asarray(o.workspace_min)) or np.any(p > np.asarray(o.workspace_max)):
                raise SafetyLimit(f"target {np.round(p, 3).tolist()} outside the workspace box",
                                  device=self.name)

    def _check_q(self, q: np.ndarray) -> None:
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise InvalidCommand("joint target must be 6 finite values", device=self.name)
        if np.any(q < self.kin.lower) or np.any(q > self.kin.upper):
            raise InvalidCommand(f"joint target {np.round(q, 3).tolist()} outside the limits",
                                 device=self.name)

    def move_joints(self, q: Sequence[float], speed: float, accel: float) -> Job:
        qa = np.asarray(q, dtype=float)
        try:
            self._check_q(qa)
            self._check_pose(self.kin.fk(qa), 0.0)
        except DriverError as e:
            return FailedJob("move_joints", e, self.name)
        speed = min(float(speed), self.opt.max_joint_speed)
        return self._start("move_joints", us.CMD_MOVEJ, list(qa) + [speed, accel],
                           lambda d: self.state())

    def move_linear(self, pose: Pose, speed: float, accel: float) -> Job:
        try:
            self._check_pose(pose, speed)
        except DriverError as e:
            return FailedJob("move_linear", e, self.name)
        v = pose_to_rotvec6(self.kin.world_to_base(pose))
        return self._start("move_linear", us.CMD_MOVEL, list(v) + [speed, accel],
                           lambda d: self.state())

    def speed_linear(self, velocity: Sequence[float], accel: float, duration: float) -> Job:
        """speedL: TCP velocity (world, m/s; 3 or 6 values) for `duration` s."""
        v = np.zeros(6)
        v[:len(velocity)] = velocity
        if np.linalg.norm(v[:3]) > self.opt.max_tcp_speed:
            return FailedJob("speed_linear", SafetyLimit("speed above the limit"), self.name)
        vb = np.concatenate([self._R_base.T @ v[:3], self._R_base.T @ v[3:]])
        return self._start("speed_linear", us.CMD_SPEEDL, list(vb) + [accel, duration],
                           lambda d: self.state())

    def execute_trajectory(self, trajectory: JointTrajectory) -> Job:
        pos = np.asarray(trajectory.positions, dtype=float)
        try:
            for row in pos:
                self._check_q(row)
            d = self._latest()
            self._check_safety_bits(d)
            self._program_check(d)
        except DriverError as e:
            return FailedJob("execute_trajectory", e, self.name)
        self._cancel_running()
        job = _ServoJob(self, trajectory)
        self._job = job
        self._streamer = job.stream
        return job

    def guarded_move(self, direction: Sequence[float], speed: float, max_distance: float,
                     force_threshold: float) -> Job:
        d = np.asarray(direction, dtype=float)
        n = float(np.linalg.norm(d))
        try:
            if n < 1e-9:
                raise InvalidCommand("guarded_move direction is zero", device=self.name)
            if force_threshold > self.opt.max_contact_force:
                raise SafetyLimit(f"force threshold {force_threshold} N above the limit "
                                  f"{self.opt.max_contact_force} N", device=self.name)
            start = self.state().tcp_pose
            self._check_pose(start.translated(*(d / n * max_distance)), speed)
        except DriverError as e:
            return FailedJob("guarded_move", e, self.name)
        db = self._R_base.T @ (d / n)

        def result(data: dict) -> ContactResult:
            contact = data[self._out_d[0]] > 0.5
            return ContactResult(bool(contact), self.state().tcp_pose, self.wrench(),
                                 float(data[self._out_d[1]]))

        return self._start("guarded_move", us.CMD_UNTIL_CONTACT,
                           list(db) + [speed, max_distance, force_threshold], result)

    def force_path(self, waypoints_xy: np.ndarray, normal_force: float, speed: float,
                   time_limit: float, max_depth: float = 0.02) -> Job:
        wp = np.asarray(waypoints_xy, dtype=float).reshape(-1, 2)
        try:
            if len(wp) == 0 or len(wp) > us.MAX_PATH:
                raise InvalidCommand(f"force path needs 1..{us.MAX_PATH} waypoints, got "
                                     f"{len(wp)}", device=self.name)
            if normal_force > self.opt.max_contact_force:
                raise SafetyLimit(f"normal force {normal_force} N above the limit",
                                  device=self.name)
            z = self.state().tcp_pose.position[2]
            for x, y in wp:
                self._check_pose(Pose((x, y, z)), speed)
        except DriverError as e:
            return FailedJob("force_path", e, self.name)
        # waypoints into the base frame (base Z assumed vertical: a horizontal path stays one)
        inv = self.base.inverse()
        bxy = [tuple(inv.transform_point((x, y, z))[:2]) for x, y in wp]
        steps: list[tuple[int, list[float]]] = []
        for i in range(0, len(bxy), us.PATH_CHUNK):
            chunk = bxy[i:i + us.PATH_CHUNK]
            steps.append((us.CMD_PATH_POINTS, [float(i), float(len(chunk))]
                          + [v for xy in chunk for v in xy]))
        steps.append((us.CMD_FORCE_PATH, [normal_force, speed, time_limit, max_depth,
                                          float(len(bxy))]))

        def result(data: dict) -> dict:
            o = self._out_d

            def val(i: int) -> float | None:  # the program writes -1 for "not measured"
                v = float(data[o[i]])
                return None if v < 0 else v
            return {"duration_s": val(0), "mean_force_n": val(1), "path_length_m": val(2),
                    "contact_fraction": val(3)}

        try:
            d = self._latest()
            self._check_safety_bits(d)
            self._program_check(d)
        except DriverError as e:
            return FailedJob("force_path", e, self.name)
        self._cancel_running()
        job = _CommandJob(self, "force_path", result, steps=steps, time_limit=time_limit)
        self._job = job
        job.next_step()
        return job

    def inverse_kinematics(self, pose: Pose, seed: Sequence[float] | None = None
                           ) -> np.ndarray | None:
        if seed is None:
            d = self._latest_or_none()
            seed = d["actual_q"] if d else None
        return self.kin.ik(pose, seed)

    def forward_kinematics(self, q: Sequence[float]) -> Pose:
        return self.kin.fk(q)

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.kin.lower.copy(), self.kin.upper.copy()

    def joint_speed_limits(self) -> np.ndarray:
        return np.full(6, self.opt.max_joint_speed)

    def reset_protective_stop(self) -> None:
        if self.dashboard is None:
            raise Disconnected("dashboard not connected", device=self.name)
        self.dashboard.unlock_protective_stop()


class _CommandJob(Job):
    """A register command (or a sequence of them) awaiting the program's acknowledgement."""

    def __init__(self, arm: URArm, description: str, result: Callable[[dict], Any] | None,
                 steps: list[tuple[int, list[float]]] | None = None,
                 time_limit: float | None = None):
        super().__init__(description, on_cancel=arm._send_stop, device=arm.name)
        self.arm = arm
        self.time_limit = time_limit   # for the last step (force path): STOP, then succeed
        self.run_started: float | None = None
        self.result_fn = result
        self.steps = list(steps or [])
        self.seq = 0
        self.sent_at = 0.0
        self._superseded = False

    def next_step(self) -> None:
        cmd, args = self.steps.pop(0)
        self.seq = self.arm._send_command(cmd, args)
        self.sent_at = time.monotonic()

    def cancel(self) -> None:
        if self._superseded:  # a newer command replaces this one: no STOP needed
            self._on_cancel = None
        super().cancel()

    def update(self) -> None:
        a = self.arm
        d, ack, status, err = a._command_status()
        if ack != self.seq:
            if time.monotonic() - self.sent_at > a.opt.ack_timeout_s:
                raise DeviceTimeout(f"{self.description}: the program did not acknowledge "
                                    f"command {self.seq} within {a.opt.ack_timeout_s:.2f} s",
                                    device=a.name)
            return
        if status == us.ST_RUNNING and not self.steps and self.time_limit is not None:
            self.run_started = self.run_started or time.monotonic()
            if time.monotonic() - self.run_started > self.time_limit + a.opt.ack_timeout_s:
                # the program does not watch the clock of a force path: the client does
                a._send_stop()
                # the program wrote no statistics for an interrupted path: say what we know
                self.succeed({"duration_s": time.monotonic() - self.run_started,
                              "mean_force_n": None, "path_length_m": None,
                              "contact_fraction": None, "stopped_at_time_limit": True})
            return
        if status == us.ST_DONE:
            if self.steps:
                self.next_step()
                return
            self.succeed(self.result_fn(d) if self.result_fn else None)
        elif status == us.ST_FAILED:
            raise DeviceFault(f"{self.description} failed in the control program: "
                              f"{us.ERROR_NAMES.get(err, 'error')}", device=a.name, code=err)
        elif status == us.ST_REJECTED:
            raise InvalidCommand(f"{self.description} rejected by the control program: "
                                 f"{us.ERROR_NAMES.get(err, 'error')}", device=a.name, code=err)


class _ServoJob(Job):
    """Streams servoJ set-points from the RTDE reader thread, one per state package."""

    def __init__(self, arm: URArm, traj: JointTrajectory):
        super().__init__(f"execute_trajectory {traj.duration:.2f}s", on_cancel=arm._send_stop,
                         device=arm.name)
        self.arm, self.traj = arm, traj
        self.t0: float | None = None
        self.final = np.asarray(traj.positions[-1], dtype=float)
        self.last_seq = 0
        self.sent = 0
        self._superseded = False
        self.period = 1.0 / (arm.client.frequency if arm.client and arm.client.frequency
                             else 500.0)

    def stream(self, data: dict) -> None:
        now = time.monotonic()
        if self.t0 is None:
            self.t0 = now
        t = now - self.t0
        if t > self.traj.duration + 2 * self.period:
            self.arm._streamer = None
            return
        q = self.traj.sample(t + self.period)  # the set-point for the next cycle
        self.last_seq = self.arm._send_command(us.CMD_SERVOJ, list(q) + [self.period])
        self.sent += 1

    def cancel(self) -> None:
        if self._superseded:
            self._on_cancel = None
        self.arm._streamer = None
        super().cancel()

    def update(self) -> None:
        a = self.arm
        d, ack, status, err = a._command_status()
        if status in (us.ST_FAILED, us.ST_REJECTED) and ack == self.last_seq:
            raise DeviceFault(f"servoJ failed in the control program: "
                              f"{us.ERROR_NAMES.get(err, 'error')}", device=a.name, code=err)
        if self.t0 is None:
            return
        elapsed = time.monotonic() - self.t0
        if elapsed < self.traj.duration:
            return
        err_q = float(np.max(np.abs(np.asarray(d["actual_q"]) - self.final)))
        if err_q <= a.opt.settle_tolerance:
            a._streamer = None
            self.succeed(a.state())
        elif elapsed > self.traj.duration + 1.0:
            raise DeviceTimeout(f"trajectory end not reached: {err_q:.4f} rad off after "
                                f"{elapsed:.2f} s", device=a.name)

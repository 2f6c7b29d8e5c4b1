"""UR e-Series controller emulator on loopback: RTDE (30004), the secondary interface (30002)
that accepts our URScript control program, and the dashboard server (29999), backed by any
`drivers.interfaces.Arm`.

Wire facts as in `drivers.ur.rtde` / `drivers.ur.dashboard` (UR RTDE_Python_Client_Library,
UR RTDE guide, UR dashboard how-to). It does not interpret URScript in general: it recognises our
program by its first line (`drivers.ur.urscript.HEADER`, version checked) and then executes the
register protocol of docs/drivers_arm.md against the backing arm, exactly as the program would.

One controller thread runs at `rate_hz` (500 Hz, e-Series) on an absolute schedule: `prepare_s`
before each deadline it steps the program, takes one state snapshot and packs a data package for
every started RTDE session (decimated to the session's frequency); then it sleeps, spins the last
`spin_s` and sends at the deadline (so lock waits and packing are not send jitter).
`rt_priority` puts that thread in SCHED_FIFO (drivers/rt.py), as a controller's real-time kernel
runs it. A cycle whose wake-up came late by up to `catch_up_cycles` periods is still sent, late
(the cycles it owes go out back to back, each with its own `timestamp` and cycle count): on this
emulator a late wake-up is the host's doing, not the emulated controller's -- measured on the
2-core build VM, a lone SCHED_FIFO thread that spins sees gaps of up to 6 ms when the hypervisor
takes its vCPU (steal time), and those were every "missed package" of bench/drivers_arm.py. After
a longer overrun (a `delay_s` fault, a stalled process) the missed cycles are skipped, not bursted
(the controller "sends only the newest"), and `timestamp` and the program's cycle counter jump, so
a client counts the missed packages. `late_cycles` / `max_late_s` count the cycles sent more than
one period after their deadline, `skipped_cycles` those never sent.

Frames: actual_q from the backing arm; actual_TCP_pose / actual_TCP_force in the robot base frame
(`base` = base pose in the world, the same value the adapter is configured with). The contact
wrench comes from `backing.tcp_wrench()` if the arm has one (KinematicArm), zeros otherwise.

Fault hooks (`faults.FaultHooks`): `delay_s` (every dashboard/RTDE reply and each stream cycle
waits that long: an overloaded controller), `silent` (nothing is sent any more), `corrupt` (the
next packages get a damaged header: RTDE has no checksum of its own, so damaged headers are what a
client can and must detect), `fault_code` (safety_status_bits gets the fault bit and safety_mode
the code), `drop()` (all connections closed). `reply_filter` rewrites any outgoing RTDE package
(tests: short packages, wrong lengths, unknown types).
"""
from __future__ import annotations

import socket
import struct
import threading
import time
from contextlib import nullcontext
from typing import Any, Callable

import numpy as np


from drivers.errors import DriverError
from drivers.interfaces import Arm
from drivers.types import JobState, Pose
from drivers.ur import rtde, urscript as us
from drivers.rt import set_thread_rt_priority
from drivers.ur.kinematics import matrix_to_rotvec, pose_matrix, rotvec6_to_pose

from .faults import FaultHooks
from .tcpserver import TCPServer

ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = 3, 5, 7


class _Session:
    """One RTDE connection's negotiated state."""

    def __init__(self, conn: socket.socket):
        self.conn = conn
        self.version = 1
        self.output: rtde.Recipe | None = None
        self.inputs: dict[int, rtde.Recipe] = {}
        self.decimate = 1
        self.started = False
        self.lock = threading.Lock()


class URControllerEmulator:
    def __init__(self, backing: Arm, lock: Any = None, host: str = "127.0.0.1",
                 rtde_port: int = 0, dashboard_port: int = 0, script_port: int = 0,
                 base: Pose = Pose(), rate_hz: float = 500.0, spin_s: float = 0.0003,
                 version: tuple[int, int, int, int] = (5, 15, 0, 0), powered: bool = False,
                 faults: FaultHooks | None = None, prepare_s: float = 0.0006,
                 rt_priority: int | None = None, catch_up_cycles: int = 5):
        self.arm = backing
        self.lock = lock if lock is not None else nullcontext()
        self.base = base
        self._base_inv = base.inverse()
        self._R_base_inv = self._base_inv.rotation_matrix()
        self._base_inv_m = self._base_inv.as_matrix()
        self.period = 1.0 / rate_hz
        self.rate_hz = rate_hz
        self.spin_s = spin_s
        self.prepare_s = prepare_s      # a cycle's packages are built this long before it
        self.rt_priority = rt_priority  # SCHED_FIFO for the controller thread (drivers/rt.py)
        self.rt_error: str | None = None
        self.catch_up_cycles = catch_up_cycles  # later than this many periods: skip, not send
        self.late_cycles = 0      # sent, but more than one period after their deadline
        self.max_late_s = 0.0     # the latest send after its deadline
        self.version = version
        self.faults = faults or FaultHooks()
        self.reply_filter: Callable[[bytes], bytes] | None = None
        # controller model
        self.robot_mode = ROBOT_MODE_RUNNING if powered else ROBOT_MODE_POWER_OFF
        self.program_running = False
        self.programs_received: list[str] = []
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.offset = 0
        self._seq_done = 0
        self._wd_last = 0
        self._wd_age = 0.0
        self.watchdog_s = 0.1
        self._job = None
        self._job_seq = 0
        self._job_kind = 0
        self._job_result: Callable[[Any], None] | None = None
        self._path: dict[int, tuple[float, float]] = {}
        self.cycles = 0
        self.timestamp = 0.0
        self.skipped_cycles = 0
        self.periods: list[float] = []   # actual send times, for the emulator-side jitter
        self._last_pose: np.ndarray | None = None
        self._sessions: list[_Session] = []
        self._input_owner: dict[str, _Session] = {}
        self._slock = threading.Lock()
        self._stop = threading.Event()
        self._closed = False
        self.rtde = TCPServer(self._rtde_conn, host, rtde_port, name="ur-rtde")
        self.dashboard = TCPServer(self._dash_conn, host, dashboard_port, name="ur-dashboard")
        self.script = TCPServer(self._script_conn, host, script_port, name="ur-secondary")
        self.host = host
        self.rtde_port, self.dashboard_port, self.script_port = (
            self.rtde.port, self.dashboard.port, self.script.port)
        self.faults.on_drop(self.drop_all)
        self._thread = threading.Thread(target=self._run, name="ur-controller", daemon=True)
        self._thread.start()

    # --- lifecycle -------------------------------------------------------------------------
    def drop_all(self) -> None:
        for s in (self.rtde, self.dashboard, self.script):
            s.drop_all()

    def close(self) -> None:
        if self._closed:  # closed by its adapter and again by the cell's resources
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout=2.0)
        for s in (self.rtde, self.dashboard, self.script):
            s.close()
        with self.lock:
            try:
                self.arm.stop()
            except DriverError:
                pass

    # --- controller loop -------------------------------------------------------------------
    def _run(self) -> None:
        """Absolute schedule. Each cycle's packages are prepared BEFORE its deadline (state under
        the world lock, program step, packing: a variable time, longer when the world's stepper
        holds the lock) and sent AT the deadline after a short spin, so that time no longer
        shows as send jitter."""
        self.rt_error = set_thread_rt_priority(self.rt_priority)
        nxt = time.monotonic()
        while not self._stop.is_set():
            nxt += self.period
            now = time.monotonic()
            if now - nxt > self.catch_up_cycles * self.period:
                # overran by more than the catch-up bound: skip the missed cycles (send the
                # newest); within the bound the owed cycles go out late, back to back
                missed = int((now - nxt) / self.period)
                self.skipped_cycles += missed
                self.cycles += missed
                self.timestamp += missed * self.period
                nxt += missed * self.period
            delay = nxt - time.monotonic() - self.spin_s - self.prepare_s
            if delay > 0:
                self._stop.wait(delay)
            self.cycles += 1
            self.timestamp += self.period
            try:
                out = self._cycle()
            except DriverError:
                out = []  # the backing arm refused something; the program reports it via registers
            delay = nxt - time.monotonic() - self.spin_s
            if delay > 0:
                self._stop.wait(delay)
            while time.monotonic() < nxt:
                pass
            if self.faults.delay_s > 0:
                time.sleep(self.faults.delay_s)
            if out:
                sent = time.monotonic()
                self.periods.append(sent)
                if len(self.periods) > 50000:
                    del self.periods[:25000]
                if sent - nxt > self.period:
                    self.late_cycles += 1
                    self.max_late_s = max(self.max_late_s, sent - nxt)
            for sess, payload in out:
                self._send(sess, rtde.DATA_PACKAGE, payload)

    def _cycle(self) -> list:
        """One controller cycle: state snapshot, program step; the data packages to send."""
        with self.lock:
            st = self.arm.state()
            wrench = self.arm.tcp_wrench() if hasattr(self.arm, "tcp_wrench") else None
            if self.program_running:
                self._program_step(st)
        m = self._base_inv_m @ pose_matrix(st.tcp_pose)
        pose_b = np.concatenate([m[:3, 3], matrix_to_rotvec(m[:3, :3])])
        if self._last_pose is None:
            speed = np.zeros(6)
        else:
            speed = (pose_b - self._last_pose) / self.period
            speed[3:] = 0.0 if not np.all(np.isfinite(speed[3:])) else speed[3:]
        self._last_pose = pose_b
        force = np.zeros(6)
        if wrench is not None:
            force[:3] = self._R_base_inv @ np.asarray(wrench.force)
            force[3:] = self._R_base_inv @ np.asarray(wrench.torque)
        bits = 1  # normal
        if st.protective_stop:
            bits = rtde.SAFETY_BIT_PROTECTIVE_STOP
        if self.faults.fault_code is not None:
            bits |= rtde.SAFETY_BIT_FAULT
        values = {
            "timestamp": self.timestamp, "actual_q": tuple(st.joint_positions),
            "actual_qd": tuple(st.joint_velocities), "target_q": tuple(st.joint_positions),
            "actual_TCP_pose": tuple(pose_b), "actual_TCP_speed": tuple(speed),
            "actual_TCP_force": tuple(force), "target_TCP_pose": tuple(pose_b),
            "tcp_offset": (0.0,) * 6, "speed_scaling": 1.0, "target_speed_fraction": 1.0,
            "robot_mode": self.robot_mode,
            "safety_mode": int(self.faults.fault_code or (3 if st.protective_stop else 1)),
            "safety_status": 1, "runtime_state": 2 if self.program_running else 1,
            "robot_status_bits": (1 if self.robot_mode >= ROBOT_MODE_IDLE else 0)
            | (2 if self.program_running else 0),
            "safety_status_bits": bits,
            "actual_digital_input_bits": 0, "actual_digital_output_bits": 0,
        }
        if self.faults.silent:
            return []
        with self._slock:
            sessions = [s for s in self._sessions if s.started and s.output is not None]
        regs = {"output_int_register_": self.out_int, "output_double_register_": self.out_double,
                "input_int_register_": self.in_int, "input_double_register_": self.in_double}
        for s in sessions:
            for n in s.output.names:  # type: ignore[union-attr]
                if n not in values and "_register_" in n:
                    head, _, idx = n.rpartition("_")
                    values[n] = regs[head + "_"][int(idx)]
        out = []
        for s in sessions:
            if self.cycles % s.decimate:
                continue
            rec = s.output
            assert rec is not None
            try:
                out.append((s, bytes([rec.id]) + rec.pack(values)))
            except (KeyError, struct.error):
                continue
        return out

    # --- the register protocol (what our URScript program does) -------------------------------
    def _ack(self, seq: int, status: int, err: int = 0) -> None:
        R = self.offset
        self.out_int[R + us.OUT_ERROR] = err
        self.out_int[R + us.OUT_STATUS] = status
        self.out_int[R + us.OUT_ACK_SEQ] = seq

    def _start_program(self, text: str) -> None:
        with self.lock:
            self.offset = us.parse_offset(text)
            R = self.offset
            self.out_int[R + us.OUT_MAGIC] = us.MAGIC
            self.out_int[R + us.OUT_STATUS] = us.ST_IDLE
            self._seq_done = self.in_int[R + us.IN_SEQ]
            self._wd_last = self.in_int[R + us.IN_WATCHDOG]
            self._wd_age = 0.0
            self.program_running = True

    def stop_program(self) -> None:
        with self.lock:
            self.program_running = False
            self.out_int[self.offset + us.OUT_MAGIC] = 0
            self._cancel_job()
            self.arm.stop()

    def _cancel_job(self) -> None:
        if self._job is not None and not self._job.done:
            self._job.cancel()
        self._job = None

    def _program_step(self, st) -> None:
        R = self.offset
        self.out_int[R + us.OUT_CYCLE] = self.cycles & 0x7FFFFFFF
        wd = self.in_int[R + us.IN_WATCHDOG]
        if wd != self._wd_last:
            self._wd_last, self._wd_age = wd, 0.0
        else:
            self._wd_age += self.period
        if self._wd_age > self.watchdog_s:
            self._cancel_job()
            self.arm.stop()
            self._ack(self._seq_done, us.ST_FAILED, us.ERR_WATCHDOG)
            self.program_running = False  # the script halts
            self.out_int[R + us.OUT_MAGIC] = 0
            return
        # finish the running motion
        job = self._job
        if job is not None:
            state = job.poll()
            if state is JobState.SUCCEEDED:
                if self._job_result is not None:
                    self._job_result(job.result)
                self._ack(self._job_seq, us.ST_DONE)
                self._job = None
            elif state is not JobState.RUNNING:
                if self.out_int[R + us.OUT_ACK_SEQ] == self._job_seq:
                    err = us.ERR_DEPTH if "max_depth" in str(job.error) else us.ERR_MOTION
                    self._ack(self._job_seq, us.ST_FAILED, err)
                self._job = None
        seq = self.in_int[R + us.IN_SEQ]
        if seq == self._seq_done:
            return
        self._seq_done = seq
        cmd = self.in_int[R + us.IN_CMD]
        a = self.in_double[R:R + us.N_IN_DOUBLES]
        try:
            self._command(seq, cmd, a, st)
        except (DriverError, ValueError) as e:
            self._ack(seq, us.ST_FAILED, us.ERR_BAD_ARGS if isinstance(e, ValueError)
                      else us.ERR_MOTION)

    def _motion(self, seq: int, kind: int, job, result: Callable[[Any], None] | None = None):
        self._cancel_job()
        self._job, self._job_seq, self._job_kind, self._job_result = job, seq, kind, result
        self._ack(seq, us.ST_RUNNING)

    def _to_world_dir(self, v) -> np.ndarray:
        return self.base.rotation_matrix() @ np.asarray(v, dtype=float)

    def _command(self, seq: int, cmd: int, a: list[float], st) -> None:
        R = self.offset
        if cmd == us.CMD_MOVEJ:
            self._motion(seq, cmd, self.arm.move_joints(a[0:6], a[6], a[7]))
        elif cmd == us.CMD_MOVEL:
            pose = self.base @ rotvec6_to_pose(a[0:6])
            self._motion(seq, cmd, self.arm.move_linear(pose, a[6], a[7]))
        elif cmd == us.CMD_SPEEDL:
            v = self._to_world_dir(a[0:3])
            target = st.tcp_pose.translated(*(v * a[7]))
            speed = float(np.linalg.norm(v))
            self._motion(seq, cmd, self.arm.move_linear(target, max(speed, 1e-4), a[6]))
        elif cmd in (us.CMD_SERVOJ, us.CMD_SERVOL):
            if cmd == us.CMD_SERVOJ:
                q = np.asarray(a[0:6])
            else:
                q = self.arm.inverse_kinematics(self.base @ rotvec6_to_pose(a[0:6]),
                                                st.joint_positions)
                if q is None:
                    raise ValueError("servoL target unreachable")
            servo = getattr(self.arm, "servo_joints", None)
            if servo is not None:
                servo(q)
            else:  # any Arm: a joint move toward the set-point at the speed it implies
                dq = float(np.max(np.abs(q - np.asarray(st.joint_positions))))
                self._cancel_job()
                self._job = self.arm.move_joints(q, max(dq / max(a[6], self.period), 0.05), 20.0)
                self._job_seq, self._job_result = seq, None
            self._ack(seq, us.ST_DONE)
        elif cmd == us.CMD_PATH_POINTS:
            start, n = int(a[0]), int(a[1])
            if not (0 <= n <= us.PATH_CHUNK) or start < 0 or start + n > us.MAX_PATH:
                raise ValueError("bad path chunk")
            if start == 0:
                self._path.clear()
            for j in range(n):
                self._path[start + j] = (a[2 + 2 * j], a[3 + 2 * j])
            self._ack(seq, us.ST_DONE)
        elif cmd == us.CMD_FORCE_PATH:
            n = int(a[4])
            if n < 1 or any(i not in self._path for i in range(n)):
                raise ValueError("force path without its points")
            z = (self._base_inv @ st.tcp_pose).position[2]
            world_xy = np.array([(self.base @ Pose((x, y, z))).position[:2]
                                 for x, y in (self._path[i] for i in range(n))])

            def result(r: dict) -> None:
                self.out_double[R + 0] = float(r.get("duration_s", 0.0))
                self.out_double[R + 1] = float(r.get("mean_force_n", 0.0))
                self.out_double[R + 2] = float(r.get("path_length_m", 0.0))
                self.out_double[R + 3] = float(r.get("contact_fraction", 0.0))

            self._motion(seq, cmd, self.arm.force_path(world_xy, a[0], a[1], a[2], a[3]), result)
        elif cmd == us.CMD_UNTIL_CONTACT:
            d = self._to_world_dir(a[0:3])

            def result(r) -> None:
                self.out_double[R + 0] = 1.0 if r.contact else 0.0
                self.out_double[R + 1] = float(r.travelled)
                self.out_double[R + 2] = float(-np.dot(r.wrench.force, d))

            self._motion(seq, cmd, self.arm.guarded_move(d, a[3], a[4], a[5]), result)
        elif cmd == us.CMD_STOP:
            self._cancel_job()
            self.arm.stop()
            self._ack(seq, us.ST_DONE)
        else:
            self._ack(seq, us.ST_REJECTED, us.ERR_UNKNOWN_CMD)

    # --- RTDE server -----------------------------------------------------------------------
    def _send(self, s: _Session, ptype: int, payload: bytes) -> None:
        if self.faults.silent:
            return
        data = rtde.pack_package(ptype, payload)
        if self.faults.take_corrupt():
            b = bytearray(data)
            b[2] ^= 0xFF  # package type byte: no longer a known type
            data = bytes(b)
        if self.reply_filter is not None:
            data = self.reply_filter(data)
        with s.lock:
            try:
                s.conn.sendall(data)
            except OSError:
                s.started = False

    def _reply(self, s: _Session, ptype: int, payload: bytes) -> None:
        if self.faults.delay_s > 0:
            time.sleep(self.faults.delay_s)
        self._send(s, ptype, payload)

    def _rtde_conn(self, conn: socket.socket) -> None:
        s = _Session(conn)
        with self._slock:
            self._sessions.append(s)
        buf = b""
        conn.settimeout(0.2)
        try:
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(65536)
                except socket.timeout:
                    continue
                if not chunk:
                    return
                buf += chunk
                while len(buf) >= 3:
                    size, ptype = rtde.HEADER.unpack_from(buf, 0)
                    if size < 3:
                        return  # garbage: a controller drops the client
                    if len(buf) < size:
                        break
                    payload, buf = buf[3:size], buf[size:]
                    self._rtde_request(s, ptype, payload)
        finally:
            s.started = False
            with self._slock:
                self._sessions.remove(s)
                for n in [n for n, o in self._input_owner.items() if o is s]:
                    del self._input_owner[n]

    def _rtde_request(self, s: _Session, ptype: int, payload: bytes) -> None:
        if ptype == rtde.REQUEST_PROTOCOL_VERSION:
            ok = len(payload) == 2 and struct.unpack(">H", payload)[0] in (1, 2)
            if ok:
                s.version = struct.unpack(">H", payload)[0]
            self._reply(s, ptype, bytes([1 if ok else 0]))
        elif ptype == rtde.GET_URCONTROL_VERSION:
            self._reply(s, ptype, struct.pack(">IIII", *self.version))
        elif ptype == rtde.SETUP_OUTPUTS:
            if len(payload) < 8:
                self._reply(s, ptype, bytes([0]))
                return
            freq = struct.unpack(">d", payload[:8])[0]
            names = payload[8:].decode("ascii", "replace").split(",")
            types = [rtde.FIELD_TYPES.get(n, "NOT_FOUND") for n in names]
            ok = "NOT_FOUND" not in types and 0 < freq <= self.rate_hz
            rid = 1 if ok else 0
            if ok:
                s.output = rtde.Recipe(rid, names, types)
                s.decimate = max(1, round(self.rate_hz / freq))
            self._reply(s, ptype, bytes([rid]) + ",".join(types).encode())
        elif ptype == rtde.SETUP_INPUTS:
            names = payload.decode("ascii", "replace").split(",")
            types = []
            with self._slock:  # an input register belongs to one RTDE session at a time
                for n in names:
                    t = rtde.FIELD_TYPES.get(n, "NOT_FOUND") if n.startswith("input_") \
                        else "NOT_FOUND"
                    if t != "NOT_FOUND" and self._input_owner.get(n, s) is not s:
                        t = "IN_USE"
                    types.append(t)
                ok = "NOT_FOUND" not in types and "IN_USE" not in types
                if ok:
                    for n in names:
                        self._input_owner[n] = s
            rid = len(s.inputs) + 2 if ok else 0
            if ok:
                s.inputs[rid] = rtde.Recipe(rid, names, types)
            self._reply(s, ptype, bytes([rid]) + ",".join(types).encode())
        elif ptype == rtde.START:
            s.started = s.output is not None
            self._reply(s, ptype, bytes([1 if s.started else 0]))
        elif ptype == rtde.PAUSE:
            s.started = False
            self._reply(s, ptype, bytes([1]))
        elif ptype == rtde.TEXT_MESSAGE:
            pass  # shown in the controller log; nothing to answer
        elif ptype == rtde.DATA_PACKAGE:
            if not payload or payload[0] not in s.inputs:
                return
            rec = s.inputs[payload[0]]
            if len(payload) - 1 != rec.size:
                return
            vals = rec.unpack(payload[1:])
            with self.lock:
                for n, v in vals.items():
                    idx = int(n.rsplit("_", 1)[1])
                    if n.startswith("input_int_register_"):
                        self.in_int[idx] = v
                    elif n.startswith("input_double_register_"):
                        self.in_double[idx] = v

    # --- secondary interface: program upload ---------------------------------------------------
    def _script_conn(self, conn: socket.socket) -> None:
        conn.settimeout(0.5)
        chunks = []
        while True:
            try:
                c = conn.recv(65536)
            except socket.timeout:
                break
            if not c:
                break
            chunks.append(c)
        text = b"".join(chunks).decode("utf-8", "replace")
        self.programs_received.append(text)
        if self.robot_mode != ROBOT_MODE_RUNNING:
            return  # a real controller refuses to run a program with brakes engaged
        if us.parse_header(text) == us.PROGRAM_VERSION:
            self._start_program(text)

    # --- dashboard ---------------------------------------------------------------------------
    def _dash_conn(self, conn: socket.socket) -> None:
        conn.settimeout(0.2)
        conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
        buf = b""
        while not self._stop.is_set():
            try:
                c = conn.recv(4096)
            except socket.timeout:
                continue
            if not c:
                return
            buf += c
            while b"\n" in buf:
                line, _, buf = buf.partition(b"\n")
                reply = self._dash(line.decode("utf-8", "replace").strip())
                if self.faults.silent:
                    continue
                if self.faults.delay_s > 0:
                    time.sleep(self.faults.delay_s)
                conn.sendall((reply + "\n").encode())
                if reply == "Disconnected":
                    return

    def _dash(self, cmd: str) -> str:
        c = cmd.lower()
        names = {3: "POWER_OFF", 5: "IDLE", 7: "RUNNING"}
        if c == "power on":
            if self.robot_mode == ROBOT_MODE_POWER_OFF:
                self.robot_mode = ROBOT_MODE_IDLE
            return "Powering on"
        if c == "power off":
            self.stop_program()
            self.robot_mode = ROBOT_MODE_POWER_OFF
            return "Powering off"
        if c == "brake release":
            if self.robot_mode == ROBOT_MODE_POWER_OFF:
                return "Brake release failed: robot is powered off"
            self.robot_mode = ROBOT_MODE_RUNNING
            return "Brake releasing"
        if c == "unlock protective stop":
            with self.lock:
                if not self.arm.state().protective_stop:
                    return ("Cannot unlock protective stop until 5s after occurrence. "
                            "Always inspect cause of protective stop before unlocking")
                self.arm.reset_protective_stop()
            return "Protective stop releasing"
        if c == "close safety popup":
            return "closing safety popup"
        if c == "stop":
            self.stop_program()
            return "Stopped"
        if c == "play":
            if self.programs_received and us.parse_header(self.programs_received[-1]):
                self._start_program(self.programs_received[-1])
                return "Starting program"
            return "Failed to execute: play"
        if c == "robotmode":
            return f"Robotmode: {names.get(self.robot_mode, str(self.robot_mode))}"
        if c == "safetystatus":
            with self.lock:
                ps = self.arm.state().protective_stop
            return "Safetystatus: " + ("PROTECTIVE_STOP" if ps else
                                       "FAULT" if self.faults.fault_code else "NORMAL")
        if c == "programstate":
            return ("PLAYING " if self.program_running else "STOPPED ") + us.PROGRAM_NAME
        if c == "running":
            return f"Program running: {'true' if self.program_running else 'false'}"
        if c == "polyscopeversion":
            return "URSoftware {}.{}.{}.{} (emulated)".format(*self.version)
        if c == "quit":
            return "Disconnected"
        return f"could not understand: '{cmd}'"




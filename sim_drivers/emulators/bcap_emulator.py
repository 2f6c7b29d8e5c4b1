"""Denso RC8 b-CAP emulator (TCP, loopback): answers the b-CAP functions our `DensoArm` uses,
backed by any `drivers.interfaces.Arm` (the pybullet SimArm in HIL, `KinematicArm` in tests).

Protocol facts as in `drivers.denso.bcap` (DENSORobot/orin_bcap, orin_bcap_python_samples,
denso_robot_ros). Robot_Execute commands served: TakeArm, GiveArm, Motor, ExtSpeed, CurPos, CurJnt,
MotionComplete, P2J, J2P, slvChangeMode, slvMove, slvSendFormat, slvRecvFormat. Robot_Move comp 1
(PTP) and 2 (linear) with the pose as string or list; option "NEXT" returns at once, otherwise the
reply is S_EXECUTING every `executing_interval` s until the motion ends. Robot_Halt stops.

Controller_Execute "ClearError" resets a protective stop. Error HRESULTs for arm-state violations
(not taken, motor off, unreachable, motion failed, slave mode, taken elsewhere, protective stop) are
this emulator's own choice in the 0x835000xx range, since we could not read the RC8 error list;
adapters treat any negative HRESULT as a typed error carrying the code, so this is harmless.

Fault hooks (`faults.FaultHooks`): delay_s, silent, corrupt, fault_code (every robot call fails with
that HRESULT), drop(); plus `reply_filter` (a test hook that rewrites reply bytes: short packets,
wrong lengths, unknown types).
"""
from __future__ import annotations

import socket
import struct
import time
from contextlib import nullcontext
from typing import Any, Callable


from drivers.denso import bcap
from drivers.denso.poses import deg_to_joints, joints_to_deg, p_to_pose, parse_pose, pose_to_p
from drivers.errors import DriverError, ProtectiveStop, ProtocolError
from drivers.interfaces import Arm
from drivers.types import JobState, Pose

from .faults import FaultHooks, corrupt_bytes
from .tcpserver import TCPServer


def _u32_to_i32(v: int) -> int:
    return struct.unpack("<i", struct.pack("<I", v & 0xFFFFFFFF))[0]


E_NOT_TAKEN = _u32_to_i32(0x83500001)
E_MOTOR_OFF = _u32_to_i32(0x83500002)
E_UNREACHABLE = _u32_to_i32(0x83500003)
E_MOTION_FAILED = _u32_to_i32(0x83500004)
E_SLAVE_MODE = _u32_to_i32(0x83500005)
E_TAKEN_ELSEWHERE = _u32_to_i32(0x83500006)
E_PROTECTIVE_STOP = _u32_to_i32(0x83500007)

H_CONTROLLER, H_ROBOT = 1, 2


class _Failure(Exception):
    def __init__(self, hresult: int):
        self.hresult = hresult


class BCAPEmulator:
    def __init__(self, backing: Arm, lock: Any = None, host: str = "127.0.0.1", port: int = 0,
                 base: Pose = Pose(), euler: str = "xyz", max_joint_speed: float = 3.0,
                 max_linear_speed: float = 1.0, slave_cycle: float = 0.008,
                 executing_interval: float = 0.1, faults: FaultHooks | None = None,
                 state_source: Callable[[], Any] | None = None):
        self.arm = backing
        self.lock = lock if lock is not None else nullcontext()
        # the arm's state as of the last world step, read without the lock (realtime.LatestState);
        # None: `arm.state()` under the lock
        self.state_source = state_source
        self.base = base
        self.euler = euler
        self.max_joint_speed = max_joint_speed
        self.max_linear_speed = max_linear_speed
        self.slave_cycle = slave_cycle
        self.slave_wait_limit_s = 0.5
        self.executing_interval = executing_interval
        self.faults = faults or FaultHooks()
        self.reply_filter: Callable[[bytes], bytes] | None = None
        self.motor_on = False
        self.taken_by: int | None = None
        self.ext_speed = [10.0, 10.0, 10.0]
        self.slave_mode = 0
        self.slave_recv_format = 0  # slvRecvFormat (0: the mode's pose type)
        self._slave_next = 0.0
        self._job = None
        self.requests = 0
        self._closed = False
        self.server = TCPServer(self._handle, host, port, name="bcap-emulator")
        self.faults.on_drop(self.server.drop_all)
        self.host, self.port = self.server.host, self.server.port

    def close(self) -> None:
        if self._closed:  # closed by its adapter and again by the cell's resources
            return
        self._closed = True
        self.server.close()
        with self.lock:
            try:
                self.arm.stop()
            except DriverError:
                pass

    # --- connection ------------------------------------------------------------------------
    def _handle(self, conn: socket.socket) -> None:
        cid = id(conn)
        try:
            while not self.server.stopping:
                try:
                    raw = bcap.read_packet(conn, time.monotonic() + 3600.0)
                    req = bcap.decode_packet(raw)
                except (ProtocolError, bcap.DeviceTimeout, bcap.Disconnected):
                    return  # a controller drops a client that sends garbage
                self.requests += 1
                if self.faults.silent:
                    continue
                self._dispatch(conn, cid, req)
        finally:
            if self.taken_by == cid:  # connection lost: the controller takes the arm back
                self.taken_by = None
                with self.lock:
                    self.arm.stop()

    def _send(self, conn: socket.socket, serial: int, code: int, args: list) -> None:
        if self.faults.delay_s > 0:
            time.sleep(self.faults.delay_s)
        data = bcap.encode_packet(bcap.Packet(serial, code, args))
        if self.faults.take_corrupt():
            data = corrupt_bytes(data)
        if self.reply_filter is not None:
            data = self.reply_filter(data)
        conn.sendall(data)

    def _dispatch(self, conn: socket.socket, cid: int, req: bcap.Packet) -> None:
        try:
            if req.code == bcap.ID_ROBOT_MOVE and not self._is_next(req.args):
                self._blocking_move(conn, cid, req)
                return
            out = self._call(cid, req.code, req.args)
            self._send(conn, req.serial, bcap.S_OK, out)
        except _Failure as f:
            self._send(conn, req.serial, f.hresult, [])

    @staticmethod
    def _is_next(args: list) -> bool:
        return len(args) >= 4 and isinstance(args[3], str) and "NEXT" in args[3].upper()

    # --- functions -------------------------------------------------------------------------
    def _call(self, cid: int, fid: int, args: list) -> list:
        if fid == bcap.ID_SERVICE_START or fid == bcap.ID_SERVICE_STOP:
            return []
        if fid == bcap.ID_CONTROLLER_CONNECT:
            if len(args) != 4:
                raise _Failure(bcap.E_INVALIDARG)
            return [H_CONTROLLER]
        if fid == bcap.ID_CONTROLLER_DISCONNECT:
            return []
        if fid == bcap.ID_CONTROLLER_EXECUTE:
            self._handle_arg(args, H_CONTROLLER)
            if len(args) >= 2 and isinstance(args[1], str) and args[1].lower() == "clearerror":
                with self.lock:
                    self.arm.reset_protective_stop()
                return [None]
            raise _Failure(bcap.E_NOTIMPL)
        if fid == bcap.ID_CONTROLLER_GETROBOT:
            self._handle_arg(args, H_CONTROLLER)
            return [H_ROBOT]
        if fid in (bcap.ID_ROBOT_EXECUTE, bcap.ID_ROBOT_MOVE, bcap.ID_ROBOT_HALT,
                   bcap.ID_ROBOT_RELEASE):
            self._handle_arg(args, H_ROBOT)
            if self.faults.fault_code is not None:
                raise _Failure(_u32_to_i32(self.faults.fault_code))
            if fid == bcap.ID_ROBOT_RELEASE:
                return []
            if fid == bcap.ID_ROBOT_HALT:
                with self.lock:
                    self.arm.stop()
                return []
            if fid == bcap.ID_ROBOT_MOVE:
                self._start_move(cid, args)
                return []
            if len(args) < 2 or not isinstance(args[1], str):
                raise _Failure(bcap.E_INVALIDARG)
            return [self._execute(cid, args[1], args[2] if len(args) > 2 else None)]
        raise _Failure(bcap.E_NOTIMPL)

    @staticmethod
    def _handle_arg(args: list, expected: int) -> None:
        if not args or args[0] != expected:
            raise _Failure(bcap.E_HANDLE)

    def _require_arm(self, cid: int, motor: bool = True) -> None:
        if self.taken_by != cid:
            raise _Failure(E_NOT_TAKEN if self.taken_by is None else E_TAKEN_ELSEWHERE)
        if motor and not self.motor_on:
            raise _Failure(E_MOTOR_OFF)
        if motor and self._state().protective_stop:
            with self.lock:  # the snapshot may be a step old (a reset just now): ask the arm
                if self.arm.state().protective_stop:
                    raise _Failure(E_PROTECTIVE_STOP)

    def _state(self) -> Any:
        if self.state_source is not None:
            return self.state_source()
        with self.lock:
            return self.arm.state()

    def _current_p(self) -> list[float]:
        pose = self._state().tcp_pose
        return pose_to_p(self.base.inverse() @ pose, self.euler) + [-1.0]

    def _current_j(self) -> list[float]:
        q = self._state().joint_positions
        return joints_to_deg(q) + [0.0, 0.0]

    def _execute(self, cid: int, cmd: str, param: Any) -> Any:
        c = cmd.lower()
        if c == "takearm":
            if self.taken_by not in (None, cid):
                raise _Failure(E_TAKEN_ELSEWHERE)
            self.taken_by = cid
            return None
        if c == "givearm":
            if self.taken_by == cid:
                self.taken_by = None
            return None
        if c == "motor":
            self._require_arm(cid, motor=False)
            on = param[0] if isinstance(param, list) else param
            self.motor_on = bool(on)
            if not self.motor_on:
                with self.lock:
                    self.arm.stop()
            return None
        if c == "extspeed":
            vals = param if isinstance(param, list) else [param]
            try:
                vals = [float(v) for v in vals]
            except (TypeError, ValueError):
                raise _Failure(bcap.E_INVALIDARG) from None
            if not vals or not all(0 < v <= 100 for v in vals):
                raise _Failure(bcap.E_INVALIDARG)
            self.ext_speed = (vals + self.ext_speed[len(vals):])[:3]
            return None
        if c == "curpos":
            return self._current_p()
        if c == "curjnt":
            return self._current_j()
        if c == "motioncomplete":
            job = self._job
            if job is None:
                return 1
            with self.lock:
                st = job.poll()
            if st is JobState.RUNNING:
                return 0
            if st is JobState.FAILED:
                self._job = None
                raise _Failure(E_PROTECTIVE_STOP if isinstance(job.error, ProtectiveStop)
                               else E_MOTION_FAILED)
            return 1
        if c == "p2j":
            try:
                pose = self.base @ p_to_pose(param, self.euler)
            except (TypeError, ValueError):
                raise _Failure(bcap.E_INVALIDARG) from None
            with self.lock:
                q = self.arm.inverse_kinematics(pose, self.arm.state().joint_positions)
            if q is None:
                raise _Failure(E_UNREACHABLE)
            return joints_to_deg(q)
        if c == "j2p":
            try:
                q = deg_to_joints(param)
            except (TypeError, ValueError):
                raise _Failure(bcap.E_INVALIDARG) from None
            with self.lock:
                pose = self.arm.forward_kinematics(q)
            return pose_to_p(self.base.inverse() @ pose, self.euler) + [-1.0]
        if c == "slvsendformat":
            return None
        if c == "slvrecvformat":
            # 0 (the mode's pose type), 1 P, 2 J, 4 P + J; flag 0x10 adds a timestamp (ms of
            # the world's time). T (3, 5) and the I/O / current flags are not emulated
            fmt = int(param[0] if isinstance(param, list) else (param or 0))
            if (fmt & 0xF) not in (0, 1, 2, 4) or fmt & ~0x1F:
                raise _Failure(bcap.E_INVALIDARG)
            self.slave_recv_format = fmt
            return None
        if c == "slvchangemode":
            mode = int(param[0] if isinstance(param, list) else (param or 0))
            self._require_arm(cid, motor=mode != 0)  # leaving slave mode is always allowed
            if mode != 0 and ((mode & 0xF) not in (1, 2) or (mode >> 8) not in (0, 1, 2)):
                raise _Failure(bcap.E_INVALIDARG)
            if mode == 0 and self.slave_mode:
                ending = getattr(self.arm, "servo_stop", None)
                if ending is not None:
                    with self.lock:
                        ending()
            self.slave_mode = mode
            self._slave_next = time.monotonic()
            # leaving slave mode does not stop the arm: it finishes tracking the last set-point
            # (on the controller that is one cycle away; Robot_Halt stops at once)
            return None
        if c == "slvmove":
            return self._slave_move(cid, param)
        raise _Failure(bcap.E_NOTIMPL)

    def _slave_move(self, cid: int, param: Any) -> list[float]:
        self._require_arm(cid)
        if self.slave_mode == 0:
            raise _Failure(E_SLAVE_MODE)
        if not isinstance(param, list) or len(param) < 6:
            raise _Failure(bcap.E_INVALIDARG)
        kind = self.slave_mode & 0xF
        with self.lock:
            if kind == 2:
                q = deg_to_joints(param)
            else:
                pose = self.base @ p_to_pose(param, self.euler)
                q = self.arm.inverse_kinematics(pose, self.arm.state().joint_positions)
                if q is None:
                    raise _Failure(E_UNREACHABLE)
            try:
                servo = getattr(self.arm, "servo_joints", None)
                if servo is not None:
                    servo(q)
                else:  # any Arm: a short joint move towards the set-point
                    self._job = self.arm.move_joints(q, self.max_joint_speed, 10.0)
            except ProtectiveStop:
                raise _Failure(E_PROTECTIVE_STOP) from None
            except DriverError:
                raise _Failure(E_MOTION_FAILED) from None
        if (self.slave_mode >> 8) == 2:  # mode 2: synchronous with wait, paced by the cycle
            backlog = getattr(self.arm, "servo_backlog", None)
            if backlog is not None:
                # the controller's cycle is the backing arm's: return once the set-point buffer
                # is down to its depth again, so a world stepped slower than real time paces
                # the client instead of piling set-points up (bounded: a stalled world is the
                # adapter's timeout, not a hang here)
                depth = getattr(self.arm, "DEPTH", 2)
                deadline = time.monotonic() + self.slave_wait_limit_s
                while time.monotonic() < deadline:
                    # a buffer length, read without the world lock: polling under it made the
                    # stepper yield to this thread every step
                    if backlog() < depth:
                        break
                    time.sleep(0.001)
            else:
                self._slave_next = max(self._slave_next + self.slave_cycle,
                                       time.monotonic() - 0.1)
                delay = self._slave_next - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
        return self._slave_reply(kind)

    def _slave_reply(self, kind: int) -> Any:
        """What slvMove returns: the current position in slvRecvFormat's layout (P: 7 values,
        J: 8, P + J: [P, J]; with the 0x10 flag a timestamp in ms after them); format 0 is the
        mode's own pose type. The layouts of 4 and 0x10 are our reading of the ROS driver's
        receive-format constants, UNVERIFIED against DENSO's manual."""
        fmt = self.slave_recv_format
        base = fmt & 0xF or (2 if kind == 2 else 1)
        st = self._state()
        p = pose_to_p(self.base.inverse() @ st.tcp_pose, self.euler) + [-1.0]
        j = joints_to_deg(st.joint_positions) + [0.0, 0.0]
        if base == 4:
            out: list = [p, j]
        elif base == 2:
            out = j[:6] if not fmt else j
        else:
            out = p
        if fmt & 0x10:
            stamp = int(round(1000.0 * float(getattr(st, "stamp", 0.0) or 0.0)))
            out = (out if base == 4 else [out]) + [stamp]
        return out

    def _start_move(self, cid: int, args: list):
        self._require_arm(cid)
        if self.slave_mode:
            raise _Failure(E_SLAVE_MODE)
        if len(args) < 3 or not isinstance(args[1], int):
            raise _Failure(bcap.E_INVALIDARG)
        comp = args[1]
        try:
            kind, vals = parse_pose(args[2])
        except ValueError:
            raise _Failure(bcap.E_INVALIDARG) from None
        frac = self.ext_speed[0] / 100.0
        with self.lock:
            seed = self.arm.state().joint_positions
            if kind == "J":
                q = deg_to_joints(vals)
                pose = self.arm.forward_kinematics(q)
            elif kind == "P":
                pose = self.base @ p_to_pose(vals, self.euler)
                q = self.arm.inverse_kinematics(pose, seed)
                if q is None:
                    raise _Failure(E_UNREACHABLE)
            else:
                raise _Failure(bcap.E_INVALIDARG)
            if comp == 1:
                job = self.arm.move_joints(q, self.max_joint_speed * frac, 10.0)
            elif comp == 2:
                job = self.arm.move_linear(pose, self.max_linear_speed * frac, 2.0)
            else:
                raise _Failure(bcap.E_NOTIMPL)
            if job.poll() is JobState.FAILED:
                raise _Failure(E_MOTION_FAILED)
        self._job = job
        return job

    def _blocking_move(self, conn: socket.socket, cid: int, req: bcap.Packet) -> None:
        job = self._start_move(cid, req.args)
        while True:
            with self.lock:
                st = job.poll()
            if st is JobState.SUCCEEDED:
                self._send(conn, req.serial, bcap.S_OK, [])
                return
            if st is not JobState.RUNNING:
                code = E_PROTECTIVE_STOP if isinstance(job.error, ProtectiveStop) \
                    else E_MOTION_FAILED
                self._send(conn, req.serial, code, [])
                return
            time.sleep(self.executing_interval)
            if job.state is JobState.RUNNING:
                self._send(conn, req.serial, bcap.S_EXECUTING, [])

"""A small kinematic six-axis arm implementing `drivers.interfaces.Arm`, to back the protocol
emulators where the pybullet `SimArm` is not wanted (protocol tests, benchmarks).

It is a double with honest behaviour, not a stub: joint and Cartesian motions are interpolated at
the commanded speed and stepped by a clock (`step(dt)`), joint limits and speed limits are checked,
and the world holds one horizontal contact surface (a spring of stiffness `surface_stiffness` N/m
at height `surface_z`) so that guarded moves and force-controlled paths see a contact force, which
`tcp_wrench()` reports (the RTDE emulator streams it as actual_TCP_force). A contact force above
`max_contact_force` raises a protective stop, as the real arm does.
"""
from __future__ import annotations


import threading
from typing import Callable, Sequence

import numpy as np

from drivers.errors import InvalidCommand, ProtectiveStop
from drivers.interfaces import Arm
from drivers.job import Job
from drivers.types import ArmState, ContactResult, JointTrajectory, Pose, Wrench
from drivers.ur.kinematics import URKinematics, pose_matrix, slerp

HOME_Q = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)


class _Motion:
    """One motion in progress: `advance(dt)` returns True when finished."""

    def __init__(self, job: Job, advance: Callable[[float], bool]):
        self.job = job
        self.advance = advance


class KinematicArm(Arm):
    def __init__(self, name: str = "arm", kinematics: URKinematics | None = None,
                 q0: Sequence[float] = HOME_Q, surface_z: float | None = None,
                 surface_stiffness: float = 2.0e4, max_contact_force: float = 150.0,
                 max_joint_speed: float = 3.14):
        super().__init__(name)
        self.kin = kinematics or URKinematics()
        self.q = np.array(q0, dtype=float)
        self.qd = np.zeros(6)
        self.surface_z = surface_z
        self.k = surface_stiffness
        self.max_contact_force = max_contact_force
        self.max_joint_speed = max_joint_speed
        self.t = 0.0
        self._motion: _Motion | None = None
        self._fk_key: bytes | None = None
        self._fk_pose = Pose()
        self._v = 0.0
        self._pstop = False
        self._lock = threading.RLock()
        self.connected = True

    # --- clock ------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        with self._lock:
            self.t += dt
            q_prev = self.q.copy()
            m = self._motion
            if m is not None and not self._pstop:
                try:
                    if m.advance(dt):
                        self._motion = None
                except (ProtectiveStop, InvalidCommand) as e:
                    m.job.fail(e)
                    self._motion = None
            self.qd = (self.q - q_prev) / dt if dt > 0 else np.zeros(6)
            self._v = float(np.linalg.norm(self._jac_pos(self.q) @ self.qd)) if self.qd.any() \
                else 0.0
            f = self.contact_force()
            if f > self.max_contact_force and not self._pstop:
                self._pstop = True
                if self._motion is not None:
                    self._motion.job.fail(ProtectiveStop(
                        f"contact force {f:.0f} N above {self.max_contact_force:.0f} N",
                        device=self.name))
                    self._motion = None

    # --- contact model ----------------------------------------------------------------------
    def tcp_pose(self) -> Pose:
        key = self.q.tobytes()
        if self._fk_key != key:
            self._fk_key, self._fk_pose = key, self.kin.fk(self.q)
        return self._fk_pose

    def _track(self, target: Pose) -> np.ndarray:
        """One damped-least-squares step from the current joints toward `target` (the
        differential IK a controller runs every cycle), or a full solve if it is far off."""
        m_t = pose_matrix(target)
        J, m = self.kin.jacobian(self.q)
        base = self.kin._base_m
        m = base @ m
        Rb = base[:3, :3]
        Jw = np.vstack([Rb @ J[:3], Rb @ J[3:]])
        e = np.concatenate([m_t[:3, 3] - m[:3, 3], self.kin._log(m_t[:3, :3] @ m[:3, :3].T)])
        if np.linalg.norm(e) > 0.05:
            q = self.kin.ik(target, self.q, max_iter=30)
            if q is None:
                raise InvalidCommand("path leaves the workspace", device=self.name)
            return q
        return self.q + Jw.T @ np.linalg.solve(Jw @ Jw.T + 1e-6 * np.eye(6), e)

    def penetration(self) -> float:
        if self.surface_z is None:
            return 0.0
        return max(0.0, self.surface_z - self.tcp_pose().position[2])

    def contact_force(self) -> float:
        return self.k * self.penetration()

    def tcp_wrench(self) -> Wrench:
        """Contact wrench on the tool in the world frame (the surface pushes up: +Z)."""
        return Wrench((0.0, 0.0, self.contact_force()), (0.0, 0.0, 0.0), self.t)

    # --- Arm interface ----------------------------------------------------------------------
    def state(self) -> ArmState:
        with self._lock:
            return ArmState(self.tcp_pose(), tuple(self.q), tuple(self.qd), self._v,
                            self._pstop, self.t)

    def _jac_pos(self, q: np.ndarray) -> np.ndarray:
        J, _ = self.kin.jacobian(q)
        return self.kin._base_m[:3, :3] @ J[:3]

    def _start(self, description: str, advance: Callable[[float], bool]) -> Job:
        job = Job(description, on_cancel=self._halt, device=self.name)
        with self._lock:
            if self._pstop:
                job.fail(ProtectiveStop("arm is in protective stop", device=self.name))
                return job
            if self._motion is not None:
                self._motion.job.cancel()
            self._motion = _Motion(job, advance)
        return job

    def _halt(self) -> None:
        with self._lock:
            self._motion = None
            self.qd = np.zeros(6)

    def _check_limits(self, q: np.ndarray) -> None:
        if np.any(q < self.kin.lower) or np.any(q > self.kin.upper):
            raise InvalidCommand(f"joint target {np.round(q, 3).tolist()} outside the limits",
                                 device=self.name)

    def move_joints(self, q: Sequence[float], speed: float, accel: float) -> Job:
        target = np.asarray(q, dtype=float)
        try:
            self._check_limits(target)
        except InvalidCommand as e:
            return _failed("move_joints", e)
        speed = min(float(speed), self.max_joint_speed)
        holder: dict = {}

        def advance(dt: float) -> bool:
            d = target - self.q
            n = float(np.max(np.abs(d)))
            stepmax = speed * dt
            if n <= stepmax:
                self.q = target.copy()
                holder["job"].succeed(self.state_nolock())
                return True
            self.q = self.q + d * (stepmax / n)
            return False

        job = self._start(f"move_joints {np.round(target, 3).tolist()}", advance)
        holder["job"] = job
        return job

    def state_nolock(self) -> ArmState:
        return ArmState(self.tcp_pose(), tuple(self.q), tuple(self.qd), 0.0, self._pstop, self.t)

    def move_linear(self, pose: Pose, speed: float, accel: float) -> Job:
        with self._lock:
            start = self.tcp_pose()
            q_end = self.kin.ik(pose, self.q)
        if q_end is None:
            return _failed("move_linear", InvalidCommand(f"pose {pose.position} unreachable",
                                                         device=self.name))
        dist = start.distance_to(pose)
        ang = start.angle_to(pose)
        duration = max(dist / max(speed, 1e-6), ang / 1.0, 1e-3)
        holder: dict = {"s": 0.0}
        p0, p1 = np.array(start.position), np.array(pose.position)

        def advance(dt: float) -> bool:
            holder["s"] = min(1.0, holder["s"] + dt / duration)
            s = holder["s"]
            target = Pose(tuple(p0 + s * (p1 - p0)), tuple(slerp(start.quaternion,
                                                                 pose.quaternion, s)))
            self.q = self._track(target)
            if s >= 1.0:
                self.q = q_end if self.kin.fk(q_end).distance_to(pose) < 1e-6 else \
                    self._track(pose)
                holder["job"].succeed(self.state_nolock())
                return True
            return False

        job = self._start(f"move_linear {tuple(round(v, 4) for v in pose.position)}", advance)
        holder["job"] = job
        return job

    def execute_trajectory(self, trajectory: JointTrajectory) -> Job:
        pos = np.asarray(trajectory.positions, dtype=float)
        for row in pos:
            try:
                self._check_limits(row)
            except InvalidCommand as e:
                return _failed("execute_trajectory", e)
        holder: dict = {"t": 0.0}

        def advance(dt: float) -> bool:
            holder["t"] += dt
            self.q = trajectory.sample(holder["t"])
            if holder["t"] >= trajectory.duration:
                holder["job"].succeed(self.state_nolock())
                return True
            return False

        job = self._start(f"execute_trajectory {trajectory.duration:.2f}s", advance)
        holder["job"] = job
        return job

    def servo_joints(self, q: Sequence[float]) -> None:
        """Streamed set-point (servoJ): jump toward `q` at the next step, speed-limited."""
        target = np.asarray(q, dtype=float)
        self._check_limits(target)
        with self._lock:
            if self._pstop:
                raise ProtectiveStop("arm is in protective stop", device=self.name)
            self._servo_target = target

            def advance(dt: float) -> bool:
                d = self._servo_target - self.q
                n = float(np.max(np.abs(d)))
                stepmax = self.max_joint_speed * dt
                self.q = self._servo_target.copy() if n <= stepmax else self.q + d * (stepmax / n)
                return False

            if self._motion is None or getattr(self._motion, "servo", False) is False:
                if self._motion is not None:
                    self._motion.job.cancel()
                self._motion = _Motion(Job("servo", device=self.name), advance)
                self._motion.servo = True  # type: ignore[attr-defined]

    def guarded_move(self, direction: Sequence[float], speed: float, max_distance: float,
                     force_threshold: float) -> Job:
        d = np.asarray(direction, dtype=float)
        if np.linalg.norm(d) < 1e-9:
            return _failed("guarded_move", InvalidCommand("zero direction", device=self.name))
        d = d / np.linalg.norm(d)
        with self._lock:
            start = self.tcp_pose()
        holder: dict = {"s": 0.0}

        def advance(dt: float) -> bool:
            holder["s"] = min(max_distance, holder["s"] + speed * dt)
            self.q = self._track(start.translated(*(d * holder["s"])))
            w = self.tcp_wrench()
            f_along = -float(np.dot(w.force, d))  # the surface pushes against the motion
            if f_along >= force_threshold or holder["s"] >= max_distance:
                holder["job"].succeed(ContactResult(f_along >= force_threshold,
                                                    self.tcp_pose(), w, holder["s"]))
                return True
            return False

        job = self._start("guarded_move", advance)
        holder["job"] = job
        return job

    def force_path(self, waypoints_xy: np.ndarray, normal_force: float, speed: float,
                   time_limit: float, max_depth: float = 0.02) -> Job:
        wp = np.asarray(waypoints_xy, dtype=float).reshape(-1, 2)
        with self._lock:
            start = self.tcp_pose()
        z0 = start.position[2]
        seg = np.linalg.norm(np.diff(np.vstack([start.position[:2], wp]), axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        pts = np.vstack([start.position[:2], wp])
        st = {"t": 0.0, "s": 0.0, "z": z0, "f": [], "contact": 0, "n": 0}

        def advance(dt: float) -> bool:
            st["t"] += dt
            st["s"] = min(cum[-1], st["s"] + speed * dt)
            i = int(np.searchsorted(cum, st["s"], side="right") - 1)
            i = min(i, len(pts) - 2) if len(pts) > 1 else 0
            if len(pts) > 1 and cum[i + 1] > cum[i]:
                a = (st["s"] - cum[i]) / (cum[i + 1] - cum[i])
                xy = pts[i] + a * (pts[i + 1] - pts[i])
            else:
                xy = pts[-1]
            # admittance along -Z: move down when the force is below the set-point
            f = self.contact_force()
            st["z"] -= 0.5 * (normal_force - f) / self.k if f > 0 else speed * dt * 0.5
            if z0 - st["z"] > max_depth:
                raise InvalidCommand(f"force path went {z0 - st['z']:.3f} m below its start "
                                     f"(max_depth {max_depth})", device=self.name)
            self.q = self._track(Pose((xy[0], xy[1], st["z"]), start.quaternion))
            st["n"] += 1
            st["f"].append(f)
            st["contact"] += int(f > 0.1 * normal_force)
            if st["s"] >= cum[-1] or st["t"] >= time_limit:
                holder["job"].succeed({"duration_s": st["t"],
                                       "mean_force_n": float(np.mean(st["f"])),
                                       "path_length_m": float(st["s"]),
                                       "contact_fraction": st["contact"] / st["n"]})
                return True
            return False

        holder: dict = {}
        job = self._start("force_path", advance)
        holder["job"] = job
        return job

    def stop(self) -> None:
        with self._lock:
            m = self._motion
        if m is not None:
            m.job.cancel()
        self._halt()

    def inverse_kinematics(self, pose: Pose, seed: Sequence[float] | None = None
                           ) -> np.ndarray | None:
        return self.kin.ik(pose, seed if seed is not None else self.q)

    def forward_kinematics(self, q: Sequence[float]) -> Pose:
        return self.kin.fk(q)

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.kin.lower.copy(), self.kin.upper.copy()

    def joint_speed_limits(self) -> np.ndarray:
        return np.full(6, self.max_joint_speed)

    def reset_protective_stop(self) -> None:
        with self._lock:
            self._pstop = False


def _failed(what: str, err) -> Job:
    job = Job(what, device=err.device)
    job.fail(err)
    return job


__all__ = ["KinematicArm", "HOME_Q"]


"""`sim.arm`: the simulated six-axis arm (VS060-like or UR5e-like, from the world config).

Control structure (like a robot controller's servo loop, at the physics rate):
- A motion *generator* per job produces the commanded joint setpoint (q_cmd, qd_cmd) each physics
  step; pybullet's joint servos (POSITION_CONTROL with torque limits) track it.
- Joint moves: straight line in joint space with one scalar trapezoidal profile, so every joint
  respects its speed and acceleration limit and all arrive together (no ruckig needed for a
  rest-to-rest line; trajectories from the planner are already timed).
- Cartesian moves, guarded moves and force paths: the desired TCP pose each step is turned into
  joints by damped-least-squares differential IK seeded with the last setpoint; a step that would
  break a joint speed limit is scaled down (the TCP lags rather than the limit breaking).
- Guarded move: stops when the F/T contact force along the direction exceeds the threshold
  (bias taken at the start of the move, as a real program tares before an approach). Braking at
  `limits.guard_stop_decel`; force overshoot <= k_contact * v * (1 sample + v / (2 a)).
- Force path: admittance PI along the tool axis on the measured contact force, XY at speed.
- Safety (the cell's `safety` section): commands outside the workspace box or above max TCP speed
  fail with SafetyLimit before moving; a contact force above max_contact_force (sum of contact
  normal forces on arm, tool and held part) or the e-stop input latches a protective stop
  (jobs fail with ProtectiveStop) until `reset_protective_stop()`.
- `cancel()` / `stop()` brake so that the arm stands still within one tick period; because the
  world is lock-stepped with the executive, "stopped" is reached during the next tick, not inside
  the call (the setpoint stops being advanced at once).
"""
from __future__ import annotations

import bisect
import math
from typing import Any, Callable, Sequence

import numpy as np
import pybullet as p
from pydantic import Field
from scipy.spatial.transform import Rotation

from drivers.errors import (DeviceFault, DriverError, InvalidCommand, ProtectiveStop,
                            SafetyLimit)
from drivers.interfaces import Arm, DeviceOptions
from drivers.job import FailedJob, Job
from drivers.types import ArmState, ContactResult, JointTrajectory, Pose, Wrench

from ..robots import solve
from ..world import SimWorld, _section, world_from_resources
from .ft import wrist_sensor


class ContactLost(DeviceFault):
    """A force-controlled path lost contact with the surface for longer than tolerated."""


_DAMP6 = 1e-6 * np.eye(6)  # damping of the differential IK step

try:  # scipy's own quaternion-of-an-orthogonal-matrix step (private; checked by a test)
    from scipy.spatial.transform._rotation_cy import _from_matrix_orthogonal as _quat_of_orthogonal
except ImportError:  # pragma: no cover - another scipy: the public path below
    _quat_of_orthogonal = None


def pose_from_matrix(T: np.ndarray) -> Pose:
    """`Pose.from_matrix(T)`, the same numbers at a fifth of the cost. scipy's from_matrix
    checks the determinant and the Gram matrix (orthogonal within 1e-12?), orthogonalises by
    SVD only when that fails, then converts; the checks cost ~150 us a call and the arm's state
    is read every tick. An FK product is orthogonal to ~1e-15, so this checks the same with a
    10x tighter margin in plain floats and calls scipy's conversion step directly; anything
    near the limit goes the public way. tests/test_sim_arm.py checks bit equality."""
    R = T[:3, :3]
    if _quat_of_orthogonal is not None:
        (a, b, c), (d, e, f), (g, h, i) = R.tolist()
        det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
        off = max(abs(a * d + b * e + c * f), abs(a * g + b * h + c * i), abs(d * g + e * h + f * i))
        diag = max(abs(a * a + b * b + c * c - 1.0), abs(d * d + e * e + f * f - 1.0),
                   abs(g * g + h * h + i * i - 1.0))
        if det > 0.5 and off < 1e-13 and diag < 1e-13:
            q = _quat_of_orthogonal(np.ascontiguousarray(R, dtype=float))
            return Pose(tuple(T[:3, 3]), tuple(np.asarray(q)))
    return Pose.from_matrix(T)


def _clip(x: float, lo: float, hi: float) -> float:
    """float(np.clip(x, lo, hi)) for floats with lo <= hi (NaN aside)."""
    return lo if x < lo else hi if x > hi else x


def _pose_matrix(pose: Pose | np.ndarray) -> np.ndarray:
    return pose.as_matrix() if isinstance(pose, Pose) else np.asarray(pose, dtype=float)


class Trapezoid:
    """Rest-to-rest scalar profile s(t) in [0, 1] with velocity/acceleration bounds on s."""

    def __init__(self, length: float, vmax: float, amax: float):
        self.length = max(length, 0.0)
        if self.length < 1e-12:
            self.T, self.ta, self.v = 0.0, 0.0, 0.0
            return
        v, a = vmax, amax
        ta = v / a
        if a * ta * ta > self.length:  # triangular: never reaches vmax
            ta = math.sqrt(self.length / a)
            v = a * ta
        self.ta, self.v, self.a = ta, v, a
        self.T = 2 * ta + (self.length - a * ta * ta) / v

    def __call__(self, t: float) -> tuple[float, float]:
        """(distance, speed) at time t."""
        if self.T == 0.0:
            return self.length, 0.0
        t = min(max(t, 0.0), self.T)
        a, ta, v, T = self.a, self.ta, self.v, self.T
        if t < ta:
            return 0.5 * a * t * t, a * t
        if t > T - ta:
            r = T - t
            return self.length - 0.5 * a * r * r, a * r
        return 0.5 * a * ta * ta + v * (t - ta), v


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_quat()


def _matrix_from_quat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class QuatSlerp:
    """Spherical linear interpolation between two orientations (shortest arc); scipy's Slerp
    costs ~1 ms a call, this runs every control cycle."""

    def __init__(self, R0: np.ndarray, R1: np.ndarray):
        q0, q1 = _quat_from_matrix(R0), _quat_from_matrix(R1)
        d = float(q0 @ q1)
        if d < 0.0:
            q1, d = -q1, -d
        self.q0, self.q1 = q0, q1
        self.theta = math.acos(min(1.0, d))

    def __call__(self, s: float) -> np.ndarray:
        s = min(max(s, 0.0), 1.0)
        if self.theta < 1e-6:
            q = self.q0 + s * (self.q1 - self.q0)
        else:
            st = math.sin(self.theta)
            q = (math.sin((1 - s) * self.theta) * self.q0 + math.sin(s * self.theta) * self.q1) / st
        return _matrix_from_quat(q / np.linalg.norm(q))


class Motion:
    """One job's setpoint generator. step() returns True when the motion is complete."""

    def __init__(self, arm: "SimArm", job: Job):
        self.arm, self.job, self.t = arm, job, 0.0

    def step(self, dt: float) -> bool:
        raise NotImplementedError


class JointMotion(Motion):
    def __init__(self, arm: "SimArm", job: Job, q0: np.ndarray, q1: np.ndarray, speed: float,
                 accel: float):
        super().__init__(arm, job)
        self.q0, self.q1 = q0, q1
        dq = np.abs(q1 - q0)
        vmax = np.minimum(speed, arm.vmax)
        amax = np.minimum(accel, arm.amax)
        with np.errstate(divide="ignore"):
            sv = float(np.min(np.where(dq > 1e-12, vmax / dq, np.inf)))
            sa = float(np.min(np.where(dq > 1e-12, amax / dq, np.inf)))
        self.profile = Trapezoid(1.0, sv if math.isfinite(sv) else 1.0,
                                 sa if math.isfinite(sa) else 1.0)
        self._limit_tcp_speed()

    def _limit_tcp_speed(self) -> None:
        """Stretch the profile until the TCP speed along the path stays under the safety limit."""
        vmax_tcp = self.arm.max_tcp_speed
        if vmax_tcp is None or self.profile.T == 0.0:
            return
        for _ in range(4):
            peak = 0.0
            for s in np.linspace(0.0, 1.0, 25):
                q = self.q0 + s * (self.q1 - self.q0)
                J, _ = self.arm.kin.jacobian(q)
                peak = max(peak, float(np.linalg.norm(J[:3] @ (self.q1 - self.q0))) * self.profile.v)
            if peak <= 0.92 * vmax_tcp:
                return
            f = 0.88 * vmax_tcp / peak
            self.profile = Trapezoid(1.0, self.profile.v * f, self.profile.a * f * f)

    def step(self, dt: float) -> bool:
        self.t += dt
        s, sd = self.profile(self.t)
        self.arm.q_cmd = self.q0 + s * (self.q1 - self.q0)
        self.arm.qd_cmd = sd * (self.q1 - self.q0)
        if self.t >= self.profile.T:
            self.job.succeed(self.arm.state())
            return True
        return False


class TrajectoryMotion(Motion):
    def __init__(self, arm: "SimArm", job: Job, traj: JointTrajectory):
        super().__init__(arm, job)
        self.traj = traj

    def step(self, dt: float) -> bool:
        self.t += dt
        q = self.traj.sample(self.t)
        qd = (q - self.arm.q_cmd) / dt
        self.arm.q_cmd, self.arm.qd_cmd = q, qd
        if self.t >= self.traj.duration:
            self.arm.qd_cmd = np.zeros(6)
            self.job.succeed(self.arm.state())
            return True
        return False


class CartesianMixin:
    arm: "SimArm"

    def track(self, T: np.ndarray, dt: float) -> float:
        """Move the setpoint toward TCP pose T by differential IK; returns the fraction of the
        step the joint speed limits allowed (1 = on the path)."""
        arm = self.arm
        # one damped-least-squares step per physics step: the target moves little between steps,
        # so the residual is corrected on the next step (quadratic convergence near the path)
        J, tcp = arm.kin.jacobian(arm.q_cmd)
        arm.R_cmd = tcp[:3, :3]
        e = arm.kin.pose_error(tcp, T)
        total = J.T @ solve(J @ J.T + _DAMP6, e)
        scale = 1.0
        # the speed-limit ratio and the limit test on Python floats: the same IEEE divisions and
        # comparisons as the numpy forms, without ~1.5 us per numpy call on 6-vectors
        over = max(abs(t) / (v * dt) for t, v in zip(total.tolist(), arm._vmax_l))
        if over > 1.0:
            scale = 1.0 / over
            total *= scale
        q_new = arm.q_cmd + total
        if any(q < lo or q > hi for q, lo, hi in zip(q_new.tolist(), arm._lower_l, arm._upper_l)):
            raise InvalidCommand("Cartesian motion runs into a joint limit")
        arm.qd_cmd = total / dt
        arm.q_cmd = q_new
        return scale


class LinearMotion(Motion, CartesianMixin):
    def __init__(self, arm: "SimArm", job: Job, T0: np.ndarray, T1: np.ndarray, speed: float,
                 accel: float, rot_speed: float = 1.5):
        super().__init__(arm, job)
        self.T0, self.T1 = T0, T1
        dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        rots = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
        angle = float(np.linalg.norm((rots[1] * rots[0].inv()).as_rotvec()))
        self.slerp = QuatSlerp(T0[:3, :3], T1[:3, :3])
        # one scalar s in [0,1]: speed-limited by the translation and by the rotation
        sv = min(speed / dist if dist > 1e-9 else np.inf, rot_speed / angle if angle > 1e-9 else np.inf)
        sa = min(accel / dist if dist > 1e-9 else np.inf, 4 * rot_speed / angle if angle > 1e-9 else np.inf)
        self.profile = Trapezoid(1.0, sv if math.isfinite(sv) else 1.0, sa if math.isfinite(sa) else 1.0)
        self.lag = 0.0

    def pose_at(self, s: float) -> np.ndarray:
        T = np.eye(4)
        T[:3, 3] = self.T0[:3, 3] + s * (self.T1[:3, 3] - self.T0[:3, 3])
        T[:3, :3] = self.slerp(s)
        return T

    def step(self, dt: float) -> bool:
        # time advances only as far as the joints could follow (keeps the TCP on the line)
        self.t += dt * (1.0 if self.lag == 0.0 else self.lag)
        s, _ = self.profile(self.t)
        self.lag = self.track(self.pose_at(s), dt)
        self.lag = 0.0 if self.lag >= 0.999 else self.lag
        if self.t >= self.profile.T:
            err = self.arm.kin.pose_error(self.arm.kin.fk(self.arm.q_cmd), self.T1)
            if np.linalg.norm(err[:3]) < 1e-4 and np.linalg.norm(err[3:]) < 1e-3:
                self.arm.qd_cmd = np.zeros(6)
                self.job.succeed(self.arm.state())
                return True
        return False


class GuardedMotion(Motion, CartesianMixin):
    def __init__(self, arm: "SimArm", job: Job, direction: np.ndarray, speed: float,
                 max_distance: float, threshold: float):
        super().__init__(arm, job)
        self.d = direction / np.linalg.norm(direction)
        self.speed, self.max_distance, self.threshold = speed, max_distance, threshold
        self.T0 = arm.kin.fk(arm.q_cmd)
        self.bias = arm.sensor.latest.copy()
        self.v = 0.0
        self.s = 0.0
        self.accel = min(arm.limits.max_tcp_accel, arm.options.guard_accel)
        self.decel = arm.limits.guard_stop_decel
        self.braking = False
        self.contact = False

    def contact_force(self) -> float:
        f_world = self.arm.R_cmd @ (self.arm.sensor.latest - self.bias)[:3]
        return float(-f_world @ self.d)

    def step(self, dt: float) -> bool:
        if not self.braking:
            if self.contact_force() > self.threshold:
                self.braking, self.contact = True, True
            elif self.s >= self.max_distance:
                self.braking = True
        if self.braking:
            self.v = max(0.0, self.v - self.decel * dt)
        else:
            self.v = min(self.speed, self.v + self.accel * dt)
            # slow down in time to stop at max_distance
            self.v = min(self.v, math.sqrt(max(0.0, 2 * self.accel * (self.max_distance - self.s))) + 1e-6)
        self.s += self.v * dt
        T = self.T0.copy()
        T[:3, 3] = self.T0[:3, 3] + self.s * self.d
        self.track(T, dt)
        if self.braking and self.v == 0.0:
            self.arm.qd_cmd = np.zeros(6)
            sample = self.arm.sensor.latest - self.bias
            self.arm.last_force_bias = self.bias
            self.job.succeed(ContactResult(
                contact=self.contact, tcp_pose=pose_from_matrix(self.arm.kin.fk(self.arm.q_cmd)),
                wrench=Wrench.from_array(sample, stamp=self.arm.world.time), travelled=self.s))
            return True
        return False


class ForcePathMotion(Motion, CartesianMixin):
    def __init__(self, arm: "SimArm", job: Job, waypoints: np.ndarray, normal_force: float,
                 speed: float, time_limit: float, max_depth: float):
        super().__init__(arm, job)
        o = arm.options
        self.T = arm.kin.fk(arm.q_cmd)
        self.z0 = self.T[:3, 3].copy()
        self._z0 = float(self.z0[2])
        self.axis = self.T[:3, 2].copy()  # tool axis (pressing direction)
        start = self.T[:3, 3][:2]
        pts = np.vstack([start, waypoints]) if np.linalg.norm(waypoints[0] - start) > 1e-6 else waypoints
        self.pts = pts
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.cum[-1])
        self._cum_l, self._pts_l = self.cum.tolist(), self.pts.tolist()
        self.speed, self.fd, self.time_limit, self.max_depth = speed, normal_force, time_limit, max_depth
        self.bias = arm.last_force_bias if arm.last_force_bias is not None else arm.sensor.latest.copy()
        self.kp, self.ki = o.force_kp, o.force_ki
        self.integral = 0.0
        self.vz = 0.0
        self.f: float | None = None
        self.alpha = 1.0 - math.exp(-2 * math.pi * o.force_filter_hz * arm.ctrl_dt)
        self.depth = 0.0  # offset along the tool axis from the start (m, + = pressing)
        self.s = 0.0
        self.v = 0.0
        self.lost_for = 0.0
        self.forces: list[float] = []
        self.in_contact = 0

    def xy_at(self, s: float) -> tuple[float, float]:
        """Point at path length s (plain floats: the same operations as the numpy form, per
        component; bisect_right is searchsorted(side="right") on the sorted lengths)."""
        s = min(max(s, 0.0), self.length)
        cum, pts = self._cum_l, self._pts_l
        i = bisect.bisect_right(cum, s) - 1
        i = min(i, len(pts) - 2)
        seg = cum[i + 1] - cum[i]
        u = 0.0 if seg <= 0 else (s - cum[i]) / seg
        (x0, y0), (x1, y1) = pts[i], pts[i + 1]
        return x0 + u * (x1 - x0), y0 + u * (y1 - y0)

    def pressing_force(self) -> float:
        f_world = self.arm.R_cmd @ (self.arm.sensor.latest - self.bias)[:3]
        return float(-f_world @ self.axis)

    def step(self, dt: float) -> bool:
        o = self.arm.options
        self.t += dt
        raw = self.pressing_force()
        self.f = raw if self.f is None else self.f + self.alpha * (raw - self.f)
        f = self.f
        self.forces.append(raw)
        e = self.fd - f
        # _clip on Python floats: what float(np.clip(x, lo, hi)) gives, without numpy's call cost
        self.integral = _clip(self.integral + e * dt, -o.force_integral_limit, o.force_integral_limit)
        vz = _clip(self.kp * e + self.ki * self.integral, -o.force_max_speed, o.force_max_speed)
        # virtual mass: the axis velocity changes at a bounded rate, so the tool's own inertial
        # load on the sensor (m * a) cannot feed back into the loop within one step
        dv = o.force_max_accel * dt
        self.vz = _clip(vz, self.vz - dv, self.vz + dv)
        self.depth += self.vz * dt
        if f > o.contact_fraction * self.fd:
            self.in_contact += 1
            self.lost_for = 0.0
        elif self.t > o.contact_settle_s:
            self.lost_for += dt
        if self.depth > self.max_depth:
            self.arm.qd_cmd = np.zeros(6)
            raise SafetyLimit(f"force path would go {self.depth * 1000:.1f} mm below its start "
                              f"(max_depth {self.max_depth * 1000:.1f} mm)")
        if self.lost_for > o.contact_lost_s:
            raise ContactLost(f"contact lost for {self.lost_for:.2f} s during the force path "
                              f"(force {f:.1f} N, wanted {self.fd:.1f} N)")
        self.v = min(self.speed, self.v + self.arm.limits.max_tcp_accel * dt)
        self.s = min(self.length, self.s + self.v * dt)
        T = self.T.copy()
        xy = self.xy_at(self.s)
        T[:3, 3] = np.array([xy[0], xy[1], self._z0]) + self.depth * self.axis
        T[2, 3] = self.z0[2] + self.depth * self.axis[2]
        self.track(T, dt)
        if self.s >= self.length or self.t >= self.time_limit:
            self.arm.qd_cmd = np.zeros(6)
            n = len(self.forces)
            self.job.succeed({"duration_s": self.t, "mean_force_n": float(np.mean(self.forces)) if n else 0.0,
                              "path_length_m": self.s, "contact_fraction": self.in_contact / max(n, 1)})
            return True
        return False


class BrakeMotion(Motion):
    """Decelerate the setpoint to standstill within `horizon` s (at least at the joint accel)."""

    def __init__(self, arm: "SimArm", horizon: float):
        super().__init__(arm, Job("brake"))
        qd = arm.qd_cmd.copy()
        self.decel = np.maximum(arm.amax, np.abs(qd) / max(horizon, 1e-3))

    def step(self, dt: float) -> bool:
        arm = self.arm
        qd = arm.qd_cmd
        new = np.sign(qd) * np.maximum(np.abs(qd) - self.decel * dt, 0.0)
        arm.q_cmd = arm.q_cmd + 0.5 * (qd + new) * dt
        arm.qd_cmd = new
        return bool(np.all(new == 0.0))


class SimArm(Arm):
    """`sim.arm`: see the module docstring."""

    class Options(DeviceOptions):
        force_kp: float = Field(0.004, gt=0)  # m/s per N (admittance along the tool axis)
        force_ki: float = Field(0.01, ge=0)  # m/s per N s
        force_integral_limit: float = Field(2.0, gt=0)  # N s
        force_max_speed: float = Field(0.05, gt=0)  # m/s along the tool axis
        force_max_accel: float = Field(1.0, gt=0)  # m/s^2 along the tool axis (virtual mass)
        force_filter_hz: float = Field(20.0, gt=0)  # low-pass on the measured force in the loop
        guard_accel: float = Field(0.5, gt=0)  # m/s^2 ramp of a guarded move (low inertial load)
        contact_fraction: float = Field(0.2, gt=0, lt=1)  # below this share of the set force = no contact
        contact_lost_s: float = Field(0.3, gt=0)
        contact_settle_s: float = Field(0.2, ge=0)
        tcp_speed_margin: float = Field(1.1, ge=1.0)  # runtime trip at margin * max_tcp_speed

    def __init__(self, name: str, options: "SimArm.Options", resources: Any):
        super().__init__(name)
        self.options = options
        self.world: SimWorld = world_from_resources(resources)
        w = self.world
        self.kin = w.kinematics
        self.spec = w.spec
        self.limits = w.config.limits
        self.lower, self.upper = self.spec.lower, self.spec.upper
        self.vmax = self.spec.max_velocity
        self._lower_l, self._upper_l = list(map(float, self.lower)), list(map(float, self.upper))
        self._vmax_l = list(map(float, self.vmax))
        self.amax = self.spec.max_acceleration * self.limits.joint_accel_scale
        self.sensor = wrist_sensor(w)
        self.rng = w.child_rng(f"arm:{name}")
        cfg = resources.config
        tick_hz = _section(cfg, "tick_hz") or 50
        self.tick = 1.0 / float(tick_hz)
        safety = _section(cfg, "safety") or w.safety
        self.max_tcp_speed = _section(safety, "max_tcp_speed")
        self.max_contact_force = _section(safety, "max_contact_force")
        ws_min, ws_max = _section(safety, "workspace_min"), _section(safety, "workspace_max")
        self.workspace = (None if ws_min is None or ws_max is None
                          else (np.asarray(ws_min, float), np.asarray(ws_max, float)))
        q, _ = w.joint_state()
        self.q_cmd, self.qd_cmd = q.copy(), np.zeros(6)
        self.R_cmd = self.kin.fk(q)[:3, :3]  # TCP orientation of the setpoint (force frames)
        self.motion: Motion | None = None
        self.latency_left = 0.0
        self.protective_stop = False
        self.pstop_reason = ""
        self.last_force_bias: np.ndarray | None = None
        self.encoder_sigma = w.config.noise.joint_encoder_sigma
        # controller cycle (Denso slave mode / b-CAP: 8 ms; UR RTDE: 2 ms): motions are computed
        # at control_hz, the joint servo interpolates at the physics rate
        self._k = max(1, int(round(w.physics_hz / w.config.arm.control_hz)))
        self.ctrl_dt = self._k * w.dt_phys
        self._sub = 0
        self._mon = 0
        # the last rigid link before the bellows/fingers, and the TCP in that link's frame
        self._rigid_link = w.link_ids["tool_body"]
        q_now, _ = w.joint_state()
        T_tcp = self.kin.fk(q_now)
        ls = p.getLinkState(w.arm_body, self._rigid_link, computeForwardKinematics=1,
                            physicsClientId=w.client)
        T_rigid = np.eye(4)
        T_rigid[:3, :3] = np.array(p.getMatrixFromQuaternion(ls[1])).reshape(3, 3)
        T_rigid[:3, 3] = ls[0]
        self._tcp_in_rigid = (np.linalg.inv(T_rigid) @ T_tcp)[:3, 3]
        self._q_from = self.q_cmd.copy()
        w.add_controller(self._control)
        w.add_monitor(self._monitor)
        w.arm_device = self

    # --- servo loop (physics rate) ------------------------------------------------------------
    def _control(self, world: SimWorld, dt: float) -> None:
        if world.faults.get("estop") and not self.protective_stop:
            self._trip(ProtectiveStop("emergency stop input", device=self.name))
        if self._sub == 0:
            # a control cycle: the motion computes the setpoint for the end of this cycle and the
            # servo interpolates toward it over the cycle's physics steps
            self._q_from = self.q_cmd.copy()
            m = self.motion
            if m is not None:
                if self.latency_left > 0.0:
                    self.latency_left -= self.ctrl_dt
                else:
                    try:
                        if m.step(self.ctrl_dt):
                            self.motion = None
                    except DriverError as e:
                        if e.device is None:
                            e.device = self.name
                        m.job.fail(e)
                        self.motion = BrakeMotion(self, self.tick)
        self._sub += 1
        a = self._sub / self._k
        if self._sub >= self._k:
            self._sub = 0
        world.set_joint_targets(self._q_from + a * (self.q_cmd - self._q_from), self.qd_cmd)

    def _monitor(self, world: SimWorld, dt: float) -> None:
        if self.protective_stop:
            return
        if self.max_contact_force is not None:
            f = world.contact_force()
            if f > float(self.max_contact_force):
                self._trip(ProtectiveStop(f"contact force {f:.0f} N above the limit "
                                          f"{float(self.max_contact_force):.0f} N", device=self.name))
                return
        self._mon += 1
        if self.max_tcp_speed is not None and self._mon % self._k == 0:  # at the control rate
            v = self._tcp_speed()
            if v > self.options.tcp_speed_margin * float(self.max_tcp_speed):
                self._trip(SafetyLimit(f"TCP speed {v:.2f} m/s above the limit "
                                       f"{float(self.max_tcp_speed):.2f} m/s", device=self.name))

    def _trip(self, error: DriverError) -> None:
        """Latch a protective stop: fail the running job and hold where the arm is."""
        if isinstance(error, ProtectiveStop):
            self.protective_stop = True
            self.pstop_reason = error.message
        if self.motion is not None:
            self.motion.job.fail(error)
        q, _ = self.world.joint_state()
        self.q_cmd, self.qd_cmd = q, np.zeros(6)
        self._q_from = q.copy()
        self.motion = None

    def _tcp_speed(self) -> float:
        """TCP speed of the rigid arm + tool (the bellows' own bounce is not TCP motion): the
        rigid tool body's velocity moved to the TCP point, v + w x (p_tcp - p_body)."""
        w = self.world
        ls = p.getLinkState(w.arm_body, self._rigid_link, computeLinkVelocity=1,
                            computeForwardKinematics=1, physicsClientId=w.client)
        R = np.array(p.getMatrixFromQuaternion(ls[1])).reshape(3, 3)  # centre-of-mass frame
        (wx, wy, wz), (rx, ry, rz) = ls[7], (R @ self._tcp_in_rigid).tolist()
        # the cross product written out (np.cross costs ~30 us on 3-vectors)
        v = np.asarray(ls[6]) + np.array((wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx))
        return math.sqrt(float(v @ v))

    # --- job plumbing -------------------------------------------------------------------------
    def _start(self, description: str, make: Callable[[Job], Motion]) -> Job:
        if self.protective_stop:
            return FailedJob(description, ProtectiveStop(
                f"arm is in protective stop ({self.pstop_reason}); reset it first", device=self.name),
                device=self.name)
        job = Job(description, device=self.name)
        job._on_cancel = lambda: self._cancel(job)
        try:
            motion = make(job)
        except DriverError as e:
            if e.device is None:
                e.device = self.name
            return FailedJob(description, e, device=self.name)
        if self.motion is not None:  # a new motion preempts the old one (as on a real robot)
            self.motion.job.fail(InvalidCommand("preempted by a new motion", device=self.name))
        self.motion = motion
        self.latency_left = self.world.config.arm.command_latency_s
        return job

    def _cancel(self, job: Job) -> None:
        if self.motion is not None and self.motion.job is job:
            self.motion = BrakeMotion(self, self.tick)

    def _check_workspace(self, points: np.ndarray, what: str) -> None:
        if self.workspace is None:
            return
        lo, hi = self.workspace
        pts = np.atleast_2d(points)
        bad = np.any((pts < lo - 1e-6) | (pts > hi + 1e-6), axis=1)
        if np.any(bad):
            p = pts[int(np.argmax(bad))]
            raise SafetyLimit(f"{what} point {np.round(p, 3).tolist()} m is outside the workspace "
                              f"{lo.tolist()} .. {hi.tolist()}")

    def _check_speed(self, speed: float) -> None:
        if speed <= 0:
            raise InvalidCommand(f"speed must be > 0 (got {speed})")
        if self.max_tcp_speed is not None and speed > float(self.max_tcp_speed) + 1e-9:
            raise SafetyLimit(f"TCP speed {speed} m/s above the cell limit {self.max_tcp_speed} m/s")

    # --- Arm interface ------------------------------------------------------------------------
    def state(self) -> ArmState:
        q, qd = self.world.joint_state()
        if self.encoder_sigma > 0:
            q = q + self.encoder_sigma * self.rng.standard_normal(6)
        J, tcp = self.kin.jacobian(q)
        return ArmState(tcp_pose=pose_from_matrix(tcp), joint_positions=tuple(q),
                        joint_velocities=tuple(qd), tcp_speed=float(np.linalg.norm(J[:3] @ qd)),
                        protective_stop=self.protective_stop, stamp=self.world.time)

    def heartbeat(self) -> None:
        """The joint read of `state()` (with its encoder-noise draw, so the arm's noise stream
        is the one `state()` would leave), without the TCP pose, Jacobian and ArmState: the
        safety supervisor calls this every tick only to see that the arm answers."""
        self.world.joint_state()
        if self.encoder_sigma > 0:
            self.rng.standard_normal(6)

    def move_joints(self, q: Sequence[float], speed: float, accel: float) -> Job:
        q1 = np.asarray([] if q is None else q, dtype=float)

        def make(job: Job) -> Motion:
            if q is None:
                raise InvalidCommand("no joint target (an unreachable pose gave no IK solution?)")
            if q1.shape != (6,):
                raise InvalidCommand(f"expected 6 joint positions, got {q1.shape}")
            if np.any(q1 < self.lower) or np.any(q1 > self.upper):
                raise InvalidCommand("target joint positions outside the joint limits")
            if speed <= 0 or accel <= 0:
                raise InvalidCommand("speed and accel must be > 0")
            self._check_workspace(self.kin.fk(q1)[:3, 3], "joint move target")
            return JointMotion(self, job, self.q_cmd.copy(), q1, speed, accel)
        return self._start(f"move_joints to {np.round(q1, 3).tolist()}", make)

    def move_linear(self, pose: Pose, speed: float, accel: float) -> Job:
        T1 = _pose_matrix(pose)

        def make(job: Job) -> Motion:
            self._check_speed(speed)
            if accel <= 0:
                raise InvalidCommand("accel must be > 0")
            T0 = self.kin.fk(self.q_cmd)
            self._check_workspace(np.linspace(T0[:3, 3], T1[:3, 3], 5), "linear move")
            self._check_line_reachable(T0, T1)
            return LinearMotion(self, job, T0, T1, speed, accel)
        return self._start(f"move_linear to {np.round(T1[:3, 3], 4).tolist()}", make)

    def _check_line_reachable(self, T0: np.ndarray, T1: np.ndarray) -> None:
        dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        n = max(2, min(60, int(dist / 0.01) + 2))
        probe = LinearMotion.__new__(LinearMotion)
        probe.T0, probe.T1 = T0, T1
        probe.slerp = QuatSlerp(T0[:3, :3], T1[:3, :3])
        q = self.q_cmd.copy()
        for s in np.linspace(0.0, 1.0, n)[1:]:
            sol = self.kin.ik(probe.pose_at(float(s)), q, restarts=0)
            if sol is None or float(np.max(np.abs(sol - q))) > 0.6:
                raise InvalidCommand(f"linear move is not reachable on a straight line "
                                     f"(fails at {s * 100:.0f}% of the way)")
            q = sol

    def execute_trajectory(self, trajectory: JointTrajectory) -> Job:
        def make(job: Job) -> Motion:
            P = np.asarray(trajectory.positions, dtype=float)
            t = np.asarray(trajectory.times, dtype=float)
            if P.ndim != 2 or P.shape[1] != 6 or len(t) != len(P) or len(t) < 2:
                raise InvalidCommand("trajectory needs N>=2 times and N x 6 positions")
            if np.any(np.diff(t) <= 0):
                raise InvalidCommand("trajectory times must increase")
            if np.any(P < self.lower - 1e-9) or np.any(P > self.upper + 1e-9):
                raise InvalidCommand("trajectory breaks a joint position limit")
            v = np.abs(np.diff(P, axis=0)) / np.diff(t)[:, None]
            if np.any(v > self.vmax * 1.01):
                j = int(np.argmax(np.max(v / self.vmax, axis=0)))
                raise InvalidCommand(f"trajectory breaks joint {j + 1}'s speed limit "
                                     f"({float(np.max(v[:, j])):.2f} > {self.vmax[j]:.2f} rad/s)")
            if float(np.max(np.abs(P[0] - self.q_cmd))) > 0.01:
                raise InvalidCommand("trajectory does not start at the current joint positions")
            self._check_workspace(np.array([self.kin.fk(q)[:3, 3] for q in P[:: max(1, len(P) // 20)]]),
                                  "trajectory")
            return TrajectoryMotion(self, job, JointTrajectory(t - t[0], P))
        return self._start("execute_trajectory", make)

    def guarded_move(self, direction: Sequence[float], speed: float, max_distance: float,
                     force_threshold: float) -> Job:
        d = np.asarray(direction, dtype=float)

        def make(job: Job) -> Motion:
            if d.shape != (3,) or np.linalg.norm(d) < 1e-9:
                raise InvalidCommand("direction must be a non-zero 3-vector")
            self._check_speed(speed)
            if max_distance <= 0 or force_threshold <= 0:
                raise InvalidCommand("max_distance and force_threshold must be > 0")
            if self.max_contact_force is not None and force_threshold >= float(self.max_contact_force):
                raise SafetyLimit(f"force threshold {force_threshold} N is not below the cell's "
                                  f"max contact force {self.max_contact_force} N")
            T0 = self.kin.fk(self.q_cmd)
            end = T0[:3, 3] + max_distance * d / np.linalg.norm(d)
            self._check_workspace(end, "guarded move end")
            return GuardedMotion(self, job, d, speed, max_distance, force_threshold)
        return self._start(f"guarded_move {np.round(d, 3).tolist()}", make)

    def force_path(self, waypoints_xy: np.ndarray, normal_force: float, speed: float,
                   time_limit: float, max_depth: float = 0.02) -> Job:
        W = np.asarray(waypoints_xy, dtype=float)

        def make(job: Job) -> Motion:
            if W.ndim != 2 or W.shape[1] != 2 or len(W) < 1:
                raise InvalidCommand("waypoints_xy must be N x 2")
            self._check_speed(speed)
            if normal_force <= 0 or time_limit <= 0 or max_depth <= 0:
                raise InvalidCommand("normal_force, time_limit and max_depth must be > 0")
            if self.max_contact_force is not None and normal_force >= float(self.max_contact_force):
                raise SafetyLimit(f"normal force {normal_force} N is not below the cell's max "
                                  f"contact force {self.max_contact_force} N")
            z = self.kin.fk(self.q_cmd)[2, 3]
            self._check_workspace(np.column_stack([W, np.full(len(W), z)]), "force path")
            return ForcePathMotion(self, job, W, normal_force, speed, time_limit, max_depth)
        return self._start(f"force_path {len(W)} waypoints at {normal_force} N", make)

    def stop(self) -> None:
        if self.motion is not None and not isinstance(self.motion, BrakeMotion):
            self.motion.job.cancel()
        if self.motion is None and np.any(self.qd_cmd != 0.0):
            self.motion = BrakeMotion(self, self.tick)

    def inverse_kinematics(self, pose: Pose, seed: Sequence[float] | None = None) -> np.ndarray | None:
        return self.kin.ik(_pose_matrix(pose), self.q_cmd if seed is None else seed)

    def forward_kinematics(self, q: Sequence[float]) -> Pose:
        return pose_from_matrix(self.kin.fk(q))

    def joint_limits(self) -> tuple[np.ndarray, np.ndarray]:
        return self.lower.copy(), self.upper.copy()

    def joint_speed_limits(self) -> np.ndarray:
        return self.vmax.copy()

    def reset_protective_stop(self) -> None:
        if self.world.faults.get("estop"):
            raise ProtectiveStop("emergency stop is still pressed", device=self.name)
        f = self.world.contact_force()
        if self.max_contact_force is not None and f > float(self.max_contact_force):
            raise ProtectiveStop(f"contact force {f:.0f} N is still above the limit", device=self.name)
        q, _ = self.world.joint_state()
        self.q_cmd, self.qd_cmd = q, np.zeros(6)
        self._q_from = q.copy()
        self.protective_stop = False
        self.pstop_reason = ""

    def close(self) -> None:
        self.stop()
        self.connected = False

"""UR e-Series kinematics from the published Denavit-Hartenberg parameters.

Source: Universal Robots, "DH parameters for calculations of kinematics and dynamics"
(universal-robots.com support article, standard DH, one table per model). The values below were
copied from memory of that table and are NOT verified against the article in this repository; they
are configurable (`URArm.Options.dh`) so a cell can paste the calibrated values from its own robot
(`/root/.urcontrol/calibration.conf` holds per-robot corrections that a real cell should apply).

Forward kinematics is closed form; inverse kinematics is damped least squares from a seed (the
closest solution to the seed, which is what a planner wants), not the 8-solution analytic form.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.types import Pose

# model -> (d1, a2, a3, d4, d5, d6) in metres, standard DH with alpha = (pi/2, 0, 0, pi/2, -pi/2, 0)
UR_DH: dict[str, tuple[float, float, float, float, float, float]] = {
    "ur3e": (0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921),
    "ur5e": (0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996),
    "ur10e": (0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655),
}
_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
_CA = tuple(math.cos(a) for a in _ALPHA)
_SA = tuple(math.sin(a) for a in _ALPHA)


def quat_to_matrix(q: Sequence[float]) -> np.ndarray:
    """3x3 rotation of a unit quaternion (x, y, z, w), without scipy's per-call overhead."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def pose_matrix(p: Pose) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(p.quaternion)
    m[:3, 3] = p.position
    return m


def matrix_to_rotvec(Rm: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of a rotation matrix (no scipy: this runs every cycle)."""
    w = np.array([Rm[2, 1] - Rm[1, 2], Rm[0, 2] - Rm[2, 0], Rm[1, 0] - Rm[0, 1]])
    s2 = float(np.linalg.norm(w))            # 2 sin(theta)
    c2 = float(Rm[0, 0] + Rm[1, 1] + Rm[2, 2] - 1.0)  # 2 cos(theta)
    th = math.atan2(s2, c2)
    if th < 1e-9:
        return np.zeros(3)
    if s2 > 1e-3:
        return w * (th / s2)
    # near 180 degrees: the axis from the column of R + I with the largest norm, sign from w
    B = Rm + np.eye(3)
    k = int(np.argmax(np.diag(B)))
    axis = B[:, k] / np.linalg.norm(B[:, k])
    if float(axis @ w) < 0:
        axis = -axis
    return axis * th


def matrix_to_quat(Rm: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method)."""
    R = Rm
    t = R[0, 0] + R[1, 1] + R[2, 2]
    if t > 0:
        r = math.sqrt(1.0 + t) * 2
        q = ((R[2, 1] - R[1, 2]) / r, (R[0, 2] - R[2, 0]) / r, (R[1, 0] - R[0, 1]) / r, 0.25 * r)
    elif Rm[0, 0] > Rm[1, 1] and Rm[0, 0] > Rm[2, 2]:
        r = math.sqrt(1.0 + Rm[0, 0] - Rm[1, 1] - Rm[2, 2]) * 2
        q = (0.25 * r, (R[0, 1] + R[1, 0]) / r, (R[0, 2] + R[2, 0]) / r, (R[2, 1] - R[1, 2]) / r)
    elif Rm[1, 1] > Rm[2, 2]:
        r = math.sqrt(1.0 + Rm[1, 1] - Rm[0, 0] - Rm[2, 2]) * 2
        q = ((R[0, 1] + R[1, 0]) / r, 0.25 * r, (R[1, 2] + R[2, 1]) / r, (R[0, 2] - R[2, 0]) / r)
    else:
        r = math.sqrt(1.0 + Rm[2, 2] - Rm[0, 0] - Rm[1, 1]) * 2
        q = ((R[0, 2] + R[2, 0]) / r, (R[1, 2] + R[2, 1]) / r, 0.25 * r, (R[1, 0] - R[0, 1]) / r)
    return tuple(float(v) for v in q)  # type: ignore[return-value]


def slerp(q0: Sequence[float], q1: Sequence[float], s: float) -> np.ndarray:
    a, b = np.asarray(q0, dtype=float), np.asarray(q1, dtype=float)
    d = float(a @ b)
    if d < 0:
        b, d = -b, -d
    if d > 0.9995:
        q = a + s * (b - a)
        return q / np.linalg.norm(q)
    th = math.acos(d)
    return (math.sin((1 - s) * th) * a + math.sin(s * th) * b) / math.sin(th)


def pose_to_rotvec6(p: Pose) -> np.ndarray:
    """UR pose vector [x, y, z, rx, ry, rz] (rotation vector, rad) from a Pose."""
    rv = Rotation.from_quat(p.quaternion).as_rotvec()
    return np.array([*p.position, *rv], dtype=float)


def rotvec6_to_pose(v: Sequence[float]) -> Pose:
    v = [float(x) for x in v]
    q = Rotation.from_rotvec(v[3:6]).as_quat()
    return Pose(tuple(v[:3]), tuple(q))


@dataclass
class URKinematics:
    """FK/IK of a UR arm placed at `base` (base frame in world) with tool `tcp` (TCP in flange)."""

    dh: tuple[float, float, float, float, float, float] = UR_DH["ur5e"]
    base: Pose = Pose()
    tcp: Pose = Pose()
    lower: np.ndarray = None  # type: ignore[assignment]
    upper: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        d1, a2, a3, d4, d5, d6 = self.dh
        self._a = (0.0, a2, a3, 0.0, 0.0, 0.0)
        self._d = (d1, 0.0, 0.0, d4, d5, d6)
        if self.lower is None:
            self.lower = np.full(6, -2 * math.pi)
        if self.upper is None:
            self.upper = np.full(6, 2 * math.pi)
        self._base_m = self.base.as_matrix()
        self._tcp_m = self.tcp.as_matrix()

    def frames(self, q: Sequence[float]) -> list[np.ndarray]:
        """Base->joint-i frames (7 matrices: base, after joint 1, ..., flange)."""
        out = [np.eye(4)]
        m = np.eye(4)
        for i in range(6):
            th = float(q[i])
            ct, st = math.cos(th), math.sin(th)
            ca, sa = _CA[i], _SA[i]
            a, d = self._a[i], self._d[i]
            m = m @ np.array([[ct, -st * ca, st * sa, a * ct],
                              [st, ct * ca, -ct * sa, a * st],
                              [0.0, sa, ca, d],
                              [0.0, 0.0, 0.0, 1.0]])
            out.append(m)
        return out

    def flange_in_base(self, q: Sequence[float]) -> np.ndarray:
        return self.frames(q)[-1]

    def jacobian(self, q: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Geometric Jacobian (6x6, base frame, linear rows first) at the TCP, and the TCP
        matrix."""
        fr = self.frames(q)
        tcp = fr[-1] @ self._tcp_m
        p = tcp[:3, 3]
        J = np.empty((6, 6))
        for i in range(6):
            z = fr[i][:3, 2]
            r = p - fr[i][:3, 3]
            J[0, i] = z[1] * r[2] - z[2] * r[1]
            J[1, i] = z[2] * r[0] - z[0] * r[2]
            J[2, i] = z[0] * r[1] - z[1] * r[0]
            J[3:, i] = z
        return J, tcp

    def tcp_in_base_matrix(self, q: Sequence[float]) -> np.ndarray:
        return self.flange_in_base(q) @ self._tcp_m

    def fk(self, q: Sequence[float]) -> Pose:
        """TCP pose in the world."""
        m = self._base_m @ self.tcp_in_base_matrix(q)
        return Pose(tuple(m[:3, 3]), matrix_to_quat(m[:3, :3]))

    def fk_base(self, q: Sequence[float]) -> Pose:
        """TCP pose in the robot base frame (what the controller reports as actual_TCP_pose)."""
        m = self.tcp_in_base_matrix(q)
        return Pose(tuple(m[:3, 3]), matrix_to_quat(m[:3, :3]))

    def world_to_base(self, p: Pose) -> Pose:
        return self.base.inverse() @ p

    def base_to_world(self, p: Pose) -> Pose:
        return self.base @ p

    def ik(self, pose: Pose, seed: Sequence[float] | None = None, tol: float = 1e-6,
           max_iter: int = 200) -> np.ndarray | None:
        """Joint solution for a world TCP pose near `seed`, or None (unreachable / limits)."""
        target = np.linalg.inv(self._base_m) @ pose_matrix(pose)
        seeds = [np.asarray(seed, dtype=float)] if seed is not None else []
        seeds += [np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0]),
                  np.array([0.0, -1.0, 2.0, -2.5, -1.57, 0.0]),
                  np.array([1.57, -1.57, -1.57, -1.57, 1.57, 0.0])]
        for q0 in seeds:
            q = self._dls(target, q0.copy(), tol, max_iter)
            if q is not None and np.all(q >= self.lower - 1e-9) and np.all(q <= self.upper + 1e-9):
                return q
        return None

    @staticmethod
    def _log(Rm: np.ndarray) -> np.ndarray:
        return matrix_to_rotvec(Rm)

    def _dls(self, target: np.ndarray, q: np.ndarray, tol: float, max_iter: int
             ) -> np.ndarray | None:
        lam = 1e-4
        for _ in range(max_iter):
            J, m = self.jacobian(q)
            e = np.concatenate([target[:3, 3] - m[:3, 3], self._log(target[:3, :3] @ m[:3, :3].T)])
            if float(e @ e) < tol * tol:
                return q
            step = J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e)
            n = np.linalg.norm(step)
            if n > 0.5:  # trust region: no wild jumps near singularities
                step *= 0.5 / n
            q = q + step
        return None

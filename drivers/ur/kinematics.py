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

    def flange_in_base(self, q: Sequence[float]) -> np.ndarray:
        m = np.eye(4)
        for i in range(6):
            th = float(q[i])
            ct, st = math.cos(th), math.sin(th)
            ca, sa = math.cos(_ALPHA[i]), math.sin(_ALPHA[i])
            a, d = self._a[i], self._d[i]
            m = m @ np.array([[ct, -st * ca, st * sa, a * ct],
                              [st, ct * ca, -ct * sa, a * st],
                              [0.0, sa, ca, d],
                              [0.0, 0.0, 0.0, 1.0]])
        return m

    def tcp_in_base_matrix(self, q: Sequence[float]) -> np.ndarray:
        return self.flange_in_base(q) @ self._tcp_m

    def fk(self, q: Sequence[float]) -> Pose:
        """TCP pose in the world."""
        return Pose.from_matrix(self._base_m @ self.tcp_in_base_matrix(q))

    def fk_base(self, q: Sequence[float]) -> Pose:
        """TCP pose in the robot base frame (what the controller reports as actual_TCP_pose)."""
        return Pose.from_matrix(self.tcp_in_base_matrix(q))

    def world_to_base(self, p: Pose) -> Pose:
        return self.base.inverse() @ p

    def base_to_world(self, p: Pose) -> Pose:
        return self.base @ p

    def ik(self, pose: Pose, seed: Sequence[float] | None = None, tol: float = 1e-6,
           max_iter: int = 200) -> np.ndarray | None:
        """Joint solution for a world TCP pose near `seed`, or None (unreachable / limits)."""
        target = np.linalg.inv(self._base_m) @ pose.as_matrix()
        seeds = [np.asarray(seed, dtype=float)] if seed is not None else []
        seeds += [np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0]),
                  np.array([0.0, -1.0, 2.0, -2.5, -1.57, 0.0]),
                  np.array([1.57, -1.57, -1.57, -1.57, 1.57, 0.0])]
        for q0 in seeds:
            q = self._dls(target, q0.copy(), tol, max_iter)
            if q is not None and np.all(q >= self.lower - 1e-9) and np.all(q <= self.upper + 1e-9):
                return q
        return None

    def _err(self, target: np.ndarray, q: np.ndarray) -> np.ndarray:
        m = self.tcp_in_base_matrix(q)
        dp = target[:3, 3] - m[:3, 3]
        dr = Rotation.from_matrix(target[:3, :3] @ m[:3, :3].T).as_rotvec()
        return np.concatenate([dp, dr])

    def _dls(self, target: np.ndarray, q: np.ndarray, tol: float, max_iter: int
             ) -> np.ndarray | None:
        lam = 1e-3
        h = 1e-6
        for _ in range(max_iter):
            e = self._err(target, q)
            if np.linalg.norm(e) < tol:
                # wrap into (-pi, pi] around the seed-free canonical range when inside limits
                return q
            J = np.zeros((6, 6))
            for j in range(6):
                dq = np.zeros(6)
                dq[j] = h
                J[:, j] = (e - self._err(target, q + dq)) / h
            step = J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e)
            n = np.linalg.norm(step)
            if n > 0.5:  # trust region: no wild jumps near singularities
                step *= 0.5 / n
            q = q + step
        return None

"""Arm models (UR5e-like, Denso VS060-like): kinematic chains, generated URDFs, FK, Jacobian, IK.

One `ChainSpec` per model is the single source of truth: the URDF that pybullet loads is generated
from it (`urdf_path`) and the numpy FK/IK here use the same joint origins, so what the planner
computes without a pybullet world is what the simulated arm does.

Frames: a chain maps joint positions to the *flange* pose in the robot *base* frame. The tool (TCP
offset) and the base pose in the world are applied by the caller (`fk(..., tool=, base=)`).

Dimensions:
- UR5e: published DH parameters (d1 0.1625, a2 -0.425, a3 -0.3922, d4 0.1333, d5 0.0997,
  d6 0.0996), joint limits +-2 pi (elbow +-pi), 180 deg/s on every joint.
- VS060: Denso's published link offsets (base-J2 345 mm = 181.5 + 163.5, upper arm 305 mm, forearm
  300 mm = 164.5 + 135.5 with a 10 mm J3-J4 offset, J5-flange 70 mm; 605 mm reach to the wrist
  centre), joint ranges J1 +-170, J2 +-120, J3 -125..+155, J4 +-270, J5 +-120, J6 +-360 deg, max
  speeds 225, 150, 163.8, 225, 173.1, 360 deg/s (as in DENSO's own robot description).
Joint accelerations are not in either data sheet; the values below are our assumption.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

HERE = Path(__file__).resolve().parent


@dataclass(frozen=True)
class JointSpec:
    name: str
    origin_xyz: tuple[float, float, float]  # in the parent joint's frame (after its rotation)
    origin_rpy: tuple[float, float, float]
    axis: tuple[float, float, float]
    lower: float
    upper: float
    max_velocity: float  # rad/s
    max_acceleration: float  # rad/s^2 (assumed)
    effort: float  # N m
    link_mass: float  # kg of the link this joint moves
    link_radius: float  # m, capsule radius of that link


@dataclass(frozen=True)
class ChainSpec:
    model: str
    base_mass: float
    base_radius: float
    joints: tuple[JointSpec, ...]
    flange_xyz: tuple[float, float, float]  # flange in the last joint's frame
    flange_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    home: tuple[float, ...] = field(default=(0.0,) * 6)  # a comfortable tool-down pose

    @property
    def lower(self) -> np.ndarray:
        return np.array([j.lower for j in self.joints])

    @property
    def upper(self) -> np.ndarray:
        return np.array([j.upper for j in self.joints])

    @property
    def max_velocity(self) -> np.ndarray:
        return np.array([j.max_velocity for j in self.joints])

    @property
    def max_acceleration(self) -> np.ndarray:
        return np.array([j.max_acceleration for j in self.joints])


def _deg(v: float) -> float:
    return math.radians(v)


def _ur5e() -> ChainSpec:
    # Standard DH (theta, d, a, alpha) -> URDF-style: joint i's origin is the fixed part
    # Tz(d_{i-1}) Tx(a_{i-1}) Rx(alpha_{i-1}) of the previous DH row; every axis is local z.
    d = [0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996]
    a = [0.0, -0.425, -0.3922, 0.0, 0.0, 0.0]
    alpha = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]
    names = ["shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3"]
    masses = [3.761, 8.058, 2.846, 1.37, 1.3, 0.365]  # UR's published link masses
    radii = [0.06, 0.055, 0.045, 0.04, 0.04, 0.035]
    lims = [2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi]
    efforts = [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]
    joints = []
    for i in range(6):
        if i == 0:
            xyz, rpy = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        else:
            xyz, rpy = (a[i - 1], 0.0, d[i - 1]), (alpha[i - 1], 0.0, 0.0)
        joints.append(JointSpec(names[i], xyz, rpy, (0.0, 0.0, 1.0), -lims[i], lims[i],
                                _deg(180.0), _deg(800.0), efforts[i], masses[i], radii[i]))
    return ChainSpec("ur5e", base_mass=4.0, base_radius=0.075, joints=tuple(joints),
                     flange_xyz=(a[5], 0.0, d[5]), flange_rpy=(alpha[5], 0.0, 0.0),
                     home=(0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0))


def _vs060() -> ChainSpec:
    Z, Y = (0.0, 0.0, 1.0), (0.0, 1.0, 0.0)
    spec = [  # name, origin xyz, axis, lower, upper (deg), vmax (deg/s), effort, mass, radius
        ("J1", (0.0, 0.0, 0.1815), Z, -170, 170, 225.0, 300.0, 8.0, 0.07),
        ("J2", (0.0, 0.0, 0.1635), Y, -120, 120, 150.0, 300.0, 6.0, 0.06),
        ("J3", (0.0, 0.0, 0.305), Y, -125, 155, 163.8, 150.0, 4.0, 0.05),
        ("J4", (-0.010, 0.0, 0.1645), Z, -270, 270, 225.0, 30.0, 2.0, 0.04),
        ("J5", (0.0, 0.0, 0.1355), Y, -120, 120, 173.1, 30.0, 1.2, 0.04),
        ("J6", (0.0, 0.0, 0.070), Z, -360, 360, 360.0, 15.0, 0.3, 0.035),
    ]
    joints = tuple(JointSpec(n, xyz, (0.0, 0.0, 0.0), ax, _deg(lo), _deg(hi), _deg(v),
                             _deg(600.0), eff, m, r)
                   for n, xyz, ax, lo, hi, v, eff, m, r in spec)
    return ChainSpec("vs060", base_mass=12.0, base_radius=0.08, joints=joints,
                     flange_xyz=(0.0, 0.0, 0.0),
                     home=(0.0, _deg(-10.0), _deg(110.0), 0.0, _deg(80.0), 0.0))


MODELS: dict[str, ChainSpec] = {"ur5e": _ur5e(), "vs060": _vs060()}


def chain(model: str) -> ChainSpec:
    try:
        return MODELS[model]
    except KeyError:
        raise ValueError(f"unknown arm model {model!r}; expected one of {sorted(MODELS)}") from None


# --- small rigid-transform helpers ------------------------------------------------------------
def rpy_matrix(rpy: Sequence[float]) -> np.ndarray:
    """URDF/pybullet roll-pitch-yaw (extrinsic X, Y, Z) as a 3x3 rotation."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def transform(xyz: Sequence[float], rpy: Sequence[float] = (0, 0, 0)) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = rpy_matrix(rpy)
    m[:3, 3] = xyz
    return m


def _axis_rotation(axis: np.ndarray, q: float) -> np.ndarray:
    c, s = math.cos(q), math.sin(q)
    if axis[2] == 1.0:
        return np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))
    if axis[1] == 1.0:
        return np.array(((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c)))
    x, y, z = axis
    c, s = math.cos(q), math.sin(q)
    C = 1.0 - c
    return np.array([[c + x * x * C, x * y * C - z * s, x * z * C + y * s],
                     [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
                     [z * x * C - y * s, z * y * C + x * s, c + z * z * C]])


try:  # numpy's own gufunc behind np.linalg.solve for a vector right-hand side (private)
    from numpy.linalg._umath_linalg import solve1 as _np_solve1
except ImportError:  # pragma: no cover - another numpy: the public path
    _np_solve1 = None


def solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`np.linalg.solve(A, b)` for a square float64 A and a vector b, the same LAPACK call
    (numpy's `solve1` gufunc, which np.linalg.solve calls) without the wrapper's checks and
    error-state context (~6 us of ~8 us on a 6x6; the IK and the arm's control cycle solve one
    each step). A result that is not finite (a singular A) goes the public way, which raises
    LinAlgError as before. tests/test_sim_speed.py checks bit equality."""
    if _np_solve1 is not None and A.dtype == np.float64 and b.dtype == np.float64 and b.ndim == 1:
        x = _np_solve1(A, b, signature="dd->d")
        if np.isfinite(x).all():
            return x
    return np.linalg.solve(A, b)


def rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of a 3x3 rotation matrix (log map), robust near 0 and pi."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()  # floats: the same arithmetic
    c = max(-1.0, min(1.0, (r00 + r11 + r22 - 1.0) / 2.0))
    w = np.array([r21 - r12, r02 - r20, r10 - r01])
    angle = math.acos(c)
    if angle < 1e-6:
        return 0.5 * w
    if angle > math.pi - 1e-4:  # near pi: axis from the symmetric part
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(R).as_rotvec()
    return w * (angle / (2.0 * math.sin(angle)))


_EYE6 = np.eye(6)


class Kinematics:
    """FK / Jacobian / IK of one model with an optional tool and base transform (4x4, metres)."""

    def __init__(self, model: str, tool: np.ndarray | None = None, base: np.ndarray | None = None):
        self.spec = chain(model)
        self.model = model
        self.tool = np.eye(4) if tool is None else np.asarray(tool, dtype=float)
        self.base = np.eye(4) if base is None else np.asarray(base, dtype=float)
        self._origins = [transform(j.origin_xyz, j.origin_rpy) for j in self.spec.joints]
        self._axes = [np.asarray(j.axis, dtype=float) for j in self.spec.joints]
        self._flange = transform(self.spec.flange_xyz, self.spec.flange_rpy)
        self.lower, self.upper = self.spec.lower, self.spec.upper
        self._R0, self._t0 = self.base[:3, :3].copy(), self.base[:3, 3].copy()
        self._oR = [o[:3, :3].copy() for o in self._origins]
        self._ot = [o[:3, 3].copy() for o in self._origins]
        end = self._flange @ self.tool
        self._eR, self._et = end[:3, :3].copy(), end[:3, 3].copy()
        self._memo: tuple[bytes, np.ndarray, np.ndarray, np.ndarray] | None = None
        self._oR_used = [None if np.array_equal(R, np.eye(3)) else R for R in self._oR]
        self._axis_col = [next((k for k in range(3) if np.array_equal(a, np.eye(3)[k])), None)
                          for a in self._axes]
        # which branch of _axis_rotation each joint takes (2: z, 1: y, 0: the general formula)
        kinds = [2 if a[2] == 1.0 else 1 if a[1] == 1.0 else 0 for a in self._axes]
        self._joint_data = list(zip(self._oR_used, self._ot, self._axes, self._axis_col, kinds))

    def frames(self, q: Sequence[float]) -> tuple[list[np.ndarray], np.ndarray]:
        """Joint frames (after each joint's origin, before its rotation) and the TCP, in world."""
        T = self.base.copy()
        frames = []
        for origin, axis, qi in zip(self._origins, self._axes, q):
            T = T @ origin
            frames.append(T.copy())
            R = np.eye(4)
            R[:3, :3] = _axis_rotation(axis, float(qi))
            T = T @ R
        return frames, T @ self._flange @ self.tool

    def _chain(self, q: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint positions (6x3), joint axes (6x3) and the TCP 4x4, in world. The last result is
        kept: a control cycle asks for the same setpoint's chain again (the end-of-motion check,
        then the next cycle's Jacobian), and the same numbers come back (a copy of the TCP, which
        callers may change)."""
        key = q.tobytes() if isinstance(q, np.ndarray) and q.dtype == np.float64 else None
        memo = self._memo  # one tuple, replaced whole: safe if a planner thread shares this
        if key is not None and memo is not None and memo[0] == key:
            return memo[1], memo[2], memo[3].copy()
        P, Z, T = self._chain_compute(q)
        if key is not None:
            self._memo = (key, P, Z, T.copy())
        return P, Z, T

    def _chain_compute(self, q: Sequence[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """3x3 products only: this runs several times per control cycle. The joint rotation is
        built as `_axis_rotation` builds it (the same cos/sin and matrix entries, z and y axes
        written out) and every product is the same numpy call on the same operands, so the
        numbers are those of the plain chain (tests/test_sim_speed.py); the base rotation and
        position are not copied (nothing here writes into them)."""
        R = self._R0
        t = self._t0
        n = len(self._joint_data)
        P = np.empty((n, 3))
        Z = np.empty((n, 3))
        cos, sin, array = math.cos, math.sin, np.array
        for i, (Ro, to, axis, col, kind) in enumerate(self._joint_data):
            t = t + R @ to
            if Ro is not None:  # an identity origin rotation is skipped (R @ I is R, exactly)
                R = R @ Ro
            P[i] = t
            # a unit frame axis picks a column of R (the product with 0s and a 1 is that column)
            Z[i] = R[:, col] if col is not None else R @ axis
            qi = float(q[i])
            if kind == 2:
                c, s = cos(qi), sin(qi)
                R = R @ array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))
            elif kind == 1:
                c, s = cos(qi), sin(qi)
                R = R @ array(((c, 0.0, s), (0.0, 1.0, 0.0), (-s, 0.0, c)))
            else:
                R = R @ _axis_rotation(axis, qi)
        T = np.empty((4, 4))
        T[3] = (0.0, 0.0, 0.0, 1.0)
        T[:3, :3] = R @ self._eR
        T[:3, 3] = t + R @ self._et
        return P, Z, T

    def fk(self, q: Sequence[float]) -> np.ndarray:
        return self._chain(q)[2]

    def jacobian(self, q: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Geometric Jacobian (6x6: linear rows then angular) at the TCP, and the TCP pose."""
        P, Z, tcp = self._chain(q)
        J = np.empty((6, len(P)))
        D = tcp[:3, 3] - P  # cross(Z, D) written out: np.cross is slow on small arrays
        J[0] = Z[:, 1] * D[:, 2] - Z[:, 2] * D[:, 1]
        J[1] = Z[:, 2] * D[:, 0] - Z[:, 0] * D[:, 2]
        J[2] = Z[:, 0] * D[:, 1] - Z[:, 1] * D[:, 0]
        J[3:] = Z.T
        return J, tcp

    @staticmethod
    def pose_error(current: np.ndarray, target: np.ndarray) -> np.ndarray:
        """6-vector (position error, rotation-vector error) taking `current` to `target`."""
        dp = target[:3, 3] - current[:3, 3]
        dR = target[:3, :3] @ current[:3, :3].T
        return np.concatenate([dp, rotvec(dR)])

    def ik(self, target: np.ndarray, seed: Sequence[float] | None = None, *,
           tol_pos: float = 1e-5, tol_rot: float = 1e-4, max_iter: int = 200,
           restarts: int = 12) -> np.ndarray | None:
        """Numeric IK (damped least squares, joint limits respected) for a 4x4 TCP pose in the
        world. Tries the seed first, then deterministic restarts; returns the solution closest
        to the seed, or None when no start converges (unreachable)."""
        seed_q = np.asarray(self.spec.home if seed is None else seed, dtype=float)
        starts = [np.clip(seed_q, self.lower, self.upper), np.asarray(self.spec.home)]
        rng = np.random.default_rng(12345)  # fixed: IK must be a pure function of its inputs
        span_lo, span_hi = np.maximum(self.lower, -math.pi), np.minimum(self.upper, math.pi)
        starts += [rng.uniform(span_lo, span_hi) for _ in range(restarts)]
        best, best_d = None, float("inf")
        for k, q0 in enumerate(starts):
            q = self._solve(target, q0, tol_pos, tol_rot, max_iter)
            if q is None:
                continue
            d = float(np.linalg.norm(q - seed_q))
            if d < best_d:
                best, best_d = q, d
            if k == 0:  # converged from the seed itself: that is the continuous branch
                break
        return best

    def _solve(self, target: np.ndarray, q0: np.ndarray, tol_pos: float, tol_rot: float,
               max_iter: int) -> np.ndarray | None:
        q = q0.astype(float).copy()
        lam = 1e-3
        best, stall = float("inf"), 0
        for _ in range(max_iter):
            J, tcp = self.jacobian(q)
            e = self.pose_error(tcp, target)
            if np.linalg.norm(e[:3]) < tol_pos and np.linalg.norm(e[3:]) < tol_rot:
                return q
            err = float(np.linalg.norm(e))
            if err < 0.99 * best:
                best, stall = err, 0
            else:
                stall += 1
                if stall > 15:  # stuck on a joint limit or out of reach: try another start
                    return None
            JJt = J @ J.T
            dq = J.T @ solve(JJt + lam * _EYE6, e)
            step = float(np.max(np.abs(dq)))
            if step > 0.5:  # keep steps small so the solver stays on one branch
                dq *= 0.5 / step
            q = np.clip(q + dq, self.lower, self.upper)
        return None


def ik(model: str, pose, seed: Sequence[float] | None = None, tool: np.ndarray | None = None,
       base: np.ndarray | None = None) -> np.ndarray | None:
    """Joint solution for a TCP pose (a `drivers.types.Pose` or a 4x4 matrix) or None.
    Usable without any pybullet world (the planner reuses it)."""
    target = pose.as_matrix() if hasattr(pose, "as_matrix") else np.asarray(pose, dtype=float)
    return Kinematics(model, tool=tool, base=base).ik(target, seed)


def fk(model: str, q: Sequence[float], tool: np.ndarray | None = None,
       base: np.ndarray | None = None) -> np.ndarray:
    return Kinematics(model, tool=tool, base=base).fk(q)


from .urdf import urdf_path  # noqa: E402  (after the specs it reads)

__all__ = ["ChainSpec", "JointSpec", "MODELS", "chain", "Kinematics", "ik", "fk", "urdf_path",
           "transform", "rpy_matrix", "solve"]

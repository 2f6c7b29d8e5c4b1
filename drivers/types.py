"""Typed data shared by drivers, behaviours and algorithms.

Frame convention (documented once, used everywhere):
- SI units: metres, radians, newtons, newton-metres, seconds, kilograms.
- A `Pose` maps points from its child frame into its parent frame: p_parent = R @ p_child + t.
  Poses of the tool (TCP), stations and parts are expressed in the cell's `world` frame unless a
  field name says otherwise. The world frame has Z up, origin on the table top below the robot base.
- Quaternions are unit quaternions stored (x, y, z, w), the order pybullet and scipy use.
- The tool frame's +Z axis points out of the flange, along the suction cup / gripper approach.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Sequence

import numpy as np


def _normalise_quat(q: Sequence[float]) -> tuple[float, float, float, float]:
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if n < 1e-12:
        raise ValueError("quaternion has zero norm")
    if w < 0:  # canonical sign: w >= 0, so equal rotations compare equal
        x, y, z, w = -x, -y, -z, -w
    return (x / n, y / n, z / n, w / n)


@dataclass(frozen=True)
class Pose:
    """Rigid transform: position (m) and unit quaternion (x, y, z, w)."""

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quaternion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", tuple(float(v) for v in self.position))
        object.__setattr__(self, "quaternion", _normalise_quat(self.quaternion))
        if len(self.position) != 3:
            raise ValueError("position must have 3 components")

    # --- constructors -------------------------------------------------------------------------
    @staticmethod
    def identity() -> "Pose":
        return Pose()

    @staticmethod
    def from_matrix(m: np.ndarray) -> "Pose":
        from scipy.spatial.transform import Rotation

        m = np.asarray(m, dtype=float)
        q = Rotation.from_matrix(m[:3, :3]).as_quat()
        return Pose(tuple(m[:3, 3]), tuple(q))

    @staticmethod
    def from_xyz_rpy(x: float, y: float, z: float, roll: float = 0.0, pitch: float = 0.0,
                     yaw: float = 0.0) -> "Pose":
        """Roll-pitch-yaw in radians, extrinsic X then Y then Z (pybullet's convention)."""
        from scipy.spatial.transform import Rotation

        q = Rotation.from_euler("xyz", [roll, pitch, yaw]).as_quat()
        return Pose((x, y, z), tuple(q))

    # --- conversions --------------------------------------------------------------------------
    def as_matrix(self) -> np.ndarray:
        from scipy.spatial.transform import Rotation

        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat(self.quaternion).as_matrix()
        m[:3, 3] = self.position
        return m

    def rotation_matrix(self) -> np.ndarray:
        return self.as_matrix()[:3, :3]

    def rpy(self) -> tuple[float, float, float]:
        from scipy.spatial.transform import Rotation

        r, p, y = Rotation.from_quat(self.quaternion).as_euler("xyz")
        return (float(r), float(p), float(y))

    def inverse(self) -> "Pose":
        m = self.as_matrix()
        inv = np.eye(4)
        inv[:3, :3] = m[:3, :3].T
        inv[:3, 3] = -m[:3, :3].T @ m[:3, 3]
        return Pose.from_matrix(inv)

    def __matmul__(self, other: "Pose") -> "Pose":
        return Pose.from_matrix(self.as_matrix() @ other.as_matrix())

    def transform_point(self, p: Sequence[float]) -> np.ndarray:
        return self.rotation_matrix() @ np.asarray(p, dtype=float) + np.asarray(self.position)

    def z_axis(self) -> np.ndarray:
        return self.rotation_matrix()[:, 2]

    def translated(self, dx: float = 0.0, dy: float = 0.0, dz: float = 0.0) -> "Pose":
        x, y, z = self.position
        return Pose((x + dx, y + dy, z + dz), self.quaternion)

    def distance_to(self, other: "Pose") -> float:
        return float(np.linalg.norm(np.subtract(self.position, other.position)))

    def angle_to(self, other: "Pose") -> float:
        """Rotation angle (rad) between the two orientations."""
        dot = abs(float(np.dot(self.quaternion, other.quaternion)))
        return 2.0 * math.acos(min(1.0, dot))

    def to_dict(self) -> dict:
        return {"position": list(self.position), "quaternion": list(self.quaternion)}


@dataclass(frozen=True)
class Wrench:
    """Force (N) and torque (N·m) in the sensor frame unless stated otherwise."""

    force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stamp: float = 0.0  # clock time of the sample (s)

    def as_array(self) -> np.ndarray:
        return np.array([*self.force, *self.torque], dtype=float)

    @staticmethod
    def from_array(a: Sequence[float], stamp: float = 0.0) -> "Wrench":
        a = [float(v) for v in a]
        return Wrench(tuple(a[:3]), tuple(a[3:6]), stamp)

    def force_norm(self) -> float:
        return float(np.linalg.norm(self.force))


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole model: u = fx * X/Z + cx, v = fy * Y/Z + cy (camera frame: Z forward, X right, Y down)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def project(self, p_cam: Sequence[float]) -> tuple[float, float]:
        x, y, z = p_cam
        return (self.fx * x / z + self.cx, self.fy * y / z + self.cy)

    def deproject(self, u: float, v: float, depth: float) -> np.ndarray:
        return np.array([(u - self.cx) * depth / self.fx, (v - self.cy) * depth / self.fy, depth])


@dataclass(frozen=True)
class PixelBox:
    """A rectangle of image pixels, columns u0..u1-1 and rows v0..v1-1 (half-open), e.g. a
    camera's area of interest (Ensenso: Parameters/DisparityMap/AreaOfInterest)."""

    u0: int
    v0: int
    u1: int
    v1: int

    def __post_init__(self) -> None:
        if self.u1 <= self.u0 or self.v1 <= self.v0:
            raise ValueError(f"empty pixel box {self}")

    @property
    def width(self) -> int:
        return self.u1 - self.u0

    @property
    def height(self) -> int:
        return self.v1 - self.v0

    def clipped(self, width: int, height: int) -> "PixelBox | None":
        """This box inside a width x height image; None when they do not overlap."""
        u0, v0 = max(0, self.u0), max(0, self.v0)
        u1, v1 = min(width, self.u1), min(height, self.v1)
        return PixelBox(u0, v0, u1, v1) if u1 > u0 and v1 > v0 else None

    def slices(self) -> tuple[slice, slice]:
        """(rows, columns) to index an HxW array with."""
        return slice(self.v0, self.v1), slice(self.u0, self.u1)

    @classmethod
    def around(cls, mask: np.ndarray, margin: int = 0) -> "PixelBox | None":
        """The bounding box of a mask's True pixels grown by `margin`, inside the image."""
        ys, xs = np.nonzero(mask)
        if len(ys) == 0:
            return None
        h, w = mask.shape
        return cls(int(xs.min()) - margin, int(ys.min()) - margin, int(xs.max()) + 1 + margin,
                   int(ys.max()) + 1 + margin).clipped(w, h)


@dataclass(frozen=True)
class DepthFrame:
    """One capture of a depth camera.

    `image`: HxW uint8 grey or HxWx3 uint8 colour. `depth`: HxW float32 metres along the optical
    axis, NaN where the sensor returned nothing. `camera_pose`: camera frame in the world frame.
    `roi`: the area of interest the capture was asked for, when the camera honoured it: the
    arrays keep the full size and intrinsics, with data only inside it.
    """

    image: np.ndarray
    depth: np.ndarray
    intrinsics: CameraIntrinsics
    camera_pose: Pose
    stamp: float = 0.0
    roi: PixelBox | None = None   # captured only here (depth NaN, image 0 outside); None: whole

    def cropped(self, box: PixelBox) -> "DepthFrame":
        """The frame inside `box` only: smaller arrays (views), intrinsics with the principal point
        shifted, so points and projections come out as in the whole frame."""
        k = self.intrinsics
        rows, cols = box.slices()
        sub = CameraIntrinsics(width=box.width, height=box.height, fx=k.fx, fy=k.fy,
                               cx=k.cx - box.u0, cy=k.cy - box.v0)
        return DepthFrame(image=self.image[rows, cols], depth=self.depth[rows, cols],
                          intrinsics=sub, camera_pose=self.camera_pose, stamp=self.stamp)

    def points_world(self, mask: np.ndarray | None = None) -> np.ndarray:
        """Nx3 world points of the valid depth pixels (optionally only inside `mask`)."""
        d = self.depth
        valid = np.isfinite(d) & (d > 0)
        if mask is not None:
            valid &= mask.astype(bool)
        v, u = np.nonzero(valid)
        z = d[v, u]
        k = self.intrinsics
        pts = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)
        m = self.camera_pose.as_matrix()
        return pts @ m[:3, :3].T + m[:3, 3]


@dataclass(frozen=True)
class TactileFrame:
    """One capture of a vision-based tactile sensor (GelSight Mini-like).

    `image`: HxWx3 uint8 RGB. `height_map`: HxW float32 mm of gel indentation (>= 0 pressed in).
    `mm_per_pixel`: scale of both arrays.
    """

    image: np.ndarray
    height_map: np.ndarray
    mm_per_pixel: float
    stamp: float = 0.0


class JobState(str, Enum):
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    CANCELLED = "cancelled"


@dataclass(frozen=True)
class ArmState:
    tcp_pose: Pose
    joint_positions: tuple[float, ...]
    joint_velocities: tuple[float, ...]
    tcp_speed: float  # m/s, linear
    protective_stop: bool
    stamp: float = 0.0


@dataclass(frozen=True)
class GripperState:
    width: float  # m between fingers
    object_detected: bool
    moving: bool
    fault: str | None = None
    stamp: float = 0.0


@dataclass(frozen=True)
class VacuumState:
    on: bool
    vacuum_level: float  # kPa below ambient (0 = atmospheric, larger = stronger seal)
    seal_ok: bool  # vacuum switch: level above the configured threshold
    stamp: float = 0.0


@dataclass(frozen=True)
class ContactResult:
    """Outcome of a guarded move: where it stopped and why."""

    contact: bool
    tcp_pose: Pose
    wrench: Wrench
    travelled: float  # m


def replace(obj, **changes):
    """dataclasses.replace re-exported so callers need not import dataclasses for frozen types."""
    return dataclasses.replace(obj, **changes)


__all__ = [
    "Pose", "Wrench", "CameraIntrinsics", "DepthFrame", "TactileFrame", "JobState", "ArmState",
    "GripperState", "VacuumState", "ContactResult", "JointTrajectory", "replace", "field",
]


@dataclass(frozen=True)
class JointTrajectory:
    """Timed joint trajectory: `times` (N,) s from start, `positions` (N, dof) rad, optional
    `velocities` (N, dof) rad/s. Produced by planning/, executed by Arm.execute_trajectory."""

    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray | None = None

    @property
    def duration(self) -> float:
        return float(self.times[-1]) if len(self.times) else 0.0

    def sample(self, t: float) -> np.ndarray:
        """Joint positions at time t (linear between samples, clamped at the ends)."""
        t = min(max(t, 0.0), self.duration)
        return np.array([np.interp(t, self.times, self.positions[:, j])
                         for j in range(self.positions.shape[1])])

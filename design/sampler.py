"""Grasp sampler (5.2.2): a pair of rectangular samples S (L x W x T) slid with a stride over
the part in a stable pose, for a top-down approach, with the feasibility checks.

For a closing axis c (world x or y) the two samples sit on the -c and +c sides of the part; each
penetrates the part by D at the part's most protruding point inside the window. A window is the
rectangle a in [a0, a0 + L] (a: the other horizontal axis) by z in [z0, z0 + W]; windows slide
along a and z by the stride ("slide_axes").

Feasibility (Fig. 5.4): (1) enough contact area on both sides; (2) collision-free: the fingertip
is above the table, nothing of the part above the pad reaches the flat finger's face, and the
open gripper passes the part on the way down; (3) the part fits the gripper opening.
Surfaces are read with ray casting (open3d RaycastingScene, Embree), exact on the mesh.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
import trimesh

UP = np.array([0.0, 0.0, 1.0])


def make_scene(mesh: trimesh.Trimesh) -> o3d.t.geometry.RaycastingScene:
    """An Embree ray-casting scene of one mesh."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    return scene


def cast(scene: o3d.t.geometry.RaycastingScene, origins: np.ndarray, direction: np.ndarray):
    """First hits of parallel rays: (t (n,) with inf on a miss, normals (n,3)).

    The origins are nudged by 2 um across the rays: a ray lying exactly in the plane of a mesh's
    symmetry (where booleans leave sliver triangles) can return a false hit in Embree."""
    d = np.asarray(direction, float)
    nudge = np.array([0.37, 0.61, 0.71]) * 2.3e-6
    nudge -= d * (nudge @ d) / (d @ d)
    rays = np.hstack([origins + nudge, np.broadcast_to(d, origins.shape)]).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(float)
    n = ans["primitive_normals"].numpy().astype(float)
    return t, n


@dataclass
class SampleFrame:
    """Where one sample S sits: world <-> finger frame (x = s across the pad, y along the closing
    axis toward the finger's back, z up; S spans [-L/2, L/2] x [-T, 0] x [0, W])."""

    axis: int        # 0 = world x, 1 = world y (closing axis)
    side: int        # +1 or -1: which side of the part
    a0: float        # window start along the other horizontal axis [m]
    z0: float        # fingertip height above the table [m]
    q_e: float       # the part's extreme coordinate side*c inside the window [m]
    L: float
    W: float
    T: float
    D: float

    @property
    def e_u(self) -> np.ndarray:
        e = np.zeros(3)
        e[self.axis] = self.side
        return e

    @property
    def e_s(self) -> np.ndarray:
        return np.cross(self.e_u, UP)

    def world_to_finger(self) -> np.ndarray:
        """4x4 rigid transform (det +1) from world to this finger frame."""
        R = np.vstack([self.e_s, self.e_u, UP])
        o = np.zeros(3)
        # the frame origin: centre of the window along a, the pad's back face (u = T), table+z0
        a_axis = 1 - self.axis
        o[a_axis] = self.a0 + self.L / 2
        o[self.axis] = self.side * (self.q_e - self.D + self.T)
        o[2] = self.z0
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = -R @ o
        return M

    def finger_to_world(self) -> np.ndarray:
        return np.linalg.inv(self.world_to_finger())


@dataclass
class PadGrid:
    """Cell centres of the pad grid in the finger frame."""

    x: np.ndarray  # (nx,)
    z: np.ndarray  # (nz,)
    cell: float

    @staticmethod
    def make(L: float, W: float, cell: float) -> "PadGrid":
        nx, nz = max(2, int(round(L / cell))), max(2, int(round(W / cell)))
        return PadGrid(-L / 2 + (np.arange(nx) + 0.5) * L / nx, (np.arange(nz) + 0.5) * W / nz,
                       float(np.sqrt(L / nx * W / nz)))

    def points(self, y: float) -> np.ndarray:
        X, Z = np.meshgrid(self.x, self.z)
        return np.stack([X.ravel(), np.full(X.size, y), Z.ravel()], axis=1)


@dataclass
class SideMap:
    """The part's surface seen from one finger, on the pad grid (shape (nz, nx))."""

    height: np.ndarray    # u of the surface above the inner face of S (<= D), -inf where none
    normals: np.ndarray   # (nz, nx, 3) outward surface normals, world frame
    present: np.ndarray   # part inside S (height > 0)


def side_map(scene, frame: SampleFrame, grid: PadGrid) -> SideMap:
    """Cast rays from the finger side toward the part over the pad grid."""
    F2W = frame.finger_to_world()
    start_y = 0.05  # 5 cm behind the pad's back face, outside the part
    pts = grid.points(start_y)
    origins = pts @ F2W[:3, :3].T + F2W[:3, 3]
    t, n = cast(scene, origins, -frame.e_u)
    # surface y in the finger frame = start_y - t; u = y + T
    u = np.where(np.isfinite(t), start_y - t + frame.T, -np.inf)
    shape = (len(grid.z), len(grid.x))
    h = u.reshape(shape)
    return SideMap(h, n.reshape(shape + (3,)), h > 1e-9)


@dataclass
class SamplePair:
    """A feasible pair of samples for one pose: frames for the -c and +c fingers."""

    pose_key: str
    axis: int
    a0: float
    z0: float
    frames: dict = field(default_factory=dict)   # side -> SampleFrame
    maps: dict = field(default_factory=dict)     # side -> SideMap
    contact_area: float = 0.0                    # projected, both sides [m^2]
    width: float = 0.0                           # distance between the pads' back faces [m]
    label: str = ""

    @property
    def center_world(self) -> np.ndarray:
        """Gripper centre at the grasp (midpoint of the pads' back faces, fingertip height)."""
        c = np.zeros(3)
        c[1 - self.axis] = self.a0 + self.frames[1].L / 2
        qp = self.frames[1].q_e - self.frames[1].D + self.frames[1].T
        qm = self.frames[-1].q_e - self.frames[-1].D + self.frames[-1].T
        c[self.axis] = (qp - qm) / 2
        c[2] = self.z0
        return c


def _positions(lo: float, hi: float, size: float, stride: float) -> np.ndarray:
    """Window starts covering [lo, hi] symmetrically with the given stride."""
    span = hi - lo - size
    if span < 0:
        return np.array([lo + span / 2])
    n = int(np.floor(span / stride + 1e-9))
    start = lo + (span - n * stride) / 2
    return start + stride * np.arange(n + 1)


@dataclass
class SamplerSettings:
    L: float
    W: float
    T: float
    D: float
    stride: float
    opening: float
    min_contact_area: float
    table_clearance: float
    approach_clearance: float
    finger_length: float
    closing_axes: tuple = (0, 1)
    slide_axes: tuple = ("lateral", "vertical")
    grid: float = 0.5e-3


def _column_extreme(scene, axis: int, side: int, a_lo: float, a_hi: float, z_lo: float,
                    z_hi: float, cell: float) -> float:
    """Largest side*c of the part over a column rectangle (a, z); -inf when empty."""
    if z_hi <= z_lo:
        return -np.inf
    na = max(2, int(np.ceil((a_hi - a_lo) / cell)) + 1)
    nz = max(2, int(np.ceil((z_hi - z_lo) / cell)) + 1)
    A, Z = np.meshgrid(np.linspace(a_lo, a_hi, na), np.linspace(z_lo, z_hi, nz))
    o = np.zeros((A.size, 3))
    o[:, 1 - axis] = A.ravel()
    o[:, 2] = Z.ravel()
    o[:, axis] = side * 1.0  # 1 m out, outside any part
    d = np.zeros(3)
    d[axis] = -side
    t, _ = cast(scene, o, d)
    t = t[np.isfinite(t)]
    return float(1.0 - t.min()) if t.size else -np.inf


def sample_pose(mesh: trimesh.Trimesh, pose_key: str, st: SamplerSettings,
                scene=None) -> tuple[list[SamplePair], dict]:
    """Slide sample pairs over the part (already in its stable pose) and keep feasible ones.

    Returns (pairs, stats) where stats counts the windows rejected by each check."""
    scene = scene or make_scene(mesh)
    lo, hi = mesh.bounds
    grid = PadGrid.make(st.L, st.W, st.grid)
    stats = {"windows": 0, "contact": 0, "table": 0, "collision": 0, "opening": 0, "palm": 0}
    pairs: list[SamplePair] = []
    for axis in st.closing_axes:
        a_axis = 1 - axis
        a_starts = _positions(lo[a_axis], hi[a_axis], st.L, st.stride)
        z_starts = _positions(lo[2], hi[2], st.W, st.stride)
        if "lateral" not in st.slide_axes:
            a_starts = _positions(lo[a_axis], hi[a_axis], st.L, np.inf)
        if "vertical" not in st.slide_axes:
            z_starts = np.array([max(st.table_clearance, lo[2] + st.table_clearance)])
        for a0 in a_starts:
            for z0 in z_starts:
                stats["windows"] += 1
                if z0 < st.table_clearance - 1e-12:
                    stats["table"] += 1
                    continue
                frames, maps, ok = {}, {}, True
                area = 0.0
                for side in (-1, 1):
                    q_e = _column_extreme(scene, axis, side, a0, a0 + st.L, z0, z0 + st.W,
                                          st.grid)
                    if not np.isfinite(q_e):
                        ok = False
                        break
                    fr = SampleFrame(axis, side, a0, z0, q_e, st.L, st.W, st.T, st.D)
                    sm = side_map(scene, fr, grid)
                    a_side = sm.present.sum() * grid.cell ** 2
                    if a_side < st.min_contact_area:
                        ok = False
                        break
                    frames[side], maps[side] = fr, sm
                    area += a_side
                if not ok:
                    stats["contact"] += 1
                    continue
                # the pads' back faces (flat finger faces) in side*c coordinates
                back = {s: frames[s].q_e - st.D + st.T for s in (-1, 1)}
                width = back[1] + back[-1]
                if width > st.opening:
                    stats["opening"] += 1
                    continue
                # collision: above the pad, the part must stay clear of the flat finger's face
                clash = False
                centre = (back[1] - back[-1]) / 2  # gripper centre along c (world)
                for s in (-1, 1):
                    above = _column_extreme(scene, axis, s, a0, a0 + st.L, z0 + st.W,
                                            hi[2] + 1e-3, st.grid)
                    if above > back[s] - st.approach_clearance:
                        clash = True
                    # descent with the gripper open: pad inner faces at opening/2 - T
                    passing = _column_extreme(scene, axis, s, a0, a0 + st.L, z0, hi[2] + 1e-3,
                                              st.grid)
                    if passing > s * centre + st.opening / 2 - st.T - st.approach_clearance:
                        clash = True
                if clash:
                    stats["collision"] += 1
                    continue
                if hi[2] > z0 + st.finger_length - st.approach_clearance:
                    stats["palm"] += 1
                    continue
                pairs.append(SamplePair(pose_key, axis, float(a0), float(z0), frames, maps,
                                        float(area), float(width)))
    return pairs, stats

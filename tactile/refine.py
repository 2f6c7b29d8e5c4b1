"""Pose refinement (thesis 6.2.1): register the identified pattern's voxelised point cloud (source)
onto the imprint's point cloud (target), initialised by moving the source's bounding-box centre
onto the centre of the box that bounds the imprint mask; then express the part's pose in the hand
and the correction Y_ref for insertion.

Which points. The cut is 1 mm deep and the gel enters it by less than the penetration (~0.4 mm),
sagging smoothly, so the depth inside the recess says little about the pose; what pins the pose
in the sensor plane is where the walls are. We therefore register the pattern's wall points (the
points of the voxelised STL cloud strictly between the part surface and the cut's bottom, i.e.
its outline) onto the imprint's outline (boundary of the mask cropped from the height map /
image), both in the sensor plane, with Open3D's point-to-point ICP. Point-to-plane would need
normals out of the plane; on a planar outline they are degenerate (sim_perception.md section 7).
The distance of the part from the gel (z) comes from the height map (the penetration).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from drivers.types import Pose
from tactile.augment import Placement
from tactile.identify import Match
from tactile.patterns import PatternLibrary


@dataclass(frozen=True)
class Registration:
    """Pattern mm -> sensor mm. `transform` is 4x4 (rotation about z_s, translation in x_s, y_s,
    z_s = the part surface's position along z_s). `init` the bounding-box initialisation."""

    pattern_id: int
    transform: np.ndarray
    init: np.ndarray
    fitness: float
    rmse_mm: float
    n_source: int
    n_target: int

    @property
    def angle_rad(self) -> float:
        return math.atan2(self.transform[1, 0], self.transform[0, 0])

    def pattern_centre_mm(self, size_mm: float = 5.0) -> np.ndarray:
        """Sensor (x_s, y_s) mm of the pattern's grid-square centre."""
        return (self.transform @ np.array([size_mm / 2, size_mm / 2, 0.0, 1.0]))[:2]


def imprint_outline_mm(mask: np.ndarray, mm_per_pixel: float) -> np.ndarray:
    """(N, 2) sensor-frame mm of the imprint mask's boundary pixels (outer and inner contours)."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2))
    px = np.concatenate([c.reshape(-1, 2) for c in contours]).astype(float)
    h, w = mask.shape
    return (px - np.array([(w - 1) / 2, (h - 1) / 2])) * mm_per_pixel


def imprint_walls_mm(height_map_mm: np.ndarray, mask: np.ndarray, mm_per_pixel: float,
                     penetration_mm: float, crop_px: int = 5) -> np.ndarray:
    """(N, 2) sensor-frame mm of the imprint's walls from the height-map point cloud, cropped by
    the (dilated) image mask: sub-pixel points of the iso-line at half the penetration (where the
    rigid wall of the cut leaves the gel), one per boundary pixel, placed by a Newton step along
    the height gradient."""
    hm = np.asarray(height_map_mm, dtype=np.float64)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * crop_px + 1, 2 * crop_px + 1))
    region = cv2.dilate(mask.astype(np.uint8), k).astype(bool)
    level = 0.5 * penetration_mm
    low = (hm < level) & region
    nb = np.zeros_like(low)
    nb[1:, :] |= ~low[:-1, :]
    nb[:-1, :] |= ~low[1:, :]
    nb[:, 1:] |= ~low[:, :-1]
    nb[:, :-1] |= ~low[:, 1:]
    edge = low & nb & region
    gy, gx = np.gradient(hm)
    r, c = np.nonzero(edge)
    g = np.stack([gx[r, c], gy[r, c]], 1)
    g2 = np.maximum((g ** 2).sum(1), 1e-12)
    step = ((level - hm[r, c]) / g2)[:, None] * g
    step = np.clip(step, -1.0, 1.0)  # at most a pixel: flat spots have no reliable gradient
    pts = np.stack([c, r], 1).astype(float) + step
    h, w = hm.shape
    return (pts - np.array([(w - 1) / 2, (h - 1) / 2])) * mm_per_pixel


def pattern_outline_mm(library: PatternLibrary, pattern_id: int, voxel_mm: float = 0.1,
                       from_cloud: bool = False) -> np.ndarray:
    """(M, 2) pattern mm of the pattern's walls, one point per `voxel_mm` of outline.

    `from_cloud=True` takes them from the voxelised STL cloud (points strictly between the
    surface and the bottom of the cut); the default samples the same walls from the exact outline
    of the extruded cross-section, which gives the same points ~100x faster (no remeshing), so the
    whole library's sources can be prepared at start-up.
    """
    if from_cloud:
        cloud = library.point_cloud(pattern_id, voxel_mm)
        d = library.params.depth_mm
        walls = cloud[(cloud[:, 2] > 0.3 * voxel_mm) & (cloud[:, 2] < d - 0.3 * voxel_mm)]
        key = np.round(walls[:, :2] / (voxel_mm / 2)).astype(np.int64)
        _, first = np.unique(key, axis=0, return_index=True)
        return walls[np.sort(first), :2]
    from manifold3d import CrossSection, FillRule

    from tactile.augment import _ccw

    section = CrossSection([_ccw(t) for t in library.triangles_mm(pattern_id)], FillRule.Positive)
    pts = []
    for poly in section.to_polygons():
        poly = np.asarray(poly, dtype=float)
        nxt = np.roll(poly, -1, axis=0)
        for a, b in zip(poly, nxt):
            n = max(1, int(math.ceil(np.linalg.norm(b - a) / voxel_mm)))
            t = (np.arange(n) + 0.5) / n
            pts.append(a + t[:, None] * (b - a))
    return np.concatenate(pts)


def contact_penetration_mm(height_map_mm: np.ndarray, mask: np.ndarray) -> float:
    """Penetration of the part into the gel: the typical indentation of the pressed area."""
    pressed = height_map_mm[~mask]
    pressed = pressed[pressed > 0.5 * float(np.percentile(height_map_mm, 99))]
    return float(np.median(pressed)) if pressed.size else 0.0


def refine(mask: np.ndarray, height_map_mm: np.ndarray, match: Match, library: PatternLibrary,
           mm_per_pixel: float, max_corr_mm: tuple[float, ...] = (0.5, 0.3),
           max_iterations: int = 30) -> Registration:
    """Register the identified pattern onto the imprint (Open3D ICP, coarse-to-fine
    correspondence distances). Raises ValueError when the mask has no outline."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    pen = contact_penetration_mm(height_map_mm, mask)
    tgt2 = imprint_walls_mm(height_map_mm, mask, mm_per_pixel, pen)
    if len(tgt2) < 10:
        raise ValueError("imprint mask too small to register")
    src2 = pattern_outline_mm(library, match.pattern_id)
    # initial transform: identified angle, pattern bbox centre onto the mask's bbox centre
    init2 = match.pattern_to_sensor_mm(mm_per_pixel, mask.shape, use_shift=False)
    init = np.eye(4)
    init[:2, :2] = init2[:2, :2]
    init[:2, 3] = init2[:2, 2]
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.column_stack([src2, np.zeros(len(src2))])))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.column_stack([tgt2, np.zeros(len(tgt2))])))
    T = init
    result = None
    for d in max_corr_mm:
        result = reg.registration_icp(
            src, tgt, d, T, reg.TransformationEstimationPointToPoint(),
            reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7,
                                       max_iteration=max_iterations))
        T = np.asarray(result.transformation).copy()
    # planar data: keep the fit in the sensor plane (the SVD can only return in-plane motion here,
    # this removes round-off)
    ang = math.atan2(T[1, 0], T[0, 0])
    out = np.eye(4)
    out[:2, :2] = [[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]]
    out[:2, 3] = T[:2, 3]
    out[2, 3] = -pen  # the part surface is `pen` into the gel along z_s (mm)
    return Registration(match.pattern_id, out, init, float(result.fitness),
                        float(result.inlier_rmse), len(src2), len(tgt2))


@dataclass(frozen=True)
class InHandEstimate:
    """The part's pose in the gripper frame (metres) and the corrections for insertion.

    Gripper frame (documented in docs/sortpack.md): origin midway between the finger pads at the
    pads' centre, x_G along the closing axis, z_G along the approach (out of the flange), y_G =
    z_G x x_G. `y_ref` is the part origin's offset along y_G (the thesis's Y_ref); `x_off` along
    the closing axis (ideally 0: the fingers centre the part); `yaw` the part's rotation about z_G.
    """

    part_in_gripper: Pose
    y_ref: float
    x_off: float
    z_off: float
    yaw: float
    roll_measured: float = 0.0   # registered rotation about the pad normal (rad), diagnostics


def part_in_gripper(registration: Registration, placement: Placement,
                    sensor_in_gripper: Pose, use_roll: bool = False,
                    size_mm: float = 5.0) -> InHandEstimate:
    """Compose sensor <- pattern (registration, mm) with part <- pattern (augmentation placement)
    and gripper <- sensor (finger geometry): gripper <- part.

    `use_roll=False` (default, as the thesis: only Y_ref is compensated) keeps the registered
    position of the pattern's centre but takes the part's rotation about the pad normal as zero:
    flat pads pinching flat faces hold it there, and a 5 mm pattern measures that angle to about
    0.1 deg, which the ~26 mm lever to the part's base would turn into ~0.05 mm of Y error.
    """
    t_sp = registration.transform.copy()
    if not use_roll:
        c = np.array([size_mm / 2, size_mm / 2, 0.0, 1.0])
        centre = t_sp @ c
        t_sp[:3, :3] = np.eye(3)
        t_sp[:3, 3] = centre[:3] - c[:3]
    t_sp[:3, 3] *= 1e-3                          # mm -> m (rotation has no unit)
    t_part_pat = placement.matrix()              # pattern mm -> part m (scale in its axes)
    # pattern -> part as a rigid transform in metres: columns are unit axes, origin in m
    r_part_pat = t_part_pat.copy()
    r_part_pat[:3, :3] /= 1e-3
    t_gp = sensor_in_gripper.as_matrix() @ t_sp @ np.linalg.inv(r_part_pat)
    pose = Pose.from_matrix(t_gp)
    x, y, z = pose.position
    rz = math.atan2(t_gp[1, 0], t_gp[0, 0])
    return InHandEstimate(pose, y, x, z, rz, registration.angle_rad)

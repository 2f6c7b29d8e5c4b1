"""From instance masks to pickable part candidates (thesis 3.4.1, second stage).

For each mask: the part's 3D points from the depth image, statistical outlier removal and normal
estimation (open3d), the centroid and the top-surface normal; physical checks (inside the bin walls,
not floating above the pile, standing above its surroundings like a part with thickness); the suction check (a flat exposed patch at the pick point at least the
size of the cup); candidates ordered by exposed area, largest first.

Pure algorithm: arrays and dataclasses in, dataclasses out; no drivers.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from drivers.types import DepthFrame, Pose


@dataclass(frozen=True)
class Region:
    """An axis-aligned box in the world frame (a bin's inner volume, a station's pick-up area)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def contains(self, p: np.ndarray, margin: float = 0.0) -> bool:
        """Inside the box, at least `margin` from its side walls (XY); Z only within the box."""
        m = np.array([margin, margin, 0.0])
        return bool(np.all(p >= np.asarray(self.lo) + m) and np.all(p <= np.asarray(self.hi) - m))


@dataclass
class LocalizeParams:
    cup_radius_m: float = 0.015
    min_points: int = 60
    outlier_neighbors: int = 20
    outlier_std_ratio: float = 2.0
    normal_radius_m: float = 0.01
    flatness_tol_m: float = 0.0022  # max deviation from a plane over the cup footprint (bellows lip ~3 mm)
    max_tilt_rad: float = 0.6  # normals steeper than this are not picked along the normal
    wall_margin_m: float = 0.01
    max_height_above_floor_m: float = 0.12
    min_area_factor: float = 2.0  # exposed area must exceed this many cup areas
    min_cup_coverage: float = 0.97  # share of the cup disc the visible part must cover
    # m of non-flatness traded per m away from the centroid: the flattest patch wins. A stronger
    # preference for the centroid (session 4: 0.1, then "good seals compete on distance") put the
    # cup on the seen centroid, and DropInFlipper then had no offset to tell the heavier end by
    # (the seen centroid of a part half hidden in the pile is not its centre of mass): 2 of 15
    # parts fell out of the flipper (bench/decaking_seeds.py), none in the same bench at cdd1937
    centre_preference: float = 0.01
    # m of non-flatness traded per rad of a patch's tilt from vertical beyond tilt_free_rad (8
    # deg): both picks without a seal over six 10-part piles (session 14) came down on patches
    # tilted 10-16 deg, where the approach is capped at 15 deg; with it, 0 of 60
    tilt_preference: float = 0.006
    tilt_free_rad: float = 0.14
    # the pick point stays this far from the region's side walls (bin, exit tray): the 50 mm
    # bellows cup plus 10 mm, so its straight descent clears the wall (a part lying against the
    # tray wall was picked 9 mm from it: the planner refused the approach, the part stayed)
    wall_clearance_m: float = 0.035
    # a part has thickness: its visible top stands above the lower surfaces around it (floor,
    # powder, tray). An instance level with them is that surface itself, not a part (a
    # segmentation false positive). Measured in the simulated decaking cell (24 scenes, see
    # docs/faults.md): real parts 4.2-34 mm, phantom instances on powder / floor 0.5-2.8 mm
    # (2 of 78 higher: drawn on a raised patch).
    min_step_m: float = 0.003
    step_ring_px: tuple[int, int] = (2, 8)  # surroundings: this ring of pixels outside the mask
    # the area (m2) a whole part covers seen from above (0: unknown, no check). An instance whose
    # exposed area is more than `oversize_factor` times it is two or more touching parts seen as
    # one: the segmenter merged them, its pick point may lie where they meet (the demo pile: two
    # insoles as one 208 cm2 instance, the cup came down on both and did not seal, session 12).
    # Such an instance stays pickable but comes after every other pickable one.
    max_part_area_m2: float = 0.0
    oversize_factor: float = 1.15
    # flat patches offered besides the pick point, each further from the region's walls
    max_alternatives: int = 3


@dataclass
class PartCandidate:
    index: int  # index of the instance it came from
    centroid: np.ndarray  # world (m)
    normal: np.ndarray  # unit, world, pointing up out of the top surface
    pick_point: np.ndarray  # centre of the flattest cup-sized patch near the centroid
    exposed_area_m2: float
    n_points: int
    label: str
    score: float
    pickable: bool
    reasons: list[str] = field(default_factory=list)  # why it is not pickable
    major_axis: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))  # long axis, world
    # the whole visible part's best-fit plane normal (world, up): how the part lies, as opposed
    # to `normal`, the pick patch's own slope (Pick keeps it in the tool frame, Brush levels by it)
    part_normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    # larger than one part can be (LocalizeParams.max_part_area_m2): touching parts seen as one
    oversize: bool = False
    # other flat patches (point, normal), each further from the region's side walls than the
    # pick point, flattest first: Pick tries them when the descent to the pick point meets a wall
    alternatives: list = field(default_factory=list)

    @property
    def pick_pose(self) -> Pose:
        """Tool pose at the pick point: tool +Z along -normal (the cup pushes into the surface) and
        tool +X along the part's long axis, so the part's orientation in the cup is known."""
        z = -self.normal / np.linalg.norm(self.normal)
        x = np.asarray(self.major_axis, float) - (np.asarray(self.major_axis, float) @ z) * z
        if np.linalg.norm(x) < 1e-6:
            x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, self.pick_point
        return Pose.from_matrix(m)

    def to_dict(self) -> dict:
        return {"index": self.index, "centroid": self.centroid.round(4).tolist(),
                "normal": self.normal.round(3).tolist(), "pick_point": self.pick_point.round(4).tolist(),
                "part_normal": np.asarray(self.part_normal).round(3).tolist(),
                "exposed_area_cm2": round(self.exposed_area_m2 * 1e4, 1), "n_points": self.n_points,
                "label": self.label, "score": round(self.score, 3), "pickable": self.pickable,
                "reasons": self.reasons} | ({"oversize": True} if self.oversize else {}) | (
                    {"alternatives": len(self.alternatives)} if self.alternatives else {})


def _clean_points(points: np.ndarray, params: LocalizeParams):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=params.outlier_neighbors,
                                            std_ratio=params.outlier_std_ratio)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=params.normal_radius_m, max_nn=30))
    pcd.orient_normals_to_align_with_direction(np.array([0.0, 0.0, 1.0]))
    return np.asarray(pcd.points), np.asarray(pcd.normals)


def pixel_area_m2(frame: DepthFrame, mask: np.ndarray) -> float:
    """Projected area of the masked pixels on planes facing the camera: sum of (z/fx)(z/fy)."""
    z = frame.depth[mask & np.isfinite(frame.depth)]
    k = frame.intrinsics
    return float(np.sum((z / k.fx) * (z / k.fy)))


def localize_parts(frame: DepthFrame, masks: list[np.ndarray], labels: list[str] | None = None,
                   scores: list[float] | None = None, bin_region: Region | None = None,
                   floor_z: float | None = None, params: LocalizeParams | None = None,
                   dropped: list[dict] | None = None) -> list[PartCandidate]:
    """Candidates for every mask, pickable ones first, each group by exposed area (largest first);
    among the pickable ones, instances larger than one part (`params.max_part_area_m2`) come last.

    An instance with too few valid depth points to say anything is not a candidate; when `dropped`
    is a list, one `{"index", "label", "score", "reasons"}` record per such instance is appended
    to it (so the caller can journal it instead of losing it silently)."""
    params = params or LocalizeParams()
    labels = labels or ["part"] * len(masks)
    scores = scores or [1.0] * len(masks)
    cup_area = np.pi * params.cup_radius_m ** 2
    others_of = _others(masks)
    out: list[PartCandidate] = []
    for i, mask in enumerate(masks):
        pts = frame.points_world(mask)
        reasons: list[str] = []
        if len(pts) < params.min_points:
            _drop(dropped, i, labels, scores, f"only {len(pts)} depth points (< {params.min_points})")
            continue  # too little of it visible to say anything
        pts, normals = _clean_points(pts, params)
        if len(pts) < params.min_points:
            _drop(dropped, i, labels, scores,
                  f"only {len(pts)} depth points after outlier removal (< {params.min_points})")
            continue
        centroid = pts.mean(axis=0)
        # top-surface normal: dominant normal of the visible surface (area-weighted mean)
        n = normals.mean(axis=0)
        n = n / max(np.linalg.norm(n), 1e-9)
        # flattest cup-sized patch near the centroid (the centroid of a curved part can lie on a slope)
        axis = _major_axis(pts)
        cam = np.asarray(frame.camera_pose.position)
        rng_m = float(np.median(np.linalg.norm(pts - cam, axis=1)))
        px_area = (rng_m / frame.intrinsics.fx) * (rng_m / frame.intrinsics.fy)
        found = _patches(pts, centroid, params, axis, px_area, keep_in=bin_region)
        seen_area = pixel_area_m2(frame, mask) / max(float(n[2]), 0.2)
        if 0 < params.max_part_area_m2 * params.oversize_factor < seen_area:
            # touching or overlapping parts seen as one: its centroid lies where they meet (a
            # cup there did not seal, five times on one pile's last two insoles, session 13), so
            # the flat patch furthest along the instance from it, on one of the parts
            far = [f for f in _patches(pts, centroid, params, axis, px_area, keep_in=bin_region,
                                       along_r=6.0) if f[1] <= params.flatness_tol_m]
            far.sort(key=lambda f: -float(np.linalg.norm(f[0][:2] - centroid[:2])))
            found = far + [f for f in found if f[1] > params.flatness_tol_m] if far else found
        pick, flat_rms = (found[0][0], found[0][1]) if found else (centroid, np.inf)

        def patch_normal(point: np.ndarray, default: np.ndarray) -> np.ndarray:
            patch = np.linalg.norm(pts[:, :2] - point[:2], axis=1) < params.cup_radius_m
            if patch.sum() < 10:
                return default
            pn = _plane_normal(pts[patch])
            return pn if pn @ np.array([0, 0, 1.0]) > 0 else -pn
        n = patch_normal(pick, n)
        # other flat patches further from the walls, for a pick whose descent meets a wall (the
        # F/T sensor above the cup meets the top of a 100 mm bin wall on a part lying on the
        # floor against it: the descent 35 mm from the wall missed by 1-3 mm, session 13)
        # (also across the part further than the pick point's own candidates go: a part lying
        # along the wall is moved off it across its long axis)
        wide = found[:1] + sorted(found[1:] + (_patches(pts, centroid, params, axis, px_area,
                                                        keep_in=bin_region,
                                                        across_r=(-1.2, -0.8, 0.8, 1.2))
                                               if found and bin_region is not None else []),
                                  key=lambda f: f[2])
        alternatives = [(point, patch_normal(point, n))
                        for point in further_from_walls(wide, bin_region, params)]
        area = pixel_area_m2(frame, mask) / max(float(n[2]), 0.2)
        if bin_region is not None and not bin_region.contains(centroid, params.wall_margin_m):
            reasons.append("outside the bin walls")
        if floor_z is not None and centroid[2] - floor_z > params.max_height_above_floor_m:
            reasons.append("floating above the pile (implausible height)")
        if flat_rms > params.flatness_tol_m:
            reasons.append(f"no flat patch for the cup (deviation {flat_rms * 1000:.1f} mm)")
        if area < params.min_area_factor * cup_area:
            reasons.append(f"exposed area {area * 1e4:.1f} cm2 below {params.min_area_factor:.0f} cups")
        if np.arccos(np.clip(n[2], -1, 1)) > params.max_tilt_rad:
            reasons.append("top surface too steep")
        step = surface_step(frame, mask, others_of(i), params.step_ring_px, region=bin_region,
                            margin=params.wall_margin_m)
        if step is not None and step < params.min_step_m:
            reasons.append(f"level with its surroundings ({step * 1000:+.1f} mm, a part stands "
                           f">= {params.min_step_m * 1000:.1f} mm above them): no part there")
        whole = _plane_normal(pts)
        whole = whole if whole[2] > 0 else -whole
        oversize = 0 < params.max_part_area_m2 * params.oversize_factor < area
        out.append(PartCandidate(i, centroid, n, pick, area, len(pts), labels[i], float(scores[i]),
                                 not reasons, reasons, major_axis=axis, part_normal=whole,
                                 oversize=oversize, alternatives=alternatives))
    out.sort(key=lambda c: (not c.pickable, c.oversize, -c.exposed_area_m2))
    return out


def _others(masks: list[np.ndarray]) -> Callable[[int], np.ndarray | None]:
    """others(i): the union of every mask but the i-th (computed once)."""
    if not masks:
        return lambda i: None
    stack = np.stack([np.asarray(m, bool) for m in masks]).astype(np.uint16)
    total = stack.sum(axis=0)
    return lambda i: (total - stack[i]) > 0


def surface_step(frame: DepthFrame, mask: np.ndarray, others: np.ndarray | None = None,
                 ring_px: tuple[int, int] = (2, 8), min_pixels: int = 50,
                 region: Region | None = None, margin: float = 0.0) -> float | None:
    """Height (m) of an instance's visible surface above its surroundings: median world z of the
    mask (eroded by ring_px[0]) minus the lower quartile of the z of a ring ring_px[0]..ring_px[1]
    pixels outside it (the surfaces it lies on; a wall, the arm or a higher part beside it do
    not count), leaving out other instances, pixels without depth and, given `region`, ring points outside
    it (shrunk by `margin` in XY): the segmenter saw only the region, so a mask cut off at its
    edge continues outside, and that continuation is the part, not its surroundings. None when
    either side has fewer than `min_pixels` pixels (nothing to compare with)."""
    import cv2

    m = np.asarray(mask, np.uint8)
    a, b = ring_px
    k_in = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * a + 1, 2 * a + 1))
    k_out = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * b + 1, 2 * b + 1))
    valid = np.isfinite(frame.depth)
    ring = cv2.dilate(m, k_out).astype(bool) & ~cv2.dilate(m, k_in).astype(bool) & valid
    if others is not None:
        ring &= ~others
    inside = cv2.erode(m, k_in).astype(bool) & valid
    if ring.sum() < min_pixels or inside.sum() < min_pixels:
        return None
    around = frame.points_world(ring)
    if region is not None:
        lo, hi = np.asarray(region.lo[:2]) + margin, np.asarray(region.hi[:2]) - margin
        around = around[np.all((around[:, :2] >= lo) & (around[:, :2] <= hi), axis=1)]
        if len(around) < min_pixels:
            return None
    return float(np.median(frame.points_world(inside)[:, 2]) - np.percentile(around[:, 2], 25))


def _drop(dropped: list[dict] | None, i: int, labels: list[str], scores: list[float], why: str) -> None:
    if dropped is not None:
        dropped.append({"index": i, "label": labels[i], "score": round(float(scores[i]), 3),
                        "reasons": [why]})


# Reasons that say an instance is not a part at all (a segmentation false positive), as opposed
# to a real part the cup cannot take right now (buried, steep, too small an exposed patch).
IMPLAUSIBLE = ("outside the bin walls", "floating above", "depth points", "level with its surroundings")


def rejected_instances(candidates: list[PartCandidate], dropped: list[dict] | None = None,
                       max_items: int = 12) -> list[dict]:
    """What the physical and suction checks rejected, for the journal: one record per instance
    (`index`, `label`, `score`, `reasons`, `centroid` when known, `implausible`: a reason says it
    is no part at all). Candidates passed over by the caller (e.g. a pick just failed there) carry
    that reason too. At most `max_items` records, highest segmentation score first."""
    out = [{"index": c.index, "label": c.label, "score": round(c.score, 3),
            "centroid": c.centroid.round(4).tolist(), "reasons": list(c.reasons)}
           for c in candidates if not c.pickable]
    out += [dict(d) for d in (dropped or [])]
    for r in out:
        r["implausible"] = any(k in why for why in r["reasons"] for k in IMPLAUSIBLE)
    out.sort(key=lambda r: -r["score"])
    return out[:max_items]


def _major_axis(pts: np.ndarray) -> np.ndarray:
    """Unit long axis of the visible part in the XY plane (sign: +x half-plane)."""
    xy = pts[:, :2] - pts[:, :2].mean(axis=0)
    _, vecs = np.linalg.eigh(xy.T @ xy)
    a = vecs[:, -1]
    if a[0] < 0 or (abs(a[0]) < 1e-9 and a[1] < 0):
        a = -a
    return np.array([a[0], a[1], 0.0])


def _plane_normal(pts: np.ndarray) -> np.ndarray:
    c = pts - pts.mean(axis=0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return vt[2]


def _plane_rms(pts: np.ndarray) -> float:
    c = pts - pts.mean(axis=0)
    return float(np.sqrt(np.mean((c @ _plane_normal(pts)) ** 2)))


def _non_flatness(pts: np.ndarray, centre_xy: np.ndarray, r: float) -> float:
    """Largest deviation from a plane of the surface under a cup footprint, robust to depth noise:
    fit a quadric to the (noisy) points, then measure the fitted surface's deviation from its own
    best plane over the disc. Per-pixel noise of a few mm averages out over hundreds of points."""
    x, y, z = pts[:, 0] - centre_xy[0], pts[:, 1] - centre_xy[1], pts[:, 2]
    A = np.column_stack([x * x, x * y, y * y, x, y, np.ones_like(x)])
    coef, *_ = np.linalg.lstsq(A, z, rcond=None)
    g = np.linspace(-r, r, 9)
    gx, gy = np.meshgrid(g, g)
    inside = gx ** 2 + gy ** 2 <= r * r
    gx, gy = gx[inside], gy[inside]
    gz = np.column_stack([gx * gx, gx * gy, gy * gy, gx, gy, np.ones_like(gx)]) @ coef
    P = np.column_stack([gx, gy, np.ones_like(gx)])
    plane, *_ = np.linalg.lstsq(P, gz, rcond=None)
    return float(np.max(np.abs(gz - P @ plane)))


def _best_patch(pts: np.ndarray, centroid: np.ndarray, params: LocalizeParams,
                axis: np.ndarray | None = None, pixel_area: float | None = None,
                keep_in: Region | None = None) -> tuple[np.ndarray, float]:
    """The flattest valid patch (see `_patches`), or the centroid and inf when none is valid."""
    found = _patches(pts, centroid, params, axis, pixel_area, keep_in)
    if not found:
        return centroid, np.inf
    point, flat, _ = found[0]
    return point, flat


def _wall_distance(xy: np.ndarray, region: Region) -> float:
    """Distance (m) from xy to the nearest side wall of the region."""
    lo, hi = np.asarray(region.lo[:2], float), np.asarray(region.hi[:2], float)
    return float(min(np.min(np.asarray(xy[:2]) - lo), np.min(hi - np.asarray(xy[:2]))))


def further_from_walls(found: list[tuple[np.ndarray, float, float]], region: Region | None,
                       params: LocalizeParams, step_m: float = 0.005) -> list[np.ndarray]:
    """Of the valid patches (`_patches`, best first), up to `params.max_alternatives` flat ones
    lying at least `step_m` further from the region's nearest side wall than the best one, in
    their order."""
    if region is None or len(found) < 2:
        return []
    at = _wall_distance(found[0][0], region)
    out = [point for point, flat, _ in found[1:]
           if flat <= params.flatness_tol_m and _wall_distance(point, region) > at + step_m]
    return out[:params.max_alternatives]


def _patches(pts: np.ndarray, centroid: np.ndarray, params: LocalizeParams,
             axis: np.ndarray | None = None, pixel_area: float | None = None,
             keep_in: Region | None = None, across_r: tuple[float, ...] = (-0.4, 0.0, 0.4),
             along_r: float = 3.0) -> list[tuple[np.ndarray, float, float]]:
    """Cup positions near the centroid whose footprint lies fully on the part, flattest first.

    Candidates run along the part's long axis (an insole is flat and wide at the forefoot, narrow at
    the arch) and a little across it; a candidate counts only if the points inside the cup's disc
    cover it (point count against the count the camera's pixel footprint predicts) and reach all 8
    sectors of its rim. Among those, the flattest wins, with a small preference for staying near the
    centroid (less peeling moment on the cup while brushing) and one against patches tilted more
    than `tilt_free_rad` from vertical. With `keep_in`, only candidates
    at least `wall_clearance_m` inside its side walls. Returns every valid candidate as (point,
    non-flatness, score), best score first."""
    r = params.cup_radius_m
    if keep_in is not None:
        inner_lo = np.asarray(keep_in.lo[:2], float) + params.wall_clearance_m
        inner_hi = np.asarray(keep_in.hi[:2], float) - params.wall_clearance_m
    xy = pts[:, :2]
    a = np.asarray(axis[:2] if axis is not None else (1.0, 0.0), float)
    a = a / max(np.linalg.norm(a), 1e-9)
    b = np.array([-a[1], a[0]])
    found = []
    for along in np.linspace(-along_r * r, along_r * r, int(round(4 * along_r)) + 1):
        for across in (k * r for k in across_r):
            c = centroid[:2] + along * a + across * b
            if keep_in is not None and (np.any(c < inner_lo) or np.any(c > inner_hi)):
                continue
            dist = np.linalg.norm(xy - c, axis=1)
            inside = dist < r
            if inside.sum() < 15:
                continue
            if pixel_area:
                if inside.sum() < params.min_cup_coverage * np.pi * r * r / pixel_area:
                    continue
            rim = (dist > 0.6 * r) & (dist < 1.1 * r)
            ang = np.arctan2(xy[rim, 1] - c[1], xy[rim, 0] - c[0])
            if len(np.unique(np.floor((ang + np.pi) / (np.pi / 4)).astype(int) % 8)) < 8:
                continue
            flat = _non_flatness(pts[dist < 1.1 * r], c, r)
            score = flat + params.centre_preference * np.hypot(along, across)
            if params.tilt_preference > 0:
                pn = _plane_normal(pts[inside])
                tilt = float(np.arccos(min(1.0, abs(pn[2]))))
                score += params.tilt_preference * max(0.0, tilt - params.tilt_free_rad)
            found.append((np.array([c[0], c[1], float(np.median(pts[inside, 2]))]), flat, score))
    return sorted(found, key=lambda f: f[2])

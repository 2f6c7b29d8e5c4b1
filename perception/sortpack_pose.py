"""Camera estimate of the sort-and-pack parts before the grasp (thesis sec 6.2.1 / 6.3.4: "an initial
pose estimate of the object was obtained by a ... depth camera for the robot to conduct grasping").

Pure algorithm: arrays and dataclasses in, dataclasses out (no drivers, no trees).

1. **Segmentation: height above the table**, not perception/classical.py. The pick area is a flat
   table seen from above with a few parts apart from each other, so the parts are the pixels whose
   base-frame point is inside the area's XY box and more than `min_height` above the table (its
   level is measured: the median of the area's points near the nominal table height); 8-connected
   blobs of those pixels, after a small closing (missing depth pixels at the parts' edges), are
   the parts. Points above `max_height` inside the area mean something (the arm) hides the area:
   `AreaOccluded`. Why not classical.py: it is built for piles in a bin (floor plane in inverse
   depth, grey edges, watershed of touching parts), which this scene does not have; the height
   test is exact here and needs no tuning.
2. **Pose of one blob** (top-surface points in the base frame). The footprint's minimum-area
   rectangle (OpenCV, on the blob's XY points) gives the centre and an angle modulo 90 deg. Each
   of the four candidate yaws (rectangle angle + k x 90 deg) is scored against each known part's
   top-down height template (from its mesh): score = (1 - IoU of the footprints on a 1 mm grid) +
   mean |height difference| / 10 mm. The best (part, yaw) wins; candidates that score within
   `ambiguity` of it are the part's symmetry (the cube: all four; the stairs: one, its tall end
   tells 180 deg apart), and among them the one whose pattern face heading is nearest the feeding
   convention `nominal_heading` is taken. A part whose template is round (the cylinder) has no
   observable yaw: its pattern heading is taken as `nominal_heading` (`yaw_observable` False).

Frames: world = robot base frame (Z up). A part frame has its origin at the centre of its base,
z up (workpieces); the estimate's pose is the part frame at the table's measured level.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from drivers.types import DepthFrame, Pose


# --- typed errors -------------------------------------------------------------------------------

class EstimateError(Exception):
    """Base of the camera estimate's errors (the behaviour turns them into FAILURE)."""

    kind = "estimate_error"


class NoPartSeen(EstimateError):
    kind = "no_part_seen"


class AreaOccluded(EstimateError):
    kind = "area_occluded"


class UnknownShape(EstimateError):
    kind = "unknown_shape"


class NoDepth(EstimateError):
    kind = "no_depth"


# --- part templates -----------------------------------------------------------------------------

@dataclass(frozen=True)
class PartShape:
    """Top-down height template of a part in its own frame (origin at the base centre, z up)."""

    name: str
    heights: np.ndarray           # HxW top-surface height (m), 0 outside the footprint
    origin: tuple[float, float]   # part-frame XY (m) of cell [0, 0]'s centre
    res: float                    # m per cell
    rect_centre: tuple[float, float]   # footprint's min-area rectangle: centre (part frame, m)
    rect_angle: float             # its angle (rad, part frame)
    rect_size: tuple[float, float]     # its sides (m), sorted long, short
    round: bool                   # footprint invariant to any rotation: yaw not observable
    height: float                 # tallest point (m)

    @property
    def occupancy(self) -> np.ndarray:
        return self.heights > 0.0

    def cell_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grid (row, col) of part-frame XY points (m); may be outside the grid."""
        c = np.floor((xy[:, 0] - self.origin[0]) / self.res + 0.5).astype(int)
        r = np.floor((xy[:, 1] - self.origin[1]) / self.res + 0.5).astype(int)
        return r, c


def _rect(xy_m: np.ndarray) -> tuple[tuple[float, float], tuple[float, float], float]:
    """cv2.minAreaRect on XY points in metres: centre (m), (w, h) (m), angle (rad)."""
    (cx, cy), (w, h), a = cv2.minAreaRect((xy_m * 1e3).astype(np.float32))
    return (cx / 1e3, cy / 1e3), (w / 1e3, h / 1e3), math.radians(a)


def shape_from_mesh(name: str, mesh, res: float = 0.001, margin: float = 0.008) -> PartShape:
    """The height template of a trimesh part (metres, part frame) by casting rays straight down
    over a `res` grid."""
    lo, hi = mesh.bounds[0], mesh.bounds[1]
    # cell centres on multiples of `res` from the part origin (a symmetric part, a symmetric grid)
    xs = np.arange(math.floor((lo[0] - margin) / res), math.ceil((hi[0] + margin) / res) + 1) * res
    ys = np.arange(math.floor((lo[1] - margin) / res), math.ceil((hi[1] + margin) / res) + 1) * res
    gx, gy = np.meshgrid(xs, ys)
    z0 = hi[2] + 0.01
    origins = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z0)], axis=1)
    dirs = np.tile((0.0, 0.0, -1.0), (gx.size, 1))
    heights = np.zeros(gx.size)
    locs, idx, _ = mesh.ray.intersects_location(origins, dirs, multiple_hits=False)
    if len(idx):
        heights[idx] = np.maximum(locs[:, 2] - lo[2], 0.0)
    heights = heights.reshape(gx.shape)
    occ = heights > 1e-4
    pts = np.stack([gx[occ], gy[occ]], axis=1)
    centre, (w, h), ang = _rect(pts)
    shape = PartShape(name=name, heights=np.where(occ, heights, 0.0), origin=(xs[0], ys[0]),
                      res=res, rect_centre=centre, rect_angle=ang,
                      rect_size=(max(w, h), min(w, h)), round=False,
                      height=float(heights.max()))
    # round: the footprint fills its minimum enclosing circle (a disc: 1; a square: 0.64)
    (_, _), rad = cv2.minEnclosingCircle((pts * 1e3).astype(np.float32))
    fill = occ.sum() * (res * 1e3) ** 2 / (math.pi * max(rad, 1e-9) ** 2)
    rnd = bool(fill > 0.92)
    return PartShape(**{**shape.__dict__, "round": rnd})


def _score(shape: PartShape, pts: np.ndarray, yaw: float, origin: tuple[float, float],
           close: bool = False) -> tuple[float, float, float]:
    """Score of the part frame at (origin, yaw) for points (Nx3: world XY, height above the
    table): (score, IoU, mean |dh| (m)). Lower is better."""
    c, s = math.cos(yaw), math.sin(yaw)
    d = pts[:, :2] - np.asarray(origin)
    q = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
    r, col = shape.cell_of(q)
    h, w = shape.heights.shape
    inside = (r >= 0) & (r < h) & (col >= 0) & (col < w)
    meas = np.full((h, w), -1.0)
    # highest point per cell (the top surface); outside the grid counts against the IoU
    np.maximum.at(meas, (r[inside], col[inside]), pts[inside, 2])
    occ_m = meas >= 0.0
    if close:
        k = np.ones((3, 3), np.uint8)
        filled = cv2.morphologyEx(occ_m.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
        # cells filled by the closing take the max of their neighbours' heights
        nb = cv2.dilate(np.where(occ_m, meas, 0.0).astype(np.float32), k)
        meas = np.where(occ_m, meas, np.where(filled, nb, -1.0))
        occ_m = filled
    occ_t = shape.occupancy
    outside = int((~inside).sum())
    inter = occ_m & occ_t
    union = int((occ_m | occ_t).sum()) + outside
    iou = float(inter.sum()) / max(union, 1)
    dh = float(np.mean(np.abs(meas[inter] - shape.heights[inter]))) if inter.any() else 1.0
    return (1.0 - iou) + dh / 0.01, iou, dh


# --- estimate -----------------------------------------------------------------------------------

@dataclass
class EstimateParams:
    min_height: float = 0.004     # m above the table: a part's point
    max_height: float = 0.08      # m above the table: above this something hides the area
    max_occluding_px: int = 3     # more such pixels: AreaOccluded (the arm's wrist at its start
                                  # pose hid 6 mm of the stairs with fewer than 30)
    min_blob_px: int = 150        # smaller blobs are noise
    close_px: int = 5             # closing of the part mask before its connected components
    table_band: float = 0.008     # m around the nominal table level searched for the table
    max_score: float = 0.45       # a blob no known part matches better: UnknownShape
    refine_above: float = 0.25    # a best score above this: slide the template (missing pixels)
    slide_mm: float = 10.0        # how far it slides (mm, each axis)
    ambiguity: float = 0.05       # candidates within this of the best score: symmetric


@dataclass(frozen=True)
class PartEstimate:
    """One part seen on the pick area: its frame in the world (at the measured table level)."""

    part: str                     # the template that matched (the part's shape, not its identity)
    pose: Pose                    # part frame (base centre, z up), world
    yaw: float                    # rad, heading of the part frame's x axis
    yaw_observable: bool          # False: round footprint, yaw from the feeding convention
    candidates: int               # yaws that fit equally well (the part's symmetry)
    score: float
    iou: float
    height_error: float           # mean |dh| (m) over the footprint
    top_height: float             # m above the table (95th percentile of the blob)
    n_points: int
    centroid: tuple[float, float] = field(default=(0.0, 0.0))


def table_level(z: np.ndarray, nominal: float, band: float) -> float:
    """The table's height: median of the points within `band` of the nominal level that are not
    above the nominal + a quarter band (the parts' tops are far above)."""
    sel = z[(z > nominal - band) & (z < nominal + band / 4)]
    if sel.size < 50:
        raise NoDepth(f"no table seen in the pick area ({sel.size} points within "
                      f"{band * 1e3:.0f} mm of z = {nominal * 1e3:.1f} mm)")
    return float(np.median(sel))


def segment_area(frame: DepthFrame, lo: tuple[float, float, float], hi: tuple[float, float, float],
                 params: EstimateParams | None = None) -> tuple[list[np.ndarray], float]:
    """Blobs of the parts on the pick area box (lo, hi: world XY limits, lo[2] = the nominal
    table level): a list of Nx3 arrays (world X, Y, height above the table) and the table level."""
    p = params or EstimateParams()
    d = frame.depth
    valid = np.isfinite(d) & (d > 0)
    if valid.sum() == 0:
        raise NoDepth("the depth frame has no valid pixel")
    v, u = np.nonzero(valid)
    z = d[v, u]
    k = frame.intrinsics
    cam = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)
    m = frame.camera_pose.as_matrix()
    pts = cam @ m[:3, :3].T + m[:3, 3]
    inxy = ((pts[:, 0] >= lo[0]) & (pts[:, 0] <= hi[0]) & (pts[:, 1] >= lo[1])
            & (pts[:, 1] <= hi[1]))
    if inxy.sum() < 100:
        raise NoDepth(f"the camera sees only {int(inxy.sum())} points of the pick area")
    table = table_level(pts[inxy, 2], lo[2], p.table_band)
    hgt = pts[:, 2] - table
    high = inxy & (hgt > p.max_height)
    if high.sum() > p.max_occluding_px:
        raise AreaOccluded(f"{int(high.sum())} points more than {p.max_height * 1e3:.0f} mm above "
                           "the pick area: something (the arm?) hides it from the camera")
    fg = inxy & (hgt > p.min_height) & (hgt <= p.max_height)
    img = np.zeros(d.shape, np.uint8)
    img[v[fg], u[fg]] = 1
    # a 5 px closing joins a part's pieces split by a thin stripe of missing pixels
    closed = cv2.morphologyEx(img, cv2.MORPH_CLOSE, np.ones((p.close_px, p.close_px), np.uint8))
    n, labels = cv2.connectedComponents(closed, connectivity=8)
    lab = labels[v, u]
    blobs = []
    for i in range(1, n):
        sel = fg & (lab == i)
        if sel.sum() >= p.min_blob_px:
            b = pts[sel].copy()
            b[:, 2] = hgt[sel]
            blobs.append(b)
    return blobs, table


def _slide(shape: PartShape, pts: np.ndarray, cand: tuple, p: EstimateParams) -> tuple:
    """Best score of a candidate (score, yaw, origin, iou, dh) moved on a grid: +-slide_mm in
    2 mm steps, then +-1.5 mm in 0.5 mm steps around the best."""
    best = cand
    for span, step in ((p.slide_mm, 2.0), (1.5, 0.5)):
        ox, oy = best[2]
        offs = np.arange(-span, span + 1e-9, step) * 1e-3
        for dx in offs:
            for dy in offs:
                o = (ox + dx, oy + dy)
                sc, iou, dh = _score(shape, pts, best[1], o, close=True)
                if sc < best[0]:
                    best = (sc, best[1], o, iou, dh)
    return best


def estimate_blob(pts: np.ndarray, shapes: list[PartShape], grasp_heading: dict[str, float],
                  nominal_heading: float, table: float = 0.0,
                  params: EstimateParams | None = None) -> PartEstimate:
    """Pose of one blob (Nx3: world XY, height above the table). `grasp_heading[name]`: heading
    of the part's pattern-face frame (its grasp frame's x axis) in the part frame; the symmetric
    candidates are resolved by the one whose pattern heading is nearest `nominal_heading`."""
    p = params or EstimateParams()
    centre, _, ang = _rect(pts[:, :2])
    best = None
    for sh in shapes:
        gh = grasp_heading.get(sh.name, 0.0)
        if sh.round:
            yaws = [nominal_heading - gh]
        else:
            yaws = [ang - sh.rect_angle + k * math.pi / 2 for k in range(4)]
        cands = []
        for yaw in yaws:
            c, s = math.cos(yaw), math.sin(yaw)
            rc = np.array([[c, -s], [s, c]]) @ np.asarray(sh.rect_centre)
            origin = (centre[0] - rc[0], centre[1] - rc[1])
            sc, iou, dh = _score(sh, pts, yaw, origin, close=True)
            cands.append((sc, yaw, origin, iou, dh))
        if min(c[0] for c in cands) > p.refine_above:
            # a poor fit: part of the footprint is missing (a stripe of lost depth pixels), so
            # the rectangle's centre is off; slide each candidate to the best fit (the steps'
            # heights anchor the stairs along its length)
            cands = [_slide(sh, pts, c, p) for c in cands]
        top = min(c[0] for c in cands)
        same = [c for c in cands if c[0] <= top + p.ambiguity]

        def off(c, gh=gh):
            return abs(math.remainder(c[1] + gh - nominal_heading, 2 * math.pi))

        pick = min(same, key=off)
        if best is None or top < best[0][0]:
            best = ((top, *pick[1:]), sh, len(same) if not sh.round else 0)
    (sc, yaw, origin, iou, dh), sh, n_same = best
    if sc > p.max_score:
        raise UnknownShape(f"a blob of {len(pts)} points ({_rect(pts[:, :2])[1][0] * 1e3:.1f} x "
                           f"{_rect(pts[:, :2])[1][1] * 1e3:.1f} mm) matches no known part (best "
                           f"{sh.name}: score {sc:.2f} > {p.max_score})")
    yaw = math.remainder(yaw, 2 * math.pi)
    pose = Pose.from_xyz_rpy(origin[0], origin[1], table, 0.0, 0.0, yaw)
    return PartEstimate(part=sh.name, pose=pose, yaw=yaw, yaw_observable=not sh.round,
                        candidates=n_same, score=sc, iou=iou, height_error=dh,
                        top_height=float(np.percentile(pts[:, 2], 95)), n_points=len(pts),
                        centroid=(float(pts[:, 0].mean()), float(pts[:, 1].mean())))


def estimate_parts(frame: DepthFrame, lo, hi, shapes: list[PartShape],
                   grasp_heading: dict[str, float], nominal_heading: float,
                   params: EstimateParams | None = None) -> tuple[list[PartEstimate], list[str]]:
    """Every part on the pick area: (estimates, reasons of the blobs no part matched). Raises
    NoPartSeen when the area is empty (or nothing on it is a known part)."""
    blobs, table = segment_area(frame, lo, hi, params)
    if not blobs:
        raise NoPartSeen("no part on the pick area (nothing more than "
                         f"{(params or EstimateParams()).min_height * 1e3:.0f} mm above the table)")
    found, rejected = [], []
    for b in blobs:
        try:
            found.append(estimate_blob(b, shapes, grasp_heading, nominal_heading, table, params))
        except UnknownShape as e:
            rejected.append(str(e))
    if not found:
        raise UnknownShape("; ".join(rejected))
    return found, rejected


# --- the cell's part catalogue ------------------------------------------------------------------

@dataclass(frozen=True)
class Catalogue:
    """The part shapes a pick area may hold and each one's grasp frame (part <- grasp, 4x4), from
    the sort-and-pack label file's entries (tactile.augment.write_labels: part, grasp_frame)."""

    shapes: tuple[PartShape, ...]
    grasp_frames: dict[str, np.ndarray]

    def grasp_heading(self) -> dict[str, float]:
        return {n: math.atan2(g[1, 0], g[0, 0]) for n, g in self.grasp_frames.items()}


def catalogue_from_labels(entries: list[dict], res: float = 0.001) -> Catalogue:
    """Templates of the label file's parts (their workpieces meshes; the 1 mm pattern recess on a
    side face is not seen from above) and their grasp frames. Two entries of one part shape with
    different grasp frames cannot be told apart by the camera: ValueError."""
    import trimesh

    import workpieces

    frames: dict[str, np.ndarray] = {}
    for e in entries:
        name = e.get("part")
        if not name:
            raise ValueError("label entry without a part name")
        g = np.asarray(e.get("grasp_frame") if e.get("grasp_frame") is not None else np.eye(4),
                       dtype=float)
        if g.shape != (4, 4):
            raise ValueError(f"label of {name}: grasp_frame is not a 4x4 matrix")
        if name in frames and not np.allclose(frames[name], g, atol=1e-6):
            raise ValueError(f"two {name} parts with different grasp frames: the camera cannot "
                             "tell which face carries the pattern")
        frames[name] = g
    shapes = []
    for name in frames:
        if name not in workpieces.names():
            raise ValueError(f"label file names an unknown part {name!r}")
        mesh = trimesh.load(workpieces.get(name).mesh_path, force="mesh")
        shapes.append(shape_from_mesh(name, mesh, res))
    return Catalogue(tuple(shapes), frames)

"""Decaking behaviours (thesis chapter 3): Localize, Pick, Brush, DropInFlipper, Place.

They use only driver interfaces (arm, vacuum, ft, camera) and pure algorithms (perception/,
planning/brush_paths.py). Every tunable is a validated parameter; station geometry comes from the
cell config's `stations:` section (see behaviors/common.py for the expected keys).

Part accounting: each behaviour that changes where a part is emits a `part_state` event
(part tag, state, place), so the journal can say where every part is at every moment.
"""
from __future__ import annotations

import math

import dataclasses
import itertools
import time
from typing import Any, Literal

import cv2
import numpy as np
from py_trees.common import Status

from cell.behavior import BehaviorParams, Port, behavior, param
from drivers.interfaces import Arm, DepthCamera, ForceTorque, Vacuum
from drivers.types import CameraIntrinsics, ContactResult, DepthFrame, PixelBox, Pose
from perception.localize import LocalizeParams, PartCandidate, Region, localize_parts, rejected_instances
from planning.brush_paths import clip_to_area, rectangle_path, spiral_path
from planning.cell_moves import INSOLE_HALF
from planning.errors import GoalInCollision

from .common import Failed, ProcessBehaviour, station_pose, station_region, tool_down
from .motion import MotionParams, MovesMixin


def _next_part_tag(context: Any) -> str:
    counter = context.service("decaking.part_counter", lambda: itertools.count(1))
    return f"part-{next(counter)}"


# --- Park ---------------------------------------------------------------------------------------

class ParkParams(MotionParams):
    station: str = param("park", doc="station pose to move to (tool pose)")


@behavior("Park")
class Park(MovesMixin, ProcessBehaviour):
    """Move the arm to a named station pose at transit height, e.g. out of the camera's view of the
    bin before a capture."""

    Params = ParkParams
    devices = {"arm": Arm}

    def process(self):
        yield from self.transit_to(self.device("arm"), station_pose(self.context, self.params.station))
        return Status.SUCCESS


# --- Localize -----------------------------------------------------------------------------------

class LocalizeParamsModel(BehaviorParams):
    region: str = param("origin_bin", doc="station whose volume to look into")
    segmenter: Literal["classical", "maskrcnn"] = param("classical", doc="instance segmenter")
    network_pad: float = param(0.05, unit="m", ge=0, le=0.3,
                               doc="maskrcnn: the network sees the region grown by this much (a part "
                                   "larger than a small region, the insole on the exit tray, is seen whole)")
    network_classes: str = param("insole", doc="maskrcnn: comma list of the network's classes to keep "
                                               "(the job's parts; empty: all)")
    network_min_inside: float = param(0.4, ge=0, le=1,
                                      doc="maskrcnn: a detection counts for the region when its centroid "
                                          "or this share of its mask lies in the region")
    settle_time: float = param(0.0, unit="s", ge=0, le=10, doc="wait before the capture")
    wait_for_part: float = param(0.0, unit="s", ge=0, le=30,
                                 doc="keep capturing until a pickable part appears (0: one capture)")
    retry_period: float = param(0.5, unit="s", gt=0, le=5, doc="time between captures when waiting")
    bright_part_grey: int = param(0, ge=0, le=255,
                                  doc="classical: grey level from which a pixel counts as part "
                                      "whatever its height (the flipper's dark tray: a flipped insole "
                                      "lies flat, 2-9 mm above it, within the depth noise; 0: depth "
                                      "only)")
    still_within: float = param(0.0, unit="m", ge=0, le=0.05,
                                doc="pick only a part seen at the same place (centroid within this) "
                                    "in two captures in a row, within wait_for_part: a part still "
                                    "sliding into the flipper's tray is not picked mid-slide (0: "
                                    "the first capture that shows a pickable part)")
    still_grey: int = param(30, ge=1, le=255,
                            doc="still_within: a part also counts as still when the region's grey "
                                "image stayed within this many levels between the two captures (on "
                                "all but still_pixels of its pixels): a part lying still that the "
                                "segmenter cuts differently each time (one instance, then two) is not "
                                "waited for (the tray, measured: still p99 7 levels, a sliding or "
                                "arriving insole moves 15-70 % of the pixels by > 30; depth is no use "
                                "here: its noise is ~1.8 mm, the insole lies 2-9 mm above the tray)")
    still_pixels: float = param(0.01, ge=0, le=0.5,
                                doc="still_within: the share of the region's pixels that may have "
                                    "changed by more than still_grey")
    depth_median_px: Literal[0, 3, 5] = param(0, doc="median filter (pixels, 0: none) on the depth "
                                                      "the segmenter sees (not the part's points): a part "
                                                      "lying on the bristles stands only a few mm above "
                                                      "them, within the depth noise (raw: 3 of 6 parts "
                                                      "released on the brush pickable, 3x3: 6 of 6)")
    area_of_interest: bool = param(True, doc="capture only the pixels the analysis looks at: the "
                                             "camera matches less, the cell computes less (classical: "
                                             "the region's pixels + a margin; maskrcnn: the largest "
                                             "window the network is run on around the region, which "
                                             "holds the grey around it); off: the whole frame")
    processing_time: float = param(0.15, unit="s", ge=0, le=5,
                                   doc="modelled perception compute time (simulation only; "
                                       "journaled compute_s with the area of interest, 2 cores at "
                                       "load 2-3: origin bin median 0.075 s, p95 0.133 s; tray "
                                       "<= 0.053 s; whole frames took 0.1-0.7 s, hence 0.35 s before)")
    cup_radius: float = param(0.025, unit="m", gt=0, le=0.1, doc="suction cup radius")
    min_area_factor: float = param(2.0, ge=1.0, le=50, doc="exposed area must exceed this many cups")
    wall_clearance: float = param(0.035, unit="m", ge=0, le=0.1,
                                  doc="the pick point stays this far inside the region's side walls "
                                      "(a bin, the exit tray: the cup's straight descent must clear "
                                      "them); 0 for a region without walls (the brush: a part lying "
                                      "near its edge, 31 mm in, had no pick point)")
    part_area: float = param(0.0, unit="cm2", ge=0, le=10000,
                             doc="the area a whole part covers seen from above (0: no check); a seen "
                                 "part more than 1.15 x larger is touching parts seen as one, its pick "
                                 "point may lie where they meet: it is picked after every other "
                                 "pickable part (journal: oversize); classical: an instance above 0.6 "
                                 "x this that two planes explain is cut in two (parts lying on each "
                                 "other at different tilts)")
    avoid_radius: float = param(0.04, unit="m", ge=0, le=0.3,
                                doc="skip candidates this close to a pick point that just failed")
    max_spot_failures: int = param(3, ge=1, le=20,
                                   doc="when no other part is pickable, a spot that failed fewer "
                                       "times than this is tried again")


def apply_avoid(candidates: list[PartCandidate], avoid: list, radius: float,
                max_spot_failures: int) -> list[PartCandidate]:
    """Mark candidates within `radius` of a recently failed pick point unpickable and return the
    pickable ones. When every pickable part sits where a pick failed, the spot that failed least
    (fewer than `max_spot_failures` times) is tried again: the last part in the bin stays where it
    is, so without this the avoid list never clears and the cell stops at a part it can see."""
    pts = [np.asarray(a, float) for a in avoid]
    failures: dict[int, int] = {}
    for c in candidates:
        n = int(sum(np.linalg.norm(c.pick_point[:2] - a[:2]) < radius for a in pts))
        if c.pickable and n:
            failures[id(c)] = n
            c.pickable, c.reasons = False, c.reasons + ["a pick failed here just now"]
    pickable = [c for c in candidates if c.pickable]
    if not pickable and failures:
        retry = min((c for c in candidates if id(c) in failures),
                    key=lambda c: (failures[id(c)], -c.exposed_area_m2))
        if failures[id(retry)] < max_spot_failures:
            retry.pickable = True
            retry.reasons = [f"retrying: no other part, {failures[id(retry)]} failed pick(s) here"]
            pickable = [retry]
    return pickable


@behavior("Localize")
class Localize(ProcessBehaviour):
    """Capture the depth camera, segment parts inside a station's volume, estimate each part's
    centroid and top-surface normal from the depth points (outlier removal, normals), apply physical
    and suction checks, and write the best pickable part (largest exposed area). FAILS with
    'empty' when no part is seen at all, or 'no pickable part' when parts are seen but none passes."""

    Params = LocalizeParamsModel
    ports = {"target": Port.output(PartCandidate, "best pickable part"),
             "candidates": Port.output(list, "all candidates, pickable first"),
             "empty": Port.output(bool, "True when the region holds no part at all"),
             "pickable": Port.output(int, "how many pickable parts the last capture showed"),
             "avoid": Port.input(list, "pick points that failed recently (skipped)", required=False)}
    devices = {"camera": DepthCamera}

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        # open3d (point cleaning, normals) loads with the tree: imported at the first capture it
        # stalled the first cycle ~0.4 s, on a real cell in the middle of production
        import open3d  # noqa: F401
        if self.params.segmenter == "maskrcnn":
            # torch and torchvision likewise (2.6 s of CPU here); the model itself loads in 0.03 s
            # at the first capture, through the run's service (which a fault campaign wraps)
            import perception.models.maskrcnn  # noqa: F401

    def _segmenter(self):
        if self.params.segmenter == "maskrcnn":
            from perception.segmenter import MaskRCNNSegmenter
            return self.context.service("segmenter:maskrcnn", MaskRCNNSegmenter)
        from perception.classical import ClassicalSegmenter
        return self.context.service("segmenter:classical", ClassicalSegmenter)

    def process(self):
        p = self.params
        region = station_region(self.context, p.region)
        if p.settle_time:
            yield from self.sleep(p.settle_time)
        deadline = self.now + p.wait_for_part
        box = self._area_of_interest(region)
        seen_before = None   # the best pickable part of the previous capture (still_within)
        grey_before = None   # the previous capture's grey image (still_within)
        region_px = None
        while True:
            camera = self.device("camera")
            job = camera.capture() if box is None else camera.capture(roi=box)
            frame: DepthFrame = yield from self.wait(job)
            grey_now = None
            if p.still_within > 0:
                grey_now = _grey(frame.image)
                if region_px is None or region_px.shape != grey_now.shape:
                    region_px = roi_mask(frame, region, margin=0.01)
            started = time.perf_counter()
            candidates, n_instances = self.analyse(frame, region)
            compute = time.perf_counter() - started
            if self.context.clock.simulated and p.processing_time > 0:
                yield from self.sleep(p.processing_time)
            pickable = apply_avoid(candidates, self.read("avoid") or [], p.avoid_radius,
                                   p.max_spot_failures)
            self.write("candidates", candidates)
            self.write("empty", n_instances == 0)
            self.write("pickable", len(pickable))
            # still_within: is the best part lying still (the journal says by what it was told)?
            still = None
            if pickable and p.still_within > 0:
                if seen_before is not None and np.linalg.norm(
                        np.asarray(pickable[0].centroid) - seen_before) <= p.still_within:
                    still = "centroid"
                elif image_still(grey_before, grey_now, region_px, p.still_grey, p.still_pixels):
                    still = "grey image"
            self.emit("localized", region=p.region, instances=n_instances, pickable=len(pickable),
                      compute_s=round(compute, 4),
                      best=pickable[0].to_dict() if pickable else None,
                      rejected=rejected_instances(candidates, self._dropped),
                      **({"still": still} if p.still_within > 0 else {}))
            if pickable and p.still_within > 0 and self.now + p.retry_period <= deadline \
                    and still is None:
                seen_before = np.asarray(pickable[0].centroid, float)   # moving, or seen once
                grey_before = grey_now
                yield from self.sleep(p.retry_period)
                continue
            grey_before = grey_now
            if pickable:
                self.write("target", pickable[0])
                return Status.SUCCESS
            seen_before = None
            if self.now + p.retry_period > deadline:
                break
            yield from self.sleep(p.retry_period)
        if n_instances == 0:
            raise Failed(f"empty: no part seen in {p.region}")
        reasons = sorted({r for c in candidates for r in c.reasons})
        raise Failed(f"no pickable part in {p.region} ({n_instances} seen: {'; '.join(reasons)})")

    def _area_of_interest(self, region: Region) -> PixelBox | None:
        """The pixels the analysis looks at, or None for the whole frame. Classical: the region's
        floor rectangle as seen, grown by AOI_MARGIN_PX for the filters. Maskrcnn: the largest
        window the network can be run on around the region grown by `network_pad`
        (perception/window.py `capture_box`: the network also sees the grey around the bin)."""
        p = self.params
        if not p.area_of_interest:
            return None
        camera = self.device("camera")
        k = camera.intrinsics
        if p.segmenter == "maskrcnn":
            from perception.window import capture_box
            cfg = self._segmenter().config
            y0, y1, x0, x1 = capture_box(k, camera.pose, region.lo, region.hi, grow=p.network_pad,
                                         px_per_m=cfg.px_per_m, net_hw=(cfg.min_size, cfg.max_size))
            return PixelBox(x0, y0, x1, y1).clipped(k.width, k.height)
        mask = region_mask(k, camera.pose, region, margin=0.01)
        return PixelBox.around(mask, margin=AOI_MARGIN_PX)

    def analyse(self, frame: DepthFrame, region: Region) -> tuple[list[PartCandidate], int]:
        p = self.params
        if frame.roi is not None:
            # the camera matched only its area of interest: the rest of the frame is empty, so
            # the analysis runs on that box alone (the same pixels, a fraction of the work; the
            # network's window lies inside it, `_area_of_interest`)
            frame = frame.cropped(frame.roi)
        roi = roi_mask(frame, region, margin=0.01)
        # the segmenter may see a smoothed depth; the part's points (pick point, normals) come
        # from the frame as captured (smoothed, a re-picked part on the brush did not seal)
        seen = _median_depth(frame.depth, p.depth_median_px) if p.depth_median_px else frame.depth
        depth = np.where(roi, seen, np.nan).astype(np.float32)
        grey = _grey(frame.image)
        seg = self._segmenter()
        if p.segmenter == "maskrcnn":
            instances = self._network_instances(seg, frame, grey, region, roi)
        else:
            instances = seg.segment(grey, depth, focal_px=frame.intrinsics.fx,
                                    bright_min=p.bright_part_grey or None,
                                    part_area_m2=p.part_area * 1e-4 or None)
        lp = LocalizeParams(cup_radius_m=p.cup_radius, min_area_factor=p.min_area_factor,
                            max_part_area_m2=p.part_area * 1e-4, wall_clearance_m=p.wall_clearance)
        self._dropped: list[dict] = []   # instances too thinly seen to be candidates (journaled)
        candidates = localize_parts(frame, [i.mask for i in instances], [i.label for i in instances],
                                    [i.score for i in instances], bin_region=region,
                                    floor_z=region.lo[2], params=lp, dropped=self._dropped)
        rec = self.context.recorder
        if getattr(rec, "enabled", False):
            rec.log_image(f"camera/{p.region}/grey", grey)
            rec.log_depth(f"camera/{p.region}/depth", frame.depth)
            for c in candidates:
                rec.log_points(f"parts/{p.region}/{c.index}", c.centroid[None, :])
        return candidates, len(instances)

    def _network_instances(self, seg, frame: DepthFrame, grey: np.ndarray, region: Region,
                           roi: np.ndarray) -> list:
        """The network on a window around the region grown by `network_pad` (perception/window.py:
        the cell-like training scenes are cut the same way), given the camera's fx so it rescales
        the image to its pixel scale; detections of the job's classes whose centroid (or
        `network_min_inside` of their mask) lies in the region, clipped to it as the classical
        segmenter's masks are."""
        from perception.segmenter import Instance
        from perception.window import centroid_inside, region_pixels

        p = self.params
        grown = region_pixels(frame.intrinsics, frame.camera_pose, region.lo, region.hi,
                              grow=p.network_pad, shape=frame.depth.shape)
        # always a window around the grown region (in a frame cropped to the area of interest
        # the region fills most of the image, which Predictor.predict would otherwise take as
        # a whole scene)
        found = seg.segment(grey, np.where(grown, frame.depth, np.nan).astype(np.float32),
                            fx=frame.intrinsics.fx, around_valid=True)
        keep = {c.strip() for c in p.network_classes.split(",") if c.strip()}
        out = []
        for inst in found:
            if keep and inst.label not in keep:
                continue
            clipped = inst.mask & roi
            n = int(clipped.sum())
            if n == 0 or not (centroid_inside(inst.mask, roi) or n >= p.network_min_inside * inst.area):
                continue
            out.append(Instance.from_mask(clipped, inst.score, inst.label))
        return out


def _median_depth(depth: np.ndarray, k: int) -> np.ndarray:
    """The depth median-filtered (k x k); pixels without depth stay without."""
    d = depth.astype(np.float32)
    missing = ~np.isfinite(d)
    out = cv2.medianBlur(np.where(missing, 0.0, d).astype(np.float32), k)
    out[missing | (out <= 0)] = np.nan
    return out


BRUSH_HOVER_RAISE_M = 0.03   # Brush: approach this much higher when the planned one is too near
AOI_MARGIN_PX = 12   # around the region's pixels: > the median (5), dilation (3) and gradient reach


def _grey(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def image_still(before: np.ndarray | None, now: np.ndarray | None, mask: np.ndarray | None,
                tol: int, max_share: float) -> bool:
    """Did the grey image inside `mask` stay put between two captures: at most `max_share` of its
    pixels changed by more than `tol` levels? (Whatever lies there lies still, however a
    segmenter cuts it.)"""
    if before is None or now is None or mask is None or before.shape != now.shape:
        return False
    n = int(np.count_nonzero(mask))
    if n == 0:
        return False
    moved = np.count_nonzero(np.abs(now[mask].astype(np.int16) - before[mask].astype(np.int16)) > tol)
    return moved <= max_share * n


def roi_mask(frame: DepthFrame, region: Region, margin: float = 0.0) -> np.ndarray:
    """Pixels whose line of sight passes through the region's box (shrunk by margin in XY)."""
    return region_mask(frame.intrinsics, frame.camera_pose, region, margin)


def region_mask(k: CameraIntrinsics, camera_pose: Pose, region: Region,
                margin: float = 0.0) -> np.ndarray:
    """`roi_mask` from a camera's intrinsics and pose (before anything is captured)."""
    lo = np.asarray(region.lo) + [margin, margin, 0]
    hi = np.asarray(region.hi) - [margin, margin, 0]
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    cam_inv = camera_pose.inverse().as_matrix()
    pc = corners @ cam_inv[:3, :3].T + cam_inv[:3, 3]
    uv = np.stack([k.fx * pc[:, 0] / pc[:, 2] + k.cx, k.fy * pc[:, 1] / pc[:, 2] + k.cy], axis=1)
    # the floor rectangle is what we want; the top rectangle would add the inner walls
    floor_uv = uv[corners[:, 2] == lo[2]]
    hull = cv2.convexHull(np.round(floor_uv).astype(np.int32))
    mask = np.zeros((k.height, k.width), np.uint8)
    cv2.fillConvexPoly(mask, hull, 1)
    return mask.astype(bool)


# --- Pick ---------------------------------------------------------------------------------------

class PickParams(MotionParams):
    approach_height: float = param(0.03, unit="m", ge=0.01, le=0.3,
                                   doc="start of the guarded descent, along the normal (the planned "
                                       "move's straight approach line ends here)")
    approach_speed: float = param(0.12, unit="m/s", gt=0, le=0.3, doc="guarded descent speed")
    contact_force: float = param(4.0, unit="N", gt=0.5, le=80, doc="force that means 'in contact' (the cup bellows compresses ~2.5 mm)")
    overtravel: float = param(0.015, unit="m", gt=0, le=0.2,
                              doc="travel past the expected contact height before giving up")
    seal_timeout: float = param(0.6, unit="s", gt=0, le=5, doc="time allowed for the seal to form")
    press_depth: float = param(0.004, unit="m", ge=0, le=0.012,
                               doc="press the cup this far past first contact (bellows compression)")
    height_tolerance: float = param(0.015, unit="m", gt=0, le=0.1,
                                    doc="contact height must match the expected part height")
    collision_force: float = param(60.0, unit="N", gt=1, le=300,
                                   doc="force jump while lifting that means a collision")
    new_part: bool = param(True, doc="picking a new part from the bin (assigns a new part tag)")
    max_tilt_deg: float = param(15.0, unit="deg", ge=0, le=45,
                                doc="steepest approach from vertical (steeper patches: this far)")
    part_mass: float = param(0.047, unit="kg", ge=0, le=20,
                             doc="expected mass of a part (caked insole, Table 3.1: 48.6 g): with it "
                                 "the F/T torque of the lifted part gives its centre of mass (0: off)")
    weigh_time: float = param(0.15, unit="s", ge=0, le=2,
                              doc="hold still after the lift to read the part's torque on the F/T")
    max_weight_factor: float = param(1.8, ge=0, le=20,
                                     doc="a lifted load weighing more than this many part_mass is more "
                                         "than one part (others lying on the picked one came up with "
                                         "it): it is put back where it came from and the pick fails "
                                         "(0: no check). Measured on 130 single insoles: 30-65 g of "
                                         "47; another part half resting on the lifted one: 78 g (it "
                                         "slides off: 1.6 put that back and cost a pile its last "
                                         "part); three parts 120-149 g")
    far_load_factor: float = param(1.5, ge=0, le=20,
                                   doc="a load heavier than this many part_mass whose centre of mass "
                                       "(from the torque and part_mass) also lies further than "
                                       "far_com_offset from the cup is more than one part too: put "
                                       "back (single insoles weigh up to 1.38 parts; 0: no check)")
    far_com_offset: float = param(0.11, unit="m", ge=0, le=1,
                                  doc="see far_load_factor: about a part's half length (the insole: "
                                      "125 mm)")
    tare_settle: float = param(0.1, unit="s", ge=0, le=2,
                               doc="stand still this long above the pick point before taring the F/T: "
                                   "its last samples are the tare, and tared right at the end of the "
                                   "approach they held the move's deceleration (an insole then "
                                   "weighed -110 to -12 g against its 47 g, session 12)")
    descent_lean_deg: float = param(5.0, unit="deg", ge=0, le=10,
                                    doc="when no descent turned towards vertical is clear of the "
                                        "stations, try leaning this far from vertical, eight ways "
                                        "round (0: never)")
    lift_vertical: bool = param(True, doc="lift the sealed part straight up, not back along the pick "
                                          "normal (a part sloping down towards a bin wall was driven "
                                          "into the wall's foot by a lift along its normal: 120 N on "
                                          "the cup, dropped over the wall)")


@behavior("Pick")
class Pick(MovesMixin, ProcessBehaviour):
    """Pick the target part with the suction cup (thesis 3.4.2): move above the pick point, descend
    along the surface normal under a force guard until contact, vacuum on, check the seal and that
    the contact height matches the part's expected height, then lift while watching the F/T sensor
    (a sudden large force is a collision: stop) and the seal (a drop is reported)."""

    Params = PickParams
    ports = {"target": Port.input(PartCandidate, "part to pick (from Localize)"),
             "part_tag": Port.input(str, "tag of the part when re-picking it", required=False),
             "held": Port.output(str, "tag of the part now in the cup"),
             "held_offset": Port.output(list, "the part's seen centroid relative to the cup, tool "
                                              "frame (m)"),
             "held_level": Port.output(list, "the held part's plane normal (up out of its top face) in "
                                             "the tool frame: Brush turns the tool so it points up"),
             "held_com": Port.output(list, "the held part's centre of mass relative to the cup, tool "
                                           "frame (m), from the F/T torque after the lift; None when "
                                           "the reading is implausible (the part still rests on something)"),
             "failed_picks": Port.inout(list, "pick points that failed (Localize avoids them)")}
    devices = {"arm": Arm, "vacuum": Vacuum, "ft": ForceTorque}

    def process(self):
        self._touching = None
        try:
            result = yield from self._pick()
        except Failed:
            target = self.read("target")
            if target is not None:
                failed = list(self.read("failed_picks") or [])
                self.write("failed_picks", failed[-9:] + [np.asarray(target.pick_point).tolist()])
            if self._touching is not None:  # back off the part before giving up (never fail in contact)
                self.device("vacuum").set_vacuum(False)
                yield from self.guarded_lift(self.device("arm"), self._touching)
            raise
        self.write("failed_picks", [])
        return result

    def _descent_target(self, arm: Arm, target: PartCandidate):
        """(target, approach normal) of the first clear descent: the pick point, then the part's
        other flat patches further from the walls (Localize's `alternatives`), each approached
        along its normal within max_tilt_deg; the first refusal's reason when none is clear."""
        options = [target] + [dataclasses.replace(target, pick_point=np.asarray(pt, float),
                                                  normal=np.asarray(nn, float))
                              for pt, nn in (target.alternatives or [])]
        refused: Failed | None = None
        for k, option in enumerate(options):
            option = self._within_tilt(option)
            try:
                chosen, n = yield from self._clear_descent(arm, option, np.asarray(option.normal, float))
            except Failed as e:
                refused = refused or e
                continue
            if k:
                moved = np.linalg.norm(np.asarray(option.pick_point) - np.asarray(target.pick_point))
                self.emit("pick_point_moved", part=self.read("part_tag"), alternative=k,
                          moved_mm=round(float(moved) * 1000, 1), why=str(refused)[:200])
            return chosen, n
        raise refused

    def _within_tilt(self, target: PartCandidate) -> PartCandidate:
        """The target with its normal turned to at most max_tilt_deg from vertical: a steep patch
        (a part leaning in the tray) is approached tilted only so far (the bellows lip takes the
        rest, within the cup's normal tolerance); the arm may not reach the full tilt next to a
        station."""
        p = self.params
        n = np.asarray(target.normal, float) / np.linalg.norm(target.normal)
        tilt = float(np.arccos(np.clip(n[2], -1.0, 1.0)))
        if tilt > np.radians(p.max_tilt_deg):
            side = n - n[2] * np.array([0.0, 0.0, 1.0])
            side /= np.linalg.norm(side)
            a = np.radians(p.max_tilt_deg)
            n = np.array([0.0, 0.0, np.cos(a)]) + side * np.sin(a)
        return dataclasses.replace(target, normal=n)

    def _clear_descent(self, arm: Arm, target: PartCandidate, n: np.ndarray):
        """The approach direction for the guarded descent. The planner checks the move to the
        point above the part, not the descent itself; with the cup tilted towards a bin wall the
        tool's upper links can meet the wall's top before the cup seals (a part that gives way, a
        cup that leaks: seen as a 950 N protective stop). So the line down to where the cup's lip
        presses is checked against the stations first, and the approach turned towards vertical
        (half way, then straight down: the bellows takes up to ~20 deg of surface slope) until it
        is clear, then leaning `descent_lean_deg` off vertical eight ways round; if none is, the
        pick point fails here, before anything moves."""
        p = self.params
        svc = self._planner() if hasattr(self, "_planner") else None
        if svc is None:
            return target, n
        q = arm.state().joint_positions
        reasons = []
        # then, the vertical refused, leaning a few degrees each way round: the F/T sensor ~0.1 m
        # above the lip moves ~9 mm at 5 deg while the rim drops only 2.2 mm (a thin part on the
        # floor against a 100 mm wall; leaning 12-15 deg put the rim on the floor, session 12)
        lean = np.radians(p.descent_lean_deg)
        leans = [np.array([np.sin(lean) * np.cos(a), np.sin(lean) * np.sin(a), np.cos(lean)])
                 for a in np.radians(np.arange(0, 360, 45))] if lean > 0 else []
        shares = [0.0] if n[2] > 1.0 - 1e-9 else [0.0, 0.5, 1.0]
        for k, share in enumerate(shares + [None] * len(leans)):
            if share is None:
                nk = leans[k - len(shares)]
            else:
                nk = _tilt_towards_vertical(n, share) if share else n
            tk = dataclasses.replace(target, normal=nk) if share != 0.0 else target
            pose = tk.pick_pose.as_matrix()
            start, end, deep = pose.copy(), pose.copy(), pose.copy()
            start[:3, 3] = np.asarray(target.pick_point) + nk * p.approach_height
            # the line (cup included) stops 5 mm short: a cup landing tilted on a thin part on the
            # floor comes within the line margin of the floor, and its lip conforms there
            end[:3, 3] = np.asarray(target.pick_point) + nk * 0.005
            # the cup's lip lands on the pick point; the bellows then compresses at contact
            # (~2.5 mm) and by the press: the links above the cup go that much further down
            deep[:3, 3] = np.asarray(target.pick_point) - nk * (p.press_depth + 0.003)
            fut = svc.line_clear(q, start, end, T_deep=deep, what="descent to the pick point")
            while not self.context.clock.simulated and not fut.done():
                yield   # on hardware the tree keeps ticking while the planner checks
            why = fut.result()
            if why is None:
                if share != 0.0:
                    self.emit("approach_turned", part=self.read("part_tag"),
                              towards_vertical=share if share is not None else 1.0,
                              leaned=share is None,
                              tilt_deg=round(float(np.degrees(np.arccos(np.clip(nk[2], -1, 1)))), 1),
                              why=reasons[0][:200])
                return tk, nk
            reasons.append(why)
        raise Failed(f"no clear descent to the pick point: {reasons[0]}")

    def _pick(self):
        p = self.params
        target: PartCandidate | None = self.read("target")
        if target is None:
            raise Failed("no target part on the blackboard")
        arm, vac, ft = self.device("arm"), self.device("vacuum"), self.device("ft")
        if vac.state().seal_ok:
            # the cup holds something already (a release that did not happen: stuck relay); a
            # second part cannot be picked, and the first must not be carried into the bin
            raise Failed("the cup is already sealed on something: it must be emptied before a pick")
        target, n = yield from self._descent_target(arm, target)
        pick_pose = target.pick_pose
        above = Pose(tuple(np.asarray(target.pick_point) + n * p.approach_height), pick_pose.quaternion)
        yield from self.transit_to(arm, above)
        if p.tare_settle > 0:
            yield from self.sleep(p.tare_settle)
        ft.tare()
        vac.set_vacuum(True)  # suction on during the descent: the seal forms as the lip lands
        contact: ContactResult = yield from self.wait(
            arm.guarded_move(tuple(-n), p.approach_speed, p.approach_height + p.overtravel,
                             p.contact_force))
        if not contact.contact:
            vac.set_vacuum(False)
            raise Failed("no contact with the part within the descent limit",
                         travelled=contact.travelled)
        reached = np.asarray(contact.tcp_pose.position)
        height_error = float((reached - np.asarray(target.pick_point)) @ n)
        self._touching = n
        if p.press_depth > 0 and not vac.state().seal_ok:
            # compress the bellows a little so the lip conforms to the surface (a contact move:
            # guarded, so a hard obstacle stops it)
            yield from self.wait(arm.guarded_move(tuple(-n), p.approach_speed / 2, p.press_depth,
                                                  p.collision_force))
        try:
            yield from self.wait_until(lambda: vac.state().seal_ok, p.seal_timeout, "vacuum seal")
        except Exception:
            vac.set_vacuum(False)
            raise Failed("no vacuum seal on the part", level_kpa=vac.state().vacuum_level)
        if abs(height_error) > p.height_tolerance:
            vac.set_vacuum(False)
            raise Failed(f"contact {height_error * 1000:+.1f} mm from the expected part height",
                         height_error_m=height_error)
        tag = self.read("part_tag") if not p.new_part else None
        tag = tag or _next_part_tag(self.context)
        self.write("held", tag)
        # where the part hangs from the cup (the pick point is the flattest patch, not the
        # centroid): DropInFlipper centres the part, not the cup, on the drop point
        seen = pick_pose.as_matrix()[:3, :3].T @ (np.asarray(target.centroid, float)
                                                  - np.asarray(target.pick_point, float))
        self.write("held_offset", [float(seen[0]), float(seen[1]), 0.0])
        # how the part lies relative to the cup: the cup came in along the pick patch's normal,
        # which is not the part's (a curved insole, or one leaning in the pile); kept in the tool
        # frame of the seal so Brush can present the part's face level to the bristles
        sealed_pose = arm.state().tcp_pose
        self._sealed_z = float(sealed_pose.position[2])     # _put_back lowers the load to here
        sealed_at = sealed_pose.as_matrix()[:3, :3]
        level = sealed_at.T @ np.asarray(target.part_normal, float)
        self.write("held_level", (level / np.linalg.norm(level)).tolist())
        self.emit("part_state", part=tag, state="in_cup", place="cup")
        baseline = ft.wrench().force_norm()

        def watch_lift():
            if not vac.state().seal_ok:
                vac.set_vacuum(False)
                self.write("held", None)
                where = np.round(arm.state().tcp_pose.position, 3).tolist()
                self.emit("part_state", part=tag, state="dropped", place=f"below {where}")
                raise Failed("part dropped while lifting", part=tag)
            if ft.wrench().force_norm() - baseline > p.collision_force:
                arm.stop()
                raise Failed("collision while lifting (force jump)", part=tag)

        # (off the contact in one direction: the surface faces up, so straight up leaves it too)
        lift = np.array([0.0, 0.0, 1.0]) if p.lift_vertical else n
        yield from self.guarded_lift(arm, lift, watch=watch_lift)
        self._touching = None
        self.write("held_com", None)
        if p.part_mass > 0 and p.weigh_time > 0:
            yield from self.sleep(p.weigh_time)
            watch_lift()
            samples = ft.samples_since(self.now - p.weigh_time * 0.8)
            load = hanging_load(samples)
            com = com_from_torque(samples, p.part_mass)
            if more_than_one_part(load, com, p):
                yield from self._put_back(arm, vac, tag, load)
            self.write("held_com", None if com is None else [float(com[0]), float(com[1]), 0.0])
            if com is not None:
                self.emit("part_weighed", part=tag, com_offset_mm=np.round(com * 1000, 1).tolist(),
                          load_g=None if load is None else round(load * 1000, 1))
        # no separate climb to transit height: the next move starts with its own straight,
        # collision-checked lift (one planned trajectory instead of two moves)
        return Status.SUCCESS

    def _put_back(self, arm: Arm, vac: Vacuum, tag, load: float):
        """More than one part came up (the F/T weighs the load hanging from the cup): lower it
        straight back onto where it came from, let go, leave upwards, and fail the pick (its spot
        goes on the avoid list, so Localize tries another part first)."""
        p = self.params
        self.emit("more_than_one_part", part=tag, load_g=round(load * 1000, 1),
                  part_mass_g=round(p.part_mass * 1000, 1))
        # down by what the lift raised it (+ 5 mm: the parts on top rest again before the cup
        # reaches the seal height), guarded: what it meets on the way stops it
        down = max(0.005, float(arm.state().tcp_pose.position[2]) - self._sealed_z + 0.005)
        yield from self.wait(arm.guarded_move((0.0, 0.0, -1.0), p.approach_speed, down,
                                              p.contact_force))
        vac.set_vacuum(False)
        yield from self.sleep(0.3)     # the vacuum falls and the lip lets go
        self.write("held", None)
        self.write("held_com", None)
        # back where it was: among the parts to be cleaned, or in the flipper's tray (a re-pick)
        state, place = ("in_bin", "origin_bin") if p.new_part else ("in_flipper", "flipper_exit")
        self.emit("part_state", part=tag, state=state, place=place)
        yield from self.guarded_lift(arm, np.array([0.0, 0.0, 1.0]))
        raise Failed(f"more than one part came up: the cup's load weighed {load * 1000:.0f} g, "
                     f"a part {p.part_mass * 1000:.0f} g; put back", part=tag)


# --- Brush --------------------------------------------------------------------------------------

class BrushParams(MotionParams):
    station: str = param("brush", doc="brush station (its `size` is the brush area)")
    side: int = param(1, ge=1, le=2, doc="which side is being brushed (for the report)")
    pattern: Literal["spiral", "rectangle", "spiral+rectangle"] = param(
        "spiral+rectangle", doc="cleaning path (thesis Fig 3.8)")
    time_limit: float = param(20.0, unit="s", gt=0, le=300, doc="brushing time for this side")
    normal_force: float = param(6.0, unit="N", gt=0.5, le=100, doc="regulated brushing force")
    tare_settle: float = param(0.1, unit="s", ge=0, le=2,
                               doc="stand still this long over the brush before the F/T is tared and "
                                   "the descent starts (whose first sample is the force loop's zero): "
                                   "tared at the end of the move its deceleration read as 0.7 N of "
                                   "load, and the cell brushed at ~5.3 N for 6 (session 12)")
    brush_speed: float = param(0.08, unit="m/s", gt=0, le=0.5, doc="sliding speed along the path")
    max_radius: float = param(0.04, unit="m", gt=0, le=0.2, doc="spiral's outer radius")
    pitch: float = param(0.01, unit="m", gt=0, le=0.1, doc="spiral's radial step per turn")
    rect_width: float = param(0.08, unit="m", gt=0, le=0.4, doc="rectangle along its direction")
    rect_height: float = param(0.04, unit="m", gt=0, le=0.4, doc="rectangle across")
    rect_direction_deg: float = param(0.0, unit="deg", ge=-180, le=180, doc="rectangle direction")
    spiral_share: float = param(0.6, ge=0, le=1, doc="share of the time on the spiral")
    hover: float = param(0.03, unit="m", gt=0, le=0.4,
                         doc="start of the descent above the bristles (the planner keeps the held part 10 mm clear)")
    contact_force: float = param(3.0, unit="N", gt=0.5, le=60, doc="force that means 'on the brush'")
    # 0.15 m/s loaded a weakly held part's cup with 37-43 N at contact against its 25 N hold;
    # 0.05 m/s 23.5 N (docs/STATUS.md #4, session 9)
    approach_speed: float = param(0.05, unit="m/s", gt=0, le=0.3, doc="descent speed onto the brush")
    area_margin: float = param(0.01, unit="m", ge=0, le=0.1, doc="keep the path this far inside")
    level_part: bool = param(True, doc="turn the tool so the held part's face (Pick's `held_level`) is "
                                       "level on the bristles, not the tool axis vertical")
    along_brush: bool = param(True, doc="turn the tool about its axis so the held part's long axis (tool "
                                        "X: Pick takes a part along it) lies along the brush's longer "
                                        "side, not across it: the part stays over the bristles and "
                                        "clear of what is beside the brush (the origin bin)")
    max_level_deg: float = param(12.0, unit="deg", ge=0, le=30,
                                 doc="largest tool tilt from vertical used to level the part")
    max_peel_moment: float = param(0.0, unit="N m", ge=0, le=5,
                                   doc="cap on the brushing force's moment about the cup (force x its "
                                       "lever arm, from the F/T after a short dwell): a part held off "
                                       "its centre is brushed with less force instead of peeling off "
                                       "the cup (the 50 mm bellows cup at 20 kPa holds ~0.29 N m with "
                                       "nothing else on it; 0.18 leaves room for the bristles' "
                                       "friction). 0: no cap (the default: measured, the cap took side 2 "
                                       "of most insoles down to 2 N and did not save more parts)")
    min_brush_force: float = param(2.0, unit="N", gt=0, le=50,
                                   doc="the peel cap never sets the brushing force below this")
    min_force_share: float = param(0.75, ge=0, le=1,
                                   doc="mean brushing force below this share of the set force means "
                                       "the part is no longer between cup and bristles (0: no check)")
    part_mass: float = param(0.047, unit="kg", ge=0, le=20,
                             doc="expected mass of the held part: with it the F/T torque after the lift "
                                 "says whether the part has moved in the cup (0: no check)")
    reweigh_time: float = param(0.1, unit="s", ge=0, le=2,
                                doc="hold still after the lift to weigh the part again (the F/T was "
                                    "tared with it in the cup before the descent)")
    max_held_offset: float = param(0.0, unit="m", ge=0, le=0.5,
                                   doc="a part held further than this from its centre of mass "
                                       "(Pick's F/T weighing, `held_com`) is put down on the bristles "
                                       "with its centre of mass over the brush before brushing, for "
                                       "the lost-part branch to pick it again nearer its centre (once "
                                       "per part): 6 N at 0.12 m is 0.7 N m about a cup that peels at "
                                       "~0.3 N m, yet levelled parts held 130-196 mm off centre were "
                                       "often brushed without a peel. 0 (default): never")
    max_shift: float = param(0.055, unit="m", gt=0, le=0.2,
                             doc="a centre of mass moved further than this while brushing means the "
                                 "part has shifted in the cup. Measured without a shift after 20 s "
                                 "of brushing: 4-33 mm, mean 18 mm over 22 sides (the F/T's torque "
                                 "drift since the tare and the powder brushed off), so 55 mm; a part "
                                 "that slid off the cup's footprint and sealed again moves ~80 mm")


@behavior("Brush")
class Brush(MovesMixin, ProcessBehaviour):
    """Brush the underside of the held part (thesis 3.4.2): over the brush rack, lower until contact,
    then hybrid force/position control along a spiral and/or rectangular path inside the brush area,
    for the side's time limit. The seal is watched throughout: a part lost from the cup ends the
    brushing at once with FAILURE ('part lost'), so the tree can recover instead of brushing air."""

    Params = BrushParams
    ports = {"held": Port.inout(str, "tag of the part in the cup (cleared if it is lost)"),
             "lost": Port.output(bool, "True when the part was lost from the cup while brushing"),
             "lost_part": Port.output(str, "tag of the part lost while brushing (the recovery re-picks "
                                           "it under the same tag)"),
             "held_level": Port.input(list, "the held part's plane normal in the tool frame (from "
                                            "Pick); without it the tool points straight down",
                                      required=False),
             "held_com": Port.input(list, "the held part's centre of mass in the tool frame (from "
                                          "Pick's weighing)", required=False),
             "regripped": Port.inout(str, "tag of the last part put down to be picked nearer its "
                                          "centre of mass (once per part)")}
    devices = {"arm": Arm, "vacuum": Vacuum, "ft": ForceTorque}

    def process(self):
        p = self.params
        arm, vac, ft = self.device("arm"), self.device("vacuum"), self.device("ft")
        tag = self.read("held")
        # one reading for both uses below (a sensor read draws from the simulated sensor's noise)
        sealed = vac.state().seal_ok
        if sealed:
            # an empty cup keeps the flag: a part lost on the brush that was not picked again
            # still lies there (the tree asks the operator before another part is brushed)
            self.write("lost", False)
        area = station_region(self.context, p.station)
        centre = ((area.lo[0] + area.hi[0]) / 2, (area.lo[1] + area.hi[1]) / 2)
        top = area.lo[2]  # the station's position is the bristle tips; its size the space above
        yaw = arm.state().tcp_pose.rpy()[2]
        if p.along_brush:
            yaw = yaw_along_longer_side(area, yaw)
        start = tool_down((centre[0], centre[1], top + p.hover), yaw)
        if p.level_part:
            start = levelled(start, self.read("held_level"), np.radians(p.max_level_deg))
        com = self.read("held_com")
        offset = 0.0 if com is None else math.hypot(float(com[0]), float(com[1]))
        regrip = (p.max_held_offset > 0 and tag is not None and offset > p.max_held_offset
                  and self.read("regripped") != tag)
        if regrip:
            # put it down with its centre of mass over the brush (the cup kept over the bristles)
            off = start.as_matrix()[:3, :2] @ np.asarray(com[:2], float)
            m = p.area_margin
            cx = float(np.clip(centre[0] - off[0], area.lo[0] + m, area.hi[0] - m))
            cy = float(np.clip(centre[1] - off[1], area.lo[1] + m, area.hi[1] - m))
            start = start.translated(cx - centre[0], cy - centre[1], 0.0)

        def watch_seal():
            if not vac.state().seal_ok:
                arm.stop()
                self._left_on_brush(vac, tag)
                raise Failed("part lost from the cup during brushing", part=tag)

        if not sealed:
            raise Failed("nothing in the cup to brush")
        raised = 0.0
        # a part that falls off the cup on the way (lifting out of the pile) lies wherever it
        # fell, not on the brush: reported lost there, nothing held, for the tree's next cycle
        in_transit = self.seal_watch(vac, arm, tag, "on the way to the brush")
        try:
            yield from self.transit_to(arm, start, watch=in_transit)
        except GoalInCollision as e:
            # a part held tilted or far off centre hangs low: the planner keeps its clearance
            # margin to the bristles, so the approach ends higher and the guarded descent goes
            # further (once: the part was rejected for a 2.5 mm shortfall)
            if "brush" not in str(e.what):
                raise
            raised = BRUSH_HOVER_RAISE_M
            self.emit("brush_approach_raised", part=tag, by_m=raised, reason=str(e)[:160])
            start = start.translated(0.0, 0.0, raised)
            yield from self.transit_to(arm, start, watch=in_transit)
        watch_seal()
        if p.tare_settle > 0:
            yield from self.sleep(p.tare_settle)
            watch_seal()
        ft.tare()
        contact = yield from self.wait(arm.guarded_move((0, 0, -1), p.approach_speed,
                                                        p.hover + raised + 0.05, p.contact_force),
                                       watch=watch_seal)
        if not contact.contact:
            raise Failed("no contact with the brush within the descent limit")
        if regrip:
            yield from self._put_down_to_regrip(arm, vac, tag, offset)
        self.emit("part_state", part=tag, state="on_brush", place=p.station, side=p.side)
        began = self.now
        force = p.normal_force
        if p.max_peel_moment > 0:
            force = yield from self._peel_limited_force(arm, ft, contact, tag, watch_seal)
        here = tuple(contact.tcp_pose.position[:2])
        lo, hi = area.lo[:2], area.hi[:2]
        segments = []
        if p.pattern in ("spiral", "spiral+rectangle"):
            t = p.time_limit * (p.spiral_share if p.pattern == "spiral+rectangle" else 1.0)
            segments.append((spiral_path(here, p.max_radius, p.pitch, p.brush_speed, t), t))
        if p.pattern in ("rectangle", "spiral+rectangle"):
            t = p.time_limit - sum(s[1] for s in segments)
            segments.append((rectangle_path(here, p.rect_width, p.rect_height,
                                            np.radians(p.rect_direction_deg), p.brush_speed, t), t))
        stats = []
        for path, t in segments:
            remaining = p.time_limit - (self.now - began)
            if remaining <= 0.05:
                break
            path = clip_to_area(path, lo, hi, p.area_margin)
            s = yield from self.wait(arm.force_path(path, force, p.brush_speed,
                                                    min(t, remaining)), watch=watch_seal)
            stats.append(s)
            mean = (s or {}).get("mean_force_n") if isinstance(s, dict) else None
            if mean is not None and mean < p.min_force_share * force:
                # the force loop could not reach the set force: the cup is pressing the bristles
                # without the part (it slid off the cup and the seal reading did not tell).
                # Vacuum off and look for it on the brush: if it was still in the cup after all,
                # it drops there and is found and picked again
                self._left_on_brush(vac, tag)
                raise Failed(f"brushing force {mean:.1f} N stayed below {p.min_force_share:.0%} of the "
                             f"set {force:.1f} N: the part has slipped off the cup", part=tag)
        self.emit("brushed", part=tag, side=p.side, duration_s=round(self.now - began, 3),
                  force_n=round(force, 2), segments=stats)
        # off the bristles with a guarded straight lift, seal watched (the next move plans from there)
        yield from self.guarded_lift(arm, np.array([0.0, 0.0, 1.0]), watch=watch_seal)
        if p.part_mass > 0 and p.reweigh_time > 0:
            yield from self._reweigh(arm, vac, ft, tag, watch_seal)
        self.emit("part_state", part=tag, state="in_cup", place="cup")
        return Status.SUCCESS

    def _left_on_brush(self, vac: Vacuum, tag, **why) -> None:
        """Vacuum off; the part lies on the bristles: journaled lost there, and the blackboard says
        so (`lost`, `lost_part`, nothing `held`) for the tree's lost-part branch to pick it again."""
        vac.set_vacuum(False)
        self.write("lost", True)
        self.write("lost_part", tag)
        self.write("held", None)
        self.emit("part_state", part=tag, state="lost", place=self.params.station, **why)

    def _put_down_to_regrip(self, arm: Arm, vac: Vacuum, tag, offset: float):
        """Leave the part on the bristles (vacuum off, the cup lifted off it) and fail with it
        journaled lost on the brush, so that the lost-part branch finds it and picks it at its seen
        centre: held `offset` m from its centre of mass, the first touch of the bristles would
        peel it off the cup (a tray pick at the part's visible end: up to 190 mm)."""
        p = self.params
        self.write("regripped", tag)
        self.emit("part_regrip", part=tag, offset_mm=round(offset * 1000, 1),
                  limit_mm=round(p.max_held_offset * 1000, 1))
        self._left_on_brush(vac, tag, reason="put down to be picked nearer its centre of mass")
        yield from self.sleep(0.3)       # the vacuum falls and the lip lets go
        yield from self.guarded_lift(arm, np.array([0.0, 0.0, 1.0]))
        raise Failed(f"part held {offset * 1000:.0f} mm from its centre of mass: put down on the "
                     f"brush to be picked again nearer it", part=tag)

    def _reweigh(self, arm: Arm, vac: Vacuum, ft: ForceTorque, tag, watch):
        """Weigh the part again after the lift. The F/T was tared with the part hanging in the cup
        before the descent, in the same tool orientation, so the torque now is the change: a part
        that slid across the cup while brushing (still sealed: the bellows seals on it again) has
        moved its centre of mass by the slide. Without one the reading still moves: the sensor's
        torque drifts during the 20 s of brushing and a few grams of powder come off (4-33 mm of
        apparent shift measured over 22 sides), hence `max_shift` 55 mm. A larger shift is more
        than the flipper drop can centre, so the part is put back on the bristles and released
        there, journaled (a `fault`: part shifted in the cup), and the tree's lost-part branch
        picks it again."""
        p = self.params
        yield from self.sleep(p.reweigh_time)
        watch()
        shift = com_from_torque(ft.samples_since(self.now - p.reweigh_time * 0.8), p.part_mass)
        if shift is None:
            return
        moved = float(np.linalg.norm(shift))
        self.emit("part_reweighed", part=tag, side=p.side, shift_mm=np.round(shift * 1000, 1).tolist())
        if moved <= p.max_shift:
            return
        self.emit("fault", device="vacuum", error_kind="part_shifted", part=tag,
                  message=f"part {tag} shifted {moved * 1000:.0f} mm in the cup while brushing "
                          f"(F/T centre of mass): put back on the brush to be picked again")
        # over the bristles with the part's centre of mass where it was (the slide moved it off
        # the cup's footprint: put down where the cup is, it would hang over the brush's edge)
        pose = arm.state().tcp_pose
        back = pose.as_matrix()[:3, :2] @ np.asarray(shift, float)
        yield from self.wait(arm.move_linear(pose.translated(-back[0], -back[1], 0.0),
                                             p.near_speed, 0.5), watch=watch)
        yield from self.wait(arm.guarded_move((0, 0, -1), p.approach_speed, 0.08, p.contact_force))
        self._left_on_brush(vac, tag)
        raise Failed(f"part shifted {moved * 1000:.0f} mm in the cup: released on the brush", part=tag)

    def _peel_limited_force(self, arm: Arm, ft: ForceTorque, contact: ContactResult, tag, watch):
        """The brushing force, capped so that its moment about the cup stays below `max_peel_moment`.
        The lever arm comes from the F/T (|M_xy| / |F_z|). At first contact (~3 N) it is the
        point that touched first, often a curved end far from the cup: so the cup presses at the
        force that lever allows for a short dwell (a 1 mm creep at 2.5 mm/s: the force loop
        settles, more of the face meets the bristles) and the lever measured there sets the
        force for the rest of the side. Journaled as `brush_force_limited` when it cuts."""
        p = self.params
        lever0 = contact_lever_arm(ft.samples_since(self.now - 0.05) or [contact.wrench])
        if lever0 is None or lever0 * p.normal_force <= p.max_peel_moment:
            return p.normal_force
        probe = max(p.min_brush_force, p.max_peel_moment / lever0)
        here = np.asarray(contact.tcp_pose.position[:2], float)
        dwell = 0.4
        yield from self.wait(arm.force_path(np.array([here + [0.001, 0.0]]), probe, 0.0025, dwell),
                             watch=watch)
        lever = contact_lever_arm(ft.samples_since(self.now - dwell / 2))
        lever = lever0 if lever is None else lever
        force = float(np.clip(p.max_peel_moment / max(lever, 1e-6), p.min_brush_force, p.normal_force))
        if force < p.normal_force:
            self.emit("brush_force_limited", part=tag, side=p.side, first_lever_mm=round(lever0 * 1000, 1),
                      lever_arm_mm=round(lever * 1000, 1), force_n=round(force, 2),
                      set_force_n=p.normal_force)
        return force


def _tilt_towards_vertical(n: np.ndarray, share: float) -> np.ndarray:
    """`n` turned `share` of the way to straight up."""
    v = (1.0 - share) * n + share * np.array([0.0, 0.0, 1.0])
    return v / np.linalg.norm(v)


def hanging_load(samples: list, max_side_force: float = 1.0) -> float | None:
    """Mass (kg) hanging from the tool, from F/T samples tared with the cup empty in the same
    orientation: the axial force / g. None when a side force above `max_side_force` N says the
    load does not hang freely (something still touches it)."""
    if not samples:
        return None
    w = np.mean([s.as_array() for s in samples], axis=0)
    if np.hypot(w[0], w[1]) > max_side_force:
        return None
    return float(w[2] / 9.81)


def more_than_one_part(load: float | None, com: np.ndarray | None, p: "PickParams") -> bool:
    """Does the weighed load say more than one part came up? Heavier than `max_weight_factor`
    parts; or heavier than `far_load_factor` parts (single insoles weigh up to 1.38) with the
    centre of mass, read from the torque with one part's mass, further than `far_com_offset` from
    the cup: the torque of two parts read as one's puts it beyond the part's own half length (a
    second insole lying on the picked one, 83 g at "136 mm", fell off on the way to the brush,
    session 13)."""
    if load is None or p.part_mass <= 0:
        return False
    if p.max_weight_factor > 0 and load > p.max_weight_factor * p.part_mass:
        return True
    return bool(p.far_load_factor > 0 and com is not None and load > p.far_load_factor * p.part_mass
                and float(np.hypot(com[0], com[1])) > p.far_com_offset)


def com_from_torque(samples: list, mass: float, max_offset: float = 0.2,
                    max_side_force: float = 1.0) -> np.ndarray | None:
    """Centre of mass (x, y in the tool frame, m) of a part hanging from the tool, from F/T samples
    tared with the cup empty in the same orientation: its weight m g along the tool axis at (x, y)
    puts tau_x = y m g, tau_y = -x m g on the sensor. The expected mass is used, not the axial
    reading (until session 12 Pick tared the F/T at the end of its approach move, whose
    deceleration then read as load: F_z gave 8-27 g for a 47 g insole; see `hanging_load`). None
    when the reading says the part is not hanging freely: a side force above `max_side_force` N
    or an offset beyond `max_offset` (something still touches it)."""
    if not samples or mass <= 0:
        return None
    w = np.mean([s.as_array() for s in samples], axis=0)
    if np.hypot(w[0], w[1]) > max_side_force:
        return None
    weight = mass * 9.81
    com = np.array([-w[4] / weight, w[3] / weight])
    return None if np.linalg.norm(com) > max_offset else com


def contact_lever_arm(samples: list, min_force: float = 1.0) -> float | None:
    """Lever arm (m) of a contact force about the tool axis from F/T samples (tool frame, tared
    before the contact): |M_xy| / |F_z| of their mean. A force along the axis at lateral distance
    d has the moment F d about any point of the axis (sensor or cup alike). None below
    `min_force` (nothing to divide by)."""
    if not samples:
        return None
    w = np.mean([s.as_array() for s in samples], axis=0)
    if abs(w[2]) < min_force:
        return None
    return float(np.hypot(w[3], w[4]) / abs(w[2]))


def yaw_along_longer_side(area: Region, current_yaw: float) -> float:
    """The tool yaw that puts tool X along the longer side of a station's region (world X or Y,
    either way round), the one nearest `current_yaw` (the wrist turns at most 90 deg)."""
    along_x = (area.hi[0] - area.lo[0]) >= (area.hi[1] - area.lo[1])
    base = 0.0 if along_x else np.pi / 2
    options = [base + k * np.pi for k in (-2, -1, 0, 1, 2)]
    return float(min(options, key=lambda a: abs(np.angle(np.exp(1j * (a - current_yaw))))))


def levelled(pose: Pose, level_in_tool: list | None, max_tilt: float) -> Pose:
    """`pose` turned (about its own position) so that the held part's plane normal, given in the
    tool frame, points straight up: the part's face meets the bristles level instead of with one
    end first (a part held 5 deg off square and 40 mm off its centre puts the whole brushing force
    at its low end, 0.1 m from the cup: a peel moment several times the cup's holding). The tilt
    is capped at `max_tilt` (the rest stays); None or a degenerate vector leaves the pose."""
    if level_in_tool is None:
        return pose
    v = np.asarray(level_in_tool, float)
    if v.shape != (3,) or not np.isfinite(v).all() or np.linalg.norm(v) < 1e-6:
        return pose
    T = pose.as_matrix()
    now = T[:3, :3] @ (v / np.linalg.norm(v))  # where the part's normal points with this pose
    up = np.array([0.0, 0.0, 1.0])
    axis = np.cross(now, up)
    s, c = float(np.linalg.norm(axis)), float(np.clip(now @ up, -1.0, 1.0))
    angle = float(np.arctan2(s, c))
    if s < 1e-9 or angle < 1e-4:
        return pose
    angle = min(angle, max_tilt)
    k = axis / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K  # Rodrigues
    T[:3, :3] = R @ T[:3, :3]
    return Pose.from_matrix(T)


# --- DropInFlipper ------------------------------------------------------------------------------

class DropParams(MotionParams):
    station: str = param("flipper_entrance",
                         doc="release point; its yaw (rpy_deg[2]) is the chute direction")
    release_timeout: float = param(0.8, unit="s", gt=0, le=5, doc="time for the vacuum to fall")
    release_level: float = param(5.0, unit="kPa", ge=0, le=80,
                                 doc="vacuum level under which the part counts as released")
    approach_height: float = param(0.06, unit="m", ge=0, le=0.3,
                                   doc="come over the entrance this far above the release point")
    max_centring: float = param(0.04, unit="m", ge=0, le=0.15,
                                doc="largest shift of the release point along the chute that centres "
                                    "the part on it")
    max_lateral_centring: float = param(0.01, unit="m", ge=0, le=0.05,
                                        doc="largest shift across the chute (its walls guide the part)")


@behavior("DropInFlipper")
class DropInFlipper(MovesMixin, ProcessBehaviour):
    """Carry the held part to the passive flipping station's entrance (thesis Fig 3.6) and release
    it; the station flips it by gravity and impact. Verifies the release (vacuum level falls)."""

    Params = DropParams
    ports = {"held": Port.inout(str, "tag of the part in the cup (cleared once released)"),
             "held_offset": Port.input(list, "the part's centroid relative to the cup, tool frame "
                                             "(from Pick)", required=False),
             "held_com": Port.input(list, "the part's centre of mass relative to the cup, tool frame, "
                                          "from the F/T (Pick); preferred to the seen centroid",
                                    required=False),
             "in_flipper": Port.output(str, "tag of the part now in the flipping station")}
    devices = {"arm": Arm, "vacuum": Vacuum}

    def process(self):
        p = self.params
        arm, vac = self.device("arm"), self.device("vacuum")
        tag = self.read("held")
        drop = station_pose(self.context, p.station)
        # the part's long axis (the tool's X since Pick) along the chute, toe or heel first,
        # whichever needs the smaller wrist turn
        chute = drop.rpy()[2]
        # where the part's weight is: the F/T's centre of mass if Pick could weigh it, else the seen
        # centroid (of a part half hidden in the pile that is not its centre of mass: picked at
        # its seen centroid, a part went down the chute light end first and fell out)
        offset = self.read("held_com") or self.read("held_offset")
        if offset is not None and abs(float(offset[0])) > 0.005:
            # the heavier end down the chute (tool X at the chute's yaw points down-slope), and
            # the part's centroid, not the cup, over the drop point: a part held by its up-slope
            # end with the cup at the drop point hangs over the chute's top edge and falls out
            yaw = chute if float(offset[0]) > 0 else chute + np.pi
            # along the chute up to max_centring; across it hardly at all (the chute's side walls
            # guide the part, and a cup shifted 40 mm sideways ended 7 mm from the wall, where no
            # move could start: the F/T centre of mass has lateral offsets the seen centroid had not)
            offset = np.asarray(offset, float)
            offset = np.array([np.clip(offset[0], -p.max_centring, p.max_centring),
                               np.clip(offset[1], -p.max_lateral_centring, p.max_lateral_centring), 0.0])
            c, s_ = np.cos(yaw), np.sin(yaw)
            shift = np.array([c * offset[0] + s_ * offset[1], s_ * offset[0] - c * offset[1], 0.0])  # tool X, Y
            # the entrance is near the edge of the arm's reach: when the centred drop is out of
            # reach, centre less (the heavier end down-slope matters more than the centring)
            seed = arm.state().joint_positions
            for share in (1.0, 0.5, 0.0):
                target = tool_down(tuple(np.asarray(drop.position, float) - share * shift), yaw)
                if all(arm.inverse_kinematics(t, seed=seed) is not None
                       for t in (target, target.translated(0, 0, p.approach_height))):
                    break
            if share < 1.0:
                self.emit("drop_centring_reduced", part=tag, share=share,
                          wanted_shift_mm=np.round(shift * 1000, 1).tolist())
        else:
            current = arm.state().tcp_pose.rpy()[2]
            yaw = min((chute, chute + np.pi), key=lambda a: abs(np.angle(np.exp(1j * (a - current)))))
            target = tool_down(drop.position, yaw)
        watch = self.seal_watch(vac, arm, tag, f"on the way to {p.station}")
        # over the entrance from above (the chute's side walls stand up to the drop height)
        yield from self.transit_to(arm, target.translated(0, 0, p.approach_height), watch=watch)
        yield from self.wait(arm.move_linear(target, p.near_speed, p.transit_accel), watch=watch)
        vac.set_vacuum(False)
        yield from self.wait_until(lambda: vac.state().vacuum_level < p.release_level,
                                   p.release_timeout, "vacuum release")
        self.write("in_flipper", tag)
        self.write("held", None)
        self.emit("part_state", part=tag, state="in_flipper", place=p.station)
        return Status.SUCCESS


# --- Place (stow / reject) -----------------------------------------------------------------------

class PlaceParams(MotionParams):
    station: str = param("destination_bin", doc="bin to place the part in")
    final_state: Literal["stowed", "rejected", "in_bin"] = param(
        "stowed", doc="part state after placing (in_bin: put back among the parts still to be cleaned)")
    drop_height: float = param(0.03, unit="m", ge=0, le=0.3,
                               doc="release this far above the pile / bin floor")
    approach_speed: float = param(0.25, unit="m/s", gt=0, le=0.5, doc="guarded descent speed")
    contact_force: float = param(8.0, unit="N", gt=0.5, le=80, doc="force that means 'on the pile'")
    release_timeout: float = param(0.8, unit="s", gt=0, le=5, doc="time for the vacuum to fall")
    release_level: float = param(5.0, unit="kPa", ge=0, le=80, doc="vacuum level for 'released'")
    spread: float = param(0.05, unit="m", ge=0, le=0.3,
                          doc="successive parts are placed on a small grid this far apart")
    wall_margin: float = param(0.01, unit="m", ge=0, le=0.1,
                               doc="the placed part's outline stays this far inside the bin walls")


def place_point(region: Region, grid: np.ndarray, held_offset, current_yaw: float,
                margin: float, half=INSOLE_HALF) -> tuple[float, float, float]:
    """Where the cup goes (x, y) and its yaw so that the held part -- its long axis along the
    tool's X since Pick, its centroid `held_offset` (tool frame) from the cup -- lands with its
    centroid on the bin centre + `grid` and its whole outline `margin` inside the walls.
    Why: a 250 mm insole held 30 mm off its centre and placed by its cup on a 50 mm grid in a
    280 mm bin came down on the wall, and the blow broke the seal (seed 2 of the robustness
    bench). The yaw: tool X radial from the robot base (the natural wrist orientation) when
    the part fits so, else the bin's diagonal or the turn by 90 deg that fits best; of the two
    equivalent yaws the one nearer the current wrist."""
    size = np.asarray(region.hi[:2], float) - np.asarray(region.lo[:2], float)
    centre = (np.asarray(region.lo[:2], float) + np.asarray(region.hi[:2], float)) / 2
    want = centre + np.asarray(grid, float)
    hx, hy = float(half[0]), float(half[1])

    def slack(yaw: float) -> float:
        c, s_ = abs(np.cos(yaw)), abs(np.sin(yaw))
        ext = np.array([c * hx + s_ * hy, s_ * hx + c * hy])
        return float(np.min(size / 2 - margin - ext))

    radial = float(np.arctan2(want[1], want[0]))
    diagonal = float(np.arctan2(size[1], size[0]))
    options = [radial, radial + np.pi / 2, diagonal, -diagonal]
    yaw = radial if slack(radial) >= 0 else max(options, key=slack)
    yaw = min((yaw, yaw + np.pi), key=lambda a: abs(np.angle(np.exp(1j * (a - current_yaw)))))
    c, s_ = np.cos(yaw), np.sin(yaw)
    ext = np.array([abs(c) * hx + abs(s_) * hy, abs(s_) * hx + abs(c) * hy])
    lo = np.asarray(region.lo[:2], float) + margin + ext
    hi = np.asarray(region.hi[:2], float) - margin - ext
    target = np.where(lo <= hi, np.clip(want, lo, hi), centre)  # too big: centre it
    off = np.zeros(2) if held_offset is None else np.asarray(held_offset, float)[:2]
    shift = np.array([c * off[0] + s_ * off[1], s_ * off[0] - c * off[1]])  # tool X, Y (tool_down)
    cup = target - shift
    return float(cup[0]), float(cup[1]), float(yaw)


@behavior("Place")
class Place(MovesMixin, ProcessBehaviour):
    """Place the held part in a bin (destination: stow; reject bin: reject): transit above the bin,
    descend under a force guard onto the pile or to the drop height, vacuum off, verify the release,
    retreat."""

    Params = PlaceParams
    ports = {"held": Port.inout(str, "tag of the part in the cup (cleared once placed)"),
             "held_offset": Port.input(list, "the part's centroid relative to the cup, tool frame "
                                             "(from Pick)", required=False)}
    devices = {"arm": Arm, "vacuum": Vacuum}

    def process(self):
        p = self.params
        arm, vac = self.device("arm"), self.device("vacuum")
        tag = self.read("held")
        region = station_region(self.context, p.station)
        count = self.context.service(f"place_count:{p.station}", lambda: itertools.count())
        k = next(count)
        grid = np.array([((k % 3) - 1) * p.spread, (((k // 3) % 3) - 1) * p.spread])
        held = self.read("held_offset")
        cx, cy, yaw = place_point(region, grid, held, arm.state().tcp_pose.rpy()[2], p.wall_margin)
        over = tool_down((cx, cy, region.hi[2] + 0.05), yaw)
        yield from self.transit_to(arm, over, watch=self.seal_watch(vac, arm, tag, f"on the way to {p.station}"))
        descent = max(0.0, over.position[2] - (region.lo[2] + p.drop_height))
        if descent > 0.005:
            yield from self.wait(arm.guarded_move((0, 0, -1), p.approach_speed, descent,
                                                  p.contact_force))
        vac.set_vacuum(False)
        yield from self.wait_until(lambda: vac.state().vacuum_level < p.release_level,
                                   p.release_timeout, "vacuum release")
        self.write("held", None)
        self.emit("part_state", part=tag, state=p.final_state, place=p.station)
        yield from self.guarded_lift(arm, np.array([0.0, 0.0, 1.0]))
        return Status.SUCCESS

"""Sort-and-pack behaviours (thesis chapter 6): EstimatePartPose (the depth camera's estimate before
the grasp), SelectPick (known pick stations instead), TactileReference, Grasp, TactileIdentify,
Refine, MoveToShadowBox, Insert, Release.

They use driver interfaces only (Arm, Gripper, TactileSensor, DepthCamera) and the `tactile` and
`perception.sortpack_pose` algorithms.

Frames (docs/sortpack.md). Tool (TCP) frame: +z out of the flange (down for a top grasp), the
fingers close along y; the gel is on the +y finger. Sensor frame: x_s = x_tool, y_s = z_tool,
z_s = -y_tool, origin on the gel at the TCP height, `width/2` from the TCP along +y_tool. Part
frame: origin at the centre of the part's base, z up; the pattern is on the part's -x face, which
faces the gel when the part is grasped with x_part = -y_tool (x_part, y_part, z_part) =
(-y_tool, -x_tool, -z_tool).

The thesis's Y_ref (offset of the part along the pad, the one unknown after a parallel grasp) is
the part's offset along x_tool here.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from py_trees.common import Status
from pydantic import Field

from cell.behavior import BehaviorParams, Port, behavior, param
from drivers.interfaces import Arm, DepthCamera, Gripper, TactileSensor
from drivers.types import ContactResult, Pose, TactileFrame

from .common import Failed, ProcessBehaviour, station_pose, station_region, tool_down
from .motion import MotionParams, MovesMixin

# part frame axes in the tool frame for the nominal grasp (columns x_p, y_p, z_p)
R_TOOL_PART = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_TOOL_SENSOR = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _yaw(pose: Pose) -> float:
    """Heading of a pose's x axis in the world XY plane (a station's roll/pitch are ignored)."""
    r = pose.rotation_matrix()
    return math.atan2(r[1, 0], r[0, 0])


def sensor_in_tool(width: float) -> Pose:
    m = np.eye(4)
    m[:3, :3] = R_TOOL_SENSOR
    m[:3, 3] = (0.0, width / 2.0, 0.0)
    return Pose.from_matrix(m)


@dataclass(frozen=True)
class GraspInfo:
    """What Grasp did: the TCP pose at the grasp, the part height and the finger opening."""

    tcp_pose: Pose
    part_height: float
    pad_below_top: float
    width: float


@dataclass(frozen=True)
class Identification:
    pattern_id: int
    label: str
    loss: float
    margin: float
    frame: TactileFrame
    mask: np.ndarray
    match: Any


class SortPackMotion(MotionParams):
    """The shared transit parameters (behaviors/motion.py) with this cell's defaults: a lower
    transit height and gentler moves than the decaking cell, for a part held by friction."""

    transit_z: float = param(0.30, unit="m", ge=0.05, le=1.5, doc="transit height (world z)")
    transit_speed: float = param(0.5, unit="m/s", gt=0, le=2.0, doc="linear TCP speed in transit")
    transit_accel: float = param(1.5, unit="m/s^2", gt=0, le=10.0, doc="linear acceleration")
    near_speed: float = param(0.05, unit="m/s", gt=0, le=0.5, doc="speed near the part or box")
    joint_speed: float = param(1.5, unit="rad/s", gt=0, le=6.0, doc="joint speed of transit moves")
    joint_accel: float = param(4.0, unit="rad/s^2", gt=0, le=30.0, doc="joint acceleration")
    collision_force: float = param(40.0, unit="N", gt=1.0, le=140.0,
                                   doc="force that stops the straight lift before a transit")


def grasp_pose(target: Pose, part_height: float, pad_below_top: float, dx: float = 0.0,
               dy: float = 0.0, dyaw: float = 0.0) -> Pose:
    """TCP pose of the top grasp of a part whose base centre is at `target` (its yaw = the part's
    x axis), offset by (dx, dy) m and dyaw rad (the thesis's perturbation). Part x = -y_tool
    (module doc), so the tool's yaw is the part's minus 90 degrees."""
    yaw = _yaw(target) - math.pi / 2 + dyaw
    x, y, z = target.position
    return tool_down((x + dx, y + dy, z + part_height - pad_below_top), yaw)


def insert_start_pose(box: Pose, y_ref: float, part_height: float, pad_below_top: float,
                      clearance: float, part_in_grasp: Pose | None = None) -> Pose:
    """TCP pose that puts the held part's base `clearance` above the hole centre of `box`, yaw
    aligned with the box, for a part offset by `y_ref` along x_tool in the hand (centred between
    the fingers, its base `part_height - pad_below_top` below the TCP).

    The hand holds the part's grasp frame (tactile.augment.grasp_frame: base below the pattern,
    x = the pattern face's inward normal); `part_in_grasp` is the part frame in it (from the label
    file; None: they coincide, a cube with its pattern on the -x face). The part frame, not the
    grasp frame, goes onto the hole frame: the stairs, grasped across its width over its tall
    step, goes in lengthwise."""
    t_tool_grasp = np.eye(4)
    t_tool_grasp[:3, :3] = R_TOOL_PART
    t_tool_grasp[:3, 3] = (y_ref, 0.0, part_height - pad_below_top)
    t_tool_part = t_tool_grasp if part_in_grasp is None else t_tool_grasp @ part_in_grasp.as_matrix()
    goal_part = Pose.from_xyz_rpy(*box.translated(dz=clearance).position, 0.0, 0.0, _yaw(box))
    return Pose.from_matrix(goal_part.as_matrix() @ np.linalg.inv(t_tool_part))


# --- SelectPick ---------------------------------------------------------------------------------

class SelectPickParams(BehaviorParams):
    stations: list[str] = Field(..., min_length=1,
                                description="stations of the parts' estimated grasp frames, in "
                                "picking order (base below the pattern, x = the pattern face's "
                                "inward normal)")


@behavior("SelectPick")
class SelectPick(ProcessBehaviour):
    """The next part to pick: the station `stations[index]` becomes the `target` of Grasp and
    `index` counts on, whatever then happens to that part (a part that cannot be packed is not
    tried forever). FAILS once every station has been used. For a cell without a camera (the
    parts put at known stations; trees/sort_pack.yaml uses EstimatePartPose): the stations are
    the parts' estimated poses, and Grasp's perturbation is the estimate's error."""

    Params = SelectPickParams
    ports = {"index": Port.inout(int, "parts selected so far (start 0)"),
             "target": Port.output(Pose, "the part's estimated grasp frame (world)"),
             "station": Port.output(str, "the station picked from")}
    devices = {}

    def process(self):
        st = self.params.stations
        i = int(self.read("index") or 0)
        if i >= len(st):
            raise Failed(f"all {len(st)} pick stations used")
        target = station_pose(self.context, st[i])
        self.write("index", i + 1)
        self.write("target", target)
        self.write("station", st[i])
        self.emit("pick_selected", station=st[i], index=i)
        yield
        return Status.SUCCESS


# --- EstimatePartPose ---------------------------------------------------------------------------

class EstimatePoseParams(SortPackMotion):
    area: str = param("pick_table", doc="station of the pick area: `position` = centre of its "
                      "floor at table level, `size` = its (x, y, z) extent (m)")
    labels: str = param("runs/sortpack/labels.json", doc="label file: the parts that may lie on "
                        "the area (their shapes) and their grasp frames")
    pattern_heading_deg: float = param(0.0, unit="deg", ge=-180, le=180,
                                       doc="feeding convention: a part whose footprint is "
                                       "symmetric lies with its pattern face's inward normal "
                                       "(grasp frame x) nearest this world heading; a round "
                                       "part (cylinder) at it")
    min_height_mm: float = param(4.0, unit="mm", gt=0.5, le=50, doc="above the table: a part")
    max_height_mm: float = param(80.0, unit="mm", gt=5, le=500,
                                 doc="above the table inside the area: something hides it")
    max_score: float = param(0.45, gt=0.0, le=2.0, doc="worst accepted template fit "
                             "(1 - IoU + mean height error / 10 mm)")
    clear_station: str = param("", doc="move the arm to this station first, out of the "
                               "camera's view (empty: capture where the arm is)")
    avoid_radius_mm: float = param(15.0, unit="mm", ge=0, le=200,
                                   doc="a part within this of an earlier target (tried before) "
                                   "is picked after the others")
    count: bool = param(True, doc="count this estimate as one part tried (`index` + 1)")
    follow: bool = param(False, doc="estimate the part of the previous `estimate` again (a "
                         "regrasp: the failed grasp may have moved it), not the next one")
    follow_radius_mm: float = param(30.0, unit="mm", gt=0, le=200,
                                    doc="with `follow`: how far the part may have moved")


def _catalogue(context: Any, path: str):
    from perception.sortpack_pose import catalogue_from_labels
    from tactile.augment import read_labels

    if not path or not Path(path).exists():
        raise Failed(f"label file {path!r} not found (it lists the parts and their grasp frames)")
    stamp = Path(path).stat().st_mtime_ns

    def make():
        try:
            return catalogue_from_labels(list(read_labels(path).values()))
        except ValueError as e:
            raise Failed(f"label file {path}: {e}") from None

    return context.service(f"sortpack.catalogue:{path}:{stamp}", make)


@behavior("EstimatePartPose")
class EstimatePartPose(MovesMixin, ProcessBehaviour):
    """The depth camera's estimate of the next part before the grasp (thesis sec 6.3.4): capture
    depth, segment the parts on the pick area by height above the table, fit each part's top-down
    height template (minimum-area rectangle of the footprint, the template's symmetry resolved by
    the feeding convention `pattern_heading_deg`; perception/sortpack_pose.py) and write the
    chosen part's grasp frame (part pose x the label file's grasp frame) as Grasp's `target`.
    Parts are taken in order of increasing world y; one near an earlier target goes last; with
    `follow` (the regrasp after a failed identification) the same part is estimated again where
    the failed grasp left it.
    FAILS with the typed reason when no part is seen (`empty` is then True), the area is hidden,
    or no blob matches a known part. The shape tells where to grasp, not which part it is: the
    tactile imprint still identifies it (and so its box)."""

    Params = EstimatePoseParams
    ports = {"index": Port.inout(int, "parts tried so far (start 0)"),
             "tried": Port.inout(list, "earlier targets' world (x, y)"),
             "target": Port.output(Pose, "the part's estimated grasp frame (world)"),
             "estimate": Port.inout(Any, "perception.sortpack_pose.PartEstimate of that part "
                                    "(read with `follow`)"),
             "empty": Port.output(bool, "True when no part is on the pick area")}
    devices = {"camera": DepthCamera, "arm": Arm}

    def process(self):
        from perception import sortpack_pose as spp

        p = self.params
        cat = _catalogue(self.context, p.labels)
        region = station_region(self.context, p.area)
        if p.clear_station:
            yield from self.transit_to(self.device("arm"), _station_tool(self.context, p.clear_station))
        frame = yield from self.wait(self.device("camera").capture())
        ep = spp.EstimateParams(min_height=p.min_height_mm / 1e3, max_height=p.max_height_mm / 1e3,
                                max_score=p.max_score)
        heading = math.radians(p.pattern_heading_deg)
        try:
            found, rejected = spp.estimate_parts(frame, region.lo, region.hi, list(cat.shapes),
                                                 cat.grasp_heading(), heading, ep)
        except spp.NoPartSeen as e:
            self.write("empty", True)
            self._count()
            raise Failed(str(e), error=e.kind) from None
        except spp.EstimateError as e:
            self._count()
            raise Failed(str(e), error=e.kind) from None
        self.write("empty", False)
        tried = [tuple(t) for t in (self.read("tried") or [])]
        r = p.avoid_radius_mm / 1e3

        def key(e):
            x, y = e.pose.position[:2]
            near = any(math.hypot(x - tx, y - ty) < r for tx, ty in tried)
            return (near, y)

        if p.follow:
            prev = self.read("estimate")
            if prev is None:
                raise Failed("follow: no earlier estimate on the blackboard")
            px, py = prev.pose.position[:2]

            def dist(e):
                return math.hypot(e.pose.position[0] - px, e.pose.position[1] - py)

            same = [e for e in found if e.part == prev.part and dist(e) < p.follow_radius_mm / 1e3]
            if not same:
                raise Failed(f"the {prev.part} estimated at ({px * 1e3:.1f}, {py * 1e3:.1f}) mm "
                             f"is no longer within {p.follow_radius_mm:.0f} mm of there",
                             error="part_moved")
            best = min(same, key=dist)
            self.emit("part_moved", part=best.part, moved_mm=round(dist(best) * 1e3, 3),
                      turned_deg=round(math.degrees(math.remainder(best.yaw - prev.yaw,
                                                                   2 * math.pi)), 3))
        else:
            best = min(found, key=key)
        target = Pose.from_matrix(best.pose.as_matrix() @ cat.grasp_frames[best.part])
        self.write("target", target)
        self.write("estimate", best)
        if not p.follow:
            self.write("tried", tried + [tuple(float(v) for v in best.pose.position[:2])])
        self._count()
        x, y, _ = best.pose.position
        self.emit("part_estimated", part=best.part, x_mm=round(x * 1e3, 3), y_mm=round(y * 1e3, 3),
                  yaw_deg=round(math.degrees(best.yaw), 3), yaw_observable=best.yaw_observable,
                  candidates=best.candidates, score=round(best.score, 4), iou=round(best.iou, 4),
                  seen=len(found), rejected=len(rejected),
                  target_x_mm=round(target.position[0] * 1e3, 3),
                  target_y_mm=round(target.position[1] * 1e3, 3),
                  target_yaw_deg=round(math.degrees(_yaw(target)), 3))
        return Status.SUCCESS

    def _count(self) -> None:
        if self.params.count:
            self.write("index", int(self.read("index") or 0) + 1)


def _station_tool(context: Any, name: str) -> Pose:
    """The tool pointing down at a station's position, with its yaw."""
    st = station_pose(context, name)
    return tool_down(st.position, st.rpy()[2])


# --- TactileReference ---------------------------------------------------------------------------

class ReferenceParams(BehaviorParams):
    frames: int = param(3, ge=1, le=20, doc="frames averaged into the no-contact reference")


@behavior("TactileReference")
class TactileReference(ProcessBehaviour):
    """Record the tactile sensor's no-contact frame (fingers open, nothing touching): the
    background every imprint is compared with, as the real pipeline does at start-up."""

    Params = ReferenceParams
    ports = {"reference": Port.output(np.ndarray, "no-contact RGB frame")}
    devices = {"tactile": TactileSensor}

    def process(self):
        acc = None
        for _ in range(self.params.frames):
            frame: TactileFrame = yield from self.wait(self.device("tactile").capture())
            img = frame.image.astype(np.float64)
            acc = img if acc is None else acc + img
        self.write("reference", np.clip(np.rint(acc / self.params.frames), 0, 255).astype(np.uint8))
        return Status.SUCCESS


# --- Grasp --------------------------------------------------------------------------------------

class GraspParams(SortPackMotion):
    station: str = param("pick_area", doc="station whose pose is the part's estimated base centre "
                         "(a camera estimate writes the `target` port instead)")
    part_height: float = param(0.0302, unit="m", gt=0.005, le=0.2, doc="height of the part")
    pad_below_top: float = param(0.004, unit="m", ge=0.0, le=0.03,
                                 doc="pad centre this far below the part's top")
    approach: float = param(0.05, unit="m", gt=0.005, le=0.2, doc="approach height above grasp")
    open_width: float = param(0.045, unit="m", gt=0.005, le=0.05, doc="opening before closing")
    grip_force: float = param(60.0, unit="N", ge=20, le=185, doc="grip force")
    grip_speed: float = param(0.05, unit="m/s", ge=0.02, le=0.15, doc="finger speed")
    perturb_xy_mm: float = param(0.0, unit="mm", ge=0.0, le=10.0,
                                 doc="random X, Y offset of the grasp (thesis 6.3.3: 2.5)")
    perturb_yaw_deg: float = param(0.0, unit="deg", ge=0.0, le=15.0,
                                   doc="random yaw offset of the grasp (thesis 6.3.3: 3)")
    min_width: float = param(0.005, unit="m", ge=0.0, le=0.05,
                             doc="closed narrower than this: nothing was grasped")
    lift: bool = param(False, doc="lift after closing (default: stay, so the imprint is read at "
                       "the grasp, as the thesis does; MoveToShadowBox lifts)")


@behavior("Grasp")
class Grasp(MovesMixin, ProcessBehaviour):
    """Top grasp of a part with the parallel gripper at its estimated pose, optionally perturbed
    by a random X, Y, yaw offset as in the thesis's experiment; checks the gripper detected the
    part, lifts it."""

    Params = GraspParams
    ports = {"target": Port.input(Pose, "estimated part base pose (world)", required=False),
             "grasp": Port.output(GraspInfo, "TCP pose, part height and opening at the grasp")}
    devices = {"arm": Arm, "gripper": Gripper}

    def process(self):
        p = self.params
        arm, grip = self.device("arm"), self.device("gripper")
        target: Pose | None = self.read("target")
        if target is None:
            target = station_pose(self.context, p.station)
        rng = self.context.rng
        dx, dy = rng.uniform(-1, 1, 2) * p.perturb_xy_mm * 1e-3
        dyaw = math.radians(rng.uniform(-1, 1) * p.perturb_yaw_deg)
        grasp = grasp_pose(target, p.part_height, p.pad_below_top, dx, dy, dyaw)
        self.emit("grasp_perturbation", dx_mm=dx * 1e3, dy_mm=dy * 1e3, dyaw_deg=math.degrees(dyaw))
        yield from self.wait(grip.move_to(p.open_width, p.grip_speed, p.grip_force))
        yield from self.transit_to(arm, grasp, approach=p.approach)
        yield from self.wait(arm.move_linear(grasp, p.near_speed, p.transit_accel))
        state = yield from self.wait(grip.move_to(0.0, p.grip_speed, p.grip_force))
        if not state.object_detected or state.width < p.min_width:
            yield from self.wait(grip.move_to(p.open_width, p.grip_speed, p.grip_force))
            raise Failed(f"no part between the fingers (closed to {state.width * 1e3:.1f} mm)")
        self.write("grasp", GraspInfo(arm.state().tcp_pose, p.part_height, p.pad_below_top,
                                      state.width))
        if p.lift:
            st = arm.state()
            yield from self.wait(arm.move_linear(st.tcp_pose.translated(dz=p.approach),
                                                 p.near_speed, p.transit_accel))
            if not grip.state().object_detected:
                raise Failed("part slipped out of the fingers while lifting")
        return Status.SUCCESS


# --- TactileIdentify ----------------------------------------------------------------------------

class IdentifyParams(BehaviorParams):
    library: str = param("", doc="pattern library file (library.json); empty: generate one with "
                         "`library_size` and `library_seed`")
    library_size: int = param(1095, ge=1, le=20000, doc="size of a generated library")
    library_seed: int = param(0, doc="seed of a generated library")
    labels: str = param("", doc="label file (pattern id -> part, placement); empty: parts are "
                        "named pattern-<id> and carry the pattern on their -x face")
    max_loss: float = param(0.35, gt=0.0, le=1.0, doc="IoU loss above which nothing is accepted")
    min_margin: float = param(0.02, ge=0.0, le=1.0,
                              doc="required gap to the second-best pattern's loss")


def _library(context: Any, p: IdentifyParams):
    from tactile.identify import Identifier
    from tactile.patterns import PatternLibrary, PatternParams, generate

    def make():
        if p.library:
            if not Path(p.library).exists():
                raise Failed(f"pattern library {p.library!r} not found")
            try:
                lib = PatternLibrary.load(p.library)
            except ValueError as e:
                raise Failed(str(e)) from None
        else:
            lib = generate(PatternParams(size=p.library_size), p.library_seed)
        return lib, Identifier(lib)

    return context.service(f"tactile.library:{p.library}:{p.library_size}:{p.library_seed}", make)


def _labels(path: str) -> dict[int, dict]:
    from tactile.augment import read_labels

    if not path:
        return {}
    try:
        return read_labels(path)
    except ValueError as e:
        raise Failed(str(e)) from None


@behavior("TactileIdentify")
class TactileIdentify(ProcessBehaviour):
    """Capture the tactile imprint of the grasped part, segment the pattern (threshold +
    morphology against the reference frame) and identify it against the whole library by the IoU
    loss of eq 6.1. FAILS when no imprint is seen or the best match is not convincing."""

    Params = IdentifyParams
    ports = {"reference": Port.input(np.ndarray, "no-contact frame (TactileReference)"),
             "identification": Port.output(Identification, "pattern, label, frame, mask, match"),
             "label": Port.output(str, "the part's label (from the label file)")}
    devices = {"tactile": TactileSensor}

    def process(self):
        from tactile.identify import imprint_mask

        p = self.params
        ref = self.read("reference")
        if ref is None:
            raise Failed("no tactile reference frame (run TactileReference with the fingers open)")
        lib, ident = _library(self.context, p)
        frame: TactileFrame = yield from self.wait(self.device("tactile").capture())
        if frame.image.shape != ref.shape:
            raise Failed(f"tactile frame {frame.image.shape} differs from the reference {ref.shape}")
        mask = imprint_mask(frame.image, ref)
        if not mask.any():
            raise Failed("no pattern imprint on the tactile sensor (part not touching the gel, or "
                         "its pattern is not on the grasped face)")
        match = ident.identify(mask)
        labels = _labels(p.labels)
        label = labels.get(match.pattern_id, {}).get("part", f"pattern-{match.pattern_id}")
        self.emit("identified", pattern_id=match.pattern_id, label=label,
                  loss=round(match.loss, 4), margin=round(match.margin, 4))
        if match.loss > p.max_loss or match.margin < p.min_margin:
            raise Failed(f"imprint not identified: best pattern {match.pattern_id} loss "
                         f"{match.loss:.3f}, margin {match.margin:.3f}")
        if labels and match.pattern_id not in labels:
            raise Failed(f"pattern {match.pattern_id} is in the library but not in the label file")
        self.write("identification", Identification(match.pattern_id, label, match.loss,
                                                    match.margin, frame, mask, match))
        self.write("label", label)
        return Status.SUCCESS


# --- Refine -------------------------------------------------------------------------------------

class RefineParams(IdentifyParams):
    max_correction_mm: float = param(6.0, unit="mm", gt=0, le=20,
                                     doc="a larger Y_ref is implausible: FAIL")
    max_rmse_mm: float = param(0.15, unit="mm", gt=0, le=2, doc="worst accepted ICP residual")


@behavior("Refine")
class Refine(ProcessBehaviour):
    """Register the identified pattern's point cloud onto the imprint (Open3D ICP, initialised at
    the mask's bounding-box centre) and write the part's pose in the hand and Y_ref."""

    Params = RefineParams
    ports = {"identification": Port.input(Identification, "from TactileIdentify"),
             "grasp": Port.input(GraspInfo, "from Grasp"),
             "in_hand": Port.output(Any, "tactile.refine.InHandEstimate (tool frame)"),
             "y_ref": Port.output(float, "correction along the pad (m)"),
             "part_in_grasp": Port.output(Pose, "part frame in the grasp frame (label file)")}
    devices = {}

    def process(self):
        from tactile.augment import Placement, placement
        from tactile.refine import part_in_gripper, refine

        p = self.params
        idn: Identification | None = self.read("identification")
        grasp: GraspInfo | None = self.read("grasp")
        if idn is None or grasp is None:
            raise Failed("Refine needs an identification and a grasp on the blackboard")
        lib, _ = _library(self.context, p)
        reg = refine(idn.mask, idn.frame.height_map, idn.match, lib, idn.frame.mm_per_pixel)
        if reg.rmse_mm > p.max_rmse_mm:
            raise Failed(f"registration residual {reg.rmse_mm:.3f} mm > {p.max_rmse_mm} mm")
        labels = _labels(p.labels)
        entry = labels.get(idn.pattern_id)
        if entry and "placement" in entry:
            pl = Placement.from_dict(entry["placement"])
        else:  # default: a cube of the given height, pattern on its -x face
            import trimesh

            box = trimesh.creation.box((grasp.part_height,) * 3)
            box.apply_translation((0, 0, grasp.part_height / 2))
            pl = placement(box, "-x", lib.params.size_mm)
        # the hand holds the grasp frame (label file; absent: the part frame, a -x face pattern):
        # Y_ref is that frame's offset along the pad
        t_part_grasp = np.eye(4)
        if entry and entry.get("grasp_frame") is not None:
            t_part_grasp = np.asarray(entry["grasp_frame"], dtype=float)
            if t_part_grasp.shape != (4, 4):
                raise Failed(f"label of pattern {idn.pattern_id}: grasp_frame is not a 4x4 matrix")
            pl = pl.in_frame(t_part_grasp)
        # registration gives sensor <- pattern; the grasp frame's axes in the sensor frame are
        # fixed by the grasp convention (module doc)
        est = part_in_gripper(reg, pl, _sensor_for_part(grasp.width))
        if abs(est.y_ref) * 1e3 > p.max_correction_mm:
            raise Failed(f"Y_ref {est.y_ref * 1e3:.2f} mm exceeds {p.max_correction_mm} mm")
        yield
        self.write("in_hand", est)
        self.write("y_ref", est.y_ref)
        self.write("part_in_grasp", Pose.from_matrix(np.linalg.inv(t_part_grasp)))
        self.emit("refined", y_ref_mm=round(est.y_ref * 1e3, 4), rmse_mm=round(reg.rmse_mm, 4),
                  roll_deg=round(math.degrees(est.roll_measured), 3))
        return Status.SUCCESS


def _sensor_for_part(width: float) -> Pose:
    """Sensor pose in the frame G used by tactile.refine.part_in_gripper, where the part's Y_ref
    comes out along y_G: we take G = the tool frame turned so that y_G = x_tool (the pad's
    horizontal axis) and x_G = -y_tool (the closing axis, towards the gel side), z_G = z_tool."""
    g_from_tool = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    m = sensor_in_tool(width).as_matrix()
    out = np.eye(4)
    out[:3, :3] = g_from_tool @ m[:3, :3]
    out[:3, 3] = g_from_tool @ m[:3, 3]
    return Pose.from_matrix(out)


# --- MoveToShadowBox ----------------------------------------------------------------------------

class BoxParams(SortPackMotion):
    boxes: dict[str, str] = Field(default_factory=dict,
                                  description="part label -> station of its shadow box (hole "
                                  "centre at the box's top surface); others use `default_box`")
    default_box: str = param("shadow_box", doc="station used for labels not in `boxes`")
    clearance: float = param(0.005, unit="m", ge=0.0, le=0.05,
                             doc="part bottom this far above the box top before inserting")
    use_refinement: bool = param(True, doc="apply Y_ref (False: assume the part is centred)")
    approach: float = param(0.03, unit="m", ge=0.0, le=0.2,
                            doc="last straight descent over the box, at near_speed")


@behavior("MoveToShadowBox")
class MoveToShadowBox(MovesMixin, ProcessBehaviour):
    """Bring the held part over its shadow box's hole, yaw aligned with the hole, compensating the
    in-hand offset Y_ref measured by the tactile refinement."""

    Params = BoxParams
    ports = {"label": Port.input(str, "part label"),
             "grasp": Port.input(GraspInfo, "from Grasp"),
             "y_ref": Port.input(float, "from Refine", required=False),
             "part_in_grasp": Port.input(Pose, "from Refine (the label's grasp frame)",
                                         required=False),
             "insert_start": Port.output(Pose, "TCP pose where the insertion starts")}
    devices = {"arm": Arm, "gripper": Gripper}

    def process(self):
        p = self.params
        label = self.read("label") or ""
        grasp: GraspInfo | None = self.read("grasp")
        if grasp is None:
            raise Failed("no grasp on the blackboard")
        box = station_pose(self.context, p.boxes.get(label, p.default_box))
        grip = self.device("gripper")
        y_ref = float(self.read("y_ref") or 0.0) if p.use_refinement else 0.0
        tcp = insert_start_pose(box, y_ref, grasp.part_height, grasp.pad_below_top, p.clearance,
                                self.read("part_in_grasp"))
        arm = self.device("arm")
        # transit to above the box, then the last few centimetres slowly, straight down
        yield from self.transit_to(arm, tcp, approach=p.approach)
        yield from self.wait(arm.move_linear(tcp, p.near_speed, p.transit_accel))
        if not grip.state().object_detected:
            raise Failed(f"{label or 'part'} lost from the fingers on the way to the box")
        self.write("insert_start", tcp)
        return Status.SUCCESS


# --- Insert -------------------------------------------------------------------------------------

class InsertParams(BehaviorParams):
    depth: float = param(0.015, unit="m", gt=0.001, le=0.1, doc="insertion depth below the top")
    clearance: float = param(0.005, unit="m", ge=0.0, le=0.05, doc="start height above the top")
    speed: float = param(0.01, unit="m/s", gt=0.0005, le=0.05, doc="guarded descent speed")
    jam_force: float = param(10.0, unit="N", gt=0.5, le=80, doc="contact force that stops it")
    tolerance: float = param(0.002, unit="m", gt=0, le=0.01,
                             doc="stopping this much short of the depth is a jam")
    search_radius: float = param(0.0008, unit="m", ge=0.0, le=0.005,
                                 doc="radius of the search motion of the retry")
    search_points: int = param(8, ge=0, le=64, doc="points of the search motion (0: no retry)")
    retries: int = param(1, ge=0, le=3, doc="retries with a search motion after a jam")


@behavior("Insert")
class Insert(ProcessBehaviour):
    """Compliant insertion: force-guarded descent from `insert_start`; stopping short of the depth
    (a jam on the rim) lifts, and retries once with a search motion (points on a circle of
    `search_radius` around the start, each a guarded descent) before FAILING."""

    Params = InsertParams
    ports = {"insert_start": Port.input(Pose, "from MoveToShadowBox"),
             "inserted": Port.output(bool, "True once the part is in the hole")}
    devices = {"arm": Arm, "gripper": Gripper}

    def _descend(self, arm: Arm):
        p = self.params
        travel = p.clearance + p.depth
        res: ContactResult = yield from self.wait(
            arm.guarded_move((0.0, 0.0, -1.0), p.speed, travel, p.jam_force))
        return res.travelled >= travel - p.tolerance, res

    def process(self):
        p = self.params
        arm = self.device("arm")
        start: Pose | None = self.read("insert_start")
        if start is None:
            raise Failed("no insert_start pose on the blackboard")
        grip = self.device("gripper")
        if not grip.state().object_detected:
            raise Failed("no part in the fingers at the start of the insertion")
        ok, res = yield from self._descend(arm)
        tries = 0
        offsets = [(p.search_radius * math.cos(2 * math.pi * k / max(p.search_points, 1)),
                    p.search_radius * math.sin(2 * math.pi * k / max(p.search_points, 1)))
                   for k in range(p.search_points)]
        while not ok and tries < p.retries and offsets:
            tries += 1
            self.emit("jam", travelled_mm=round(res.travelled * 1e3, 2),
                      force_n=round(res.wrench.force_norm(), 2), retry=tries)
            for dx, dy in offsets:
                yield from self.wait(arm.move_linear(start, 0.02, 0.5))
                yield from self.wait(arm.move_linear(start.translated(dx, dy), 0.01, 0.5))
                ok, res = yield from self._descend(arm)
                if ok:
                    break
        if ok and not grip.state().object_detected:
            raise Failed("the part left the fingers during the insertion")
        if not ok:
            yield from self.wait(arm.move_linear(start, 0.02, 0.5))
            raise Failed(f"jammed: stopped {res.travelled * 1e3:.1f} mm into a "
                         f"{(p.clearance + p.depth) * 1e3:.1f} mm descent "
                         f"({res.wrench.force_norm():.1f} N)")
        self.write("inserted", True)
        self.emit("inserted", travelled_mm=round(res.travelled * 1e3, 2), retries=tries)
        return Status.SUCCESS


# --- Release ------------------------------------------------------------------------------------

class ReleaseParams(BehaviorParams):
    open_width: float = param(0.045, unit="m", gt=0.005, le=0.05, doc="opening to release")
    retreat: float = param(0.05, unit="m", ge=0.0, le=0.3, doc="lift after releasing")
    speed: float = param(0.05, unit="m/s", gt=0, le=0.5, doc="retreat speed")
    announce: bool = param(False, doc="journal `part_packed` (the release after an insertion)")


@behavior("Release")
class Release(ProcessBehaviour):
    """Open the gripper and retreat upwards."""

    Params = ReleaseParams
    ports = {"label": Port.input(str, "part label", required=False)}
    devices = {"arm": Arm, "gripper": Gripper}

    def process(self):
        p = self.params
        arm, grip = self.device("arm"), self.device("gripper")
        yield from self.wait(grip.move_to(p.open_width, 0.05, 20.0))
        st = arm.state()
        if p.retreat:
            yield from self.wait(arm.move_linear(st.tcp_pose.translated(dz=p.retreat), p.speed, 1.0))
        if p.announce:
            # not a `part_state`: the cell's part accounting knows the decaking states only
            self.emit("part_packed", part=self.read("label") or "part")
        return Status.SUCCESS

"""Scene content of the simulated cell: table, bins, brush rack, flipper, shadow boxes and parts.

`build_scene(world, cfg)` is called by `sim_drivers.world.SimWorld` with the cell config's
`world.scene` dict. It needs only `world.client`, `world.rng` (or `world.child_rng`) and
`world.add_controller`. The returned `Scene` holds:

- `parts`: every spawned part (`ScenePart`: id, body id, PartModel, PowderLayer, ground-truth pose),
- `stations`: `StationInfo` per station (regions such as the brush area, poses such as the
  flipper's drop point); `stations_config()` gives them in the cell `stations:` format for trees,
- `locate(part)`: which station/bin a part is in (ground truth for tests and accounting).

The powder removal controller runs every `powder.update_every` physics sub-steps: for each part
touching the brush bed it turns the physics contact force into per-cell Winkler pressures and
applies Preston's law (sim_drivers/powder.py), then updates the part's pybullet mass.

Cell config (`world: scene:`), all keys optional, unknown keys are errors:

    scene:
      layout: decaking          # decaking | sortpack
      parts: {insole: 10}       # name -> count (decaking pile in the origin bin)
      stations: {brush: {position: [0.0, 0.45, 0.0], rpy_deg: [0, 0, 0]}, ...}
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal, Sequence

import numpy as np
import pybullet as p
from pydantic import BaseModel, ConfigDict, Field, field_validator

from drivers.types import Pose
from sim_drivers import powder as pw
from sim_drivers import stations as st
from sim_drivers.rest import RestCfg, RestDetector


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class StationPose(_Strict):
    position: tuple[float, float, float]
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def pose(self) -> Pose:
        return Pose.from_xyz_rpy(*self.position, *np.radians(self.rpy_deg))


class BinCfg(StationPose):
    inner_mm: tuple[float, float] = (420.0, 320.0)
    wall_height_mm: float = Field(100.0, gt=0)


class BrushCfg(StationPose):
    area_mm: tuple[float, float] = (340.0, 220.0)
    base_height_mm: float = Field(30.0, gt=0)   # tips 60 mm above the table
    bristle_length_mm: float = Field(30.0, gt=0)
    contact_stiffness: float = Field(3000.0, gt=0)
    contact_damping: float = Field(120.0, ge=0)
    friction: float = Field(0.8, ge=0)   # bullet multiplies: 0.8 x part 0.5 = 0.4


class FlipperCfg(StationPose):
    upper_angle_deg: float = Field(st.FlipperParams.upper_angle_deg, gt=10, lt=80)
    lip_height_mm: float = Field(st.FlipperParams.lip_height * 1e3, gt=50)
    mouth_gap_mm: float = Field(st.FlipperParams.mouth_gap * 1e3, gt=10)
    wall_height_mm: float = Field(st.FlipperParams.wall_height * 1e3, gt=10)
    lower_angle_deg: float = Field(st.FlipperParams.lower_angle_deg, ge=0, lt=60)
    tray_length_mm: float = Field(st.FlipperParams.tray_length * 1e3, gt=150, le=800)
    friction: float = Field(st.FlipperParams.friction, ge=0)
    tray_friction: float = Field(st.FlipperParams.tray_friction, ge=0)

    def params(self) -> st.FlipperParams:
        return st.FlipperParams(upper_angle_deg=self.upper_angle_deg, lip_height=self.lip_height_mm / 1e3,
                                mouth_gap=self.mouth_gap_mm / 1e3, wall_height=self.wall_height_mm / 1e3,
                                lower_angle_deg=self.lower_angle_deg, friction=self.friction,
                                tray_length=self.tray_length_mm / 1e3, tray_friction=self.tray_friction)


class ShadowBoxCfg(StationPose):
    model: Literal["shadow_box_cube", "shadow_box_cube_tight", "shadow_box_cylinder", "shadow_box_stairs"]


class StationsCfg(_Strict):
    """Default layout (world frame, robot base at the origin): everything within ~0.55 m of the
    base for the VS060-like arm; the camera above sees the origin bin, the brush and the flipper's
    pick-up tray. Set a station to null to leave it out."""

    table: StationPose | None = StationPose(position=(0.10, 0.0, 0.0))
    origin_bin: BinCfg | None = BinCfg(position=(0.42, -0.22, 0.0))
    brush: BrushCfg | None = BrushCfg(position=(0.45, 0.12, 0.0))
    # flipper: drop point (0.21, 0.35, 0.52) is within the VS060's reach with the tool down (IK
    # checked up to 0.55 m); its back wall clears the destination bin by 1 cm
    flipper: FlipperCfg | None = FlipperCfg(position=(0.0, 0.35, 0.0), rpy_deg=(0.0, 0.0, 180.0))
    destination_bin: BinCfg | None = BinCfg(position=(-0.30, 0.38, 0.0), inner_mm=(300.0, 300.0))
    reject_bin: BinCfg | None = BinCfg(position=(-0.05, -0.45, 0.0), inner_mm=(260.0, 220.0),
                                       wall_height_mm=80.0)
    shadow_boxes: dict[str, ShadowBoxCfg] = {}


class PowderCfg(_Strict):
    enabled: bool = True
    preston_k: float = Field(pw.PRESTON_K, gt=0)   # kg/J, see docs/scene.md
    update_every: int = Field(4, ge=1, le=100)     # physics sub-steps per powder update
    # which cells the bristles touch: "bed" = the Winkler bed's equilibrium under the measured
    # normal force (the bristles conform to a curved part, as in the calibration); "penetration" =
    # only cells below the tip plane in the physics pose (+ contact_margin_mm): the rigid contact
    # sinks < 1 mm, so a curved insole touches a few cells and they run dry
    contact_model: Literal["bed", "penetration"] = "bed"
    bed_stiffness_pa_m: float = Field(pw.BED_STIFFNESS_PA_M, gt=0)
    contact_margin_mm: float = Field(1.0, ge=0)


class SpawnCfg(_Strict):
    """Where the pile is dropped: above the origin bin (or a named station's area)."""

    into: str = "origin_bin"
    drop_height_mm: float = Field(80.0, gt=0)
    layer_gap_mm: float = Field(25.0, gt=0)
    settle_s: float = Field(2.0, gt=0, le=20)
    max_tilt_deg: float = Field(12.0, ge=0, le=90)


# The sort-and-pack layout's collision margin (mm). At exactly 0 pybullet's ray tests miss a
# convex piece; 0.01 mm keeps the geometry exact to 0.01 mm (box pieces are box primitives, whose
# margin is inside the box) and the contacts working (docs/scene.md, "Collision margin")
SORTPACK_MARGIN_MM = 0.01


class PatternedPartCfg(_Strict):
    """One part of the sort-and-pack job with a library pattern cut into a side face
    (tactile.augment: 1 mm deep, grid top 1 mm below the top edge), placed on the table so that
    its grasp frame (tactile.augment.grasp_frame: base below the pattern, x = the face's inward
    normal) is at the cell station `at`, the estimate the tree grasps at."""

    part: str = Field(..., min_length=1, description="workpieces model (cube, cylinder, stairs)")
    pattern: int = Field(..., ge=0, description="pattern id in the library")
    face: Literal["+x", "-x", "+y", "-y"] = "-x"
    offset_mm: float = Field(0.0, ge=-100, le=100,
                             description="pattern centre this far from the face centre along the "
                             "face (pattern x)")
    at: str = Field(..., min_length=1, description="cell station of the grasp frame")
    jitter_mm: float = Field(0.0, ge=0, le=20, description="seeded X, Y offset from the station")
    jitter_deg: float = Field(0.0, ge=0, le=180, description="seeded yaw offset from the station "
                              "(about the grasp frame's origin)")


class PatternsCfg(_Strict):
    """The patterned parts and the label file the tree's TactileIdentify/Refine read."""

    library: str = ""                      # library.json; empty: generate size/seed (as the tree)
    library_size: int = Field(1095, ge=1, le=20000)
    library_seed: int = 0
    labels_file: str = "runs/sortpack/labels.json"   # written at build time (atomically)
    parts: list[PatternedPartCfg] = Field(..., min_length=1)


class SceneConfig(_Strict):
    layout: Literal["decaking", "sortpack", "empty"] = "decaking"
    parts: dict[str, int] = {"insole": 10}
    stations: StationsCfg = StationsCfg()
    powder: PowderCfg = PowderCfg()
    spawn: SpawnCfg = SpawnCfg()
    caked: bool = True                     # parts come out of the powder bed caked
    # parts that stayed put for a second go to sleep (sim_drivers/rest.py: bullet's own test
    # never fires for stacked insoles); not used by the sort-and-pack layout (its parts stay awake)
    rest: RestCfg = RestCfg()
    # sort and pack: parts with tactile patterns at cell stations (instead of `parts`)
    patterned: PatternsCfg | None = None
    # pybullet's collision margin of the parts' and shadow boxes' convex pieces (mm). Its default
    # (~1 mm for a mesh hull) grows every piece outwards: a 30.2 mm cube collides as 32.2 mm and
    # the 31.6 mm shadow-box hole as 29.6 mm. A number sets it (0 = the exact geometry),
    # "pybullet" keeps pybullet's default, null = the layout's default: 0 for sortpack (the
    # chapter-6 clearances are 0.25-1.15 mm a side), pybullet's for decaking (measured: 3 insoles
    # at 0 gave 0/3 stowed, every pick refused for "no flat patch", against 3/3 with the default;
    # docs/scene.md)
    collision_margin_mm: float | Literal["pybullet"] | None = None

    @field_validator("collision_margin_mm")
    @classmethod
    def _margin_range(cls, v: Any) -> Any:
        if isinstance(v, (int, float)) and not 0.0 <= float(v) <= 5.0:
            raise ValueError(f"collision margin {v} mm outside [0, 5] mm")
        return v

    def margin_m(self) -> float | None:
        """The collision margin for part_body (m; None: pybullet's default)."""
        mm = self.collision_margin_mm
        if mm is None:
            mm = SORTPACK_MARGIN_MM if self.layout == "sortpack" else "pybullet"
        if mm == "pybullet":
            return None
        return float(mm) / 1e3


# --- parts ----------------------------------------------------------------------------------------

POWDER_RGBA = (0.93, 0.93, 0.9, 1.0)      # PA12 powder: white
PART_RGBA = (0.3, 0.3, 0.32, 1.0)         # printed PA12: dark grey


def part_body(client: int, model: Any, pose: Pose, mass: float | None = None,
              rgba=PART_RGBA, friction: float = 0.5, margin: float | None = None,
              visual: Any = None, sleeping: bool = True, com_frame: bool = False) -> int:
    """A pybullet body for a PartModel: compound of its convex pieces, visual mesh, COM/inertia.

    `margin` (m) is the collision margin of the convex pieces: pybullet gives a mesh hull a
    default margin (~1 mm here) that grows it outwards. None (default) keeps pybullet's hulls and
    margin (the decaking layout); a number asks for the exact geometry (the scene passes
    `SceneConfig.margin_m()`): box pieces become box primitives, the other hulls get this margin,
    and the body's link frame is its centre of mass (shapes placed relative to it), which is how
    the gripper's pads read their squeeze on a held part (with the COM as an inertial offset of a
    link frame at the base, pybullet's pad forces on a held cube read ~1 N under a 60 N grip and
    the grasp never completed). `visual`: a trimesh (part frame, metres) shown instead of the
    model's mesh, e.g. the mesh with a tactile pattern cut into it. `sleeping`: let the body sleep
    once settled (a settled decaking pile costs ~100x less asleep); the sort-and-pack layout
    keeps its parts awake. `com_frame`: a fixed body (mass 0) keeps the part's centre of mass as
    its base frame, as a free one has it (a frozen part, `Scene.freeze`)."""
    if len(model.collision_paths) > 16:
        # createCollisionShapeArray silently keeps only the first 16 children
        raise ValueError(f"{model.name}: {len(model.collision_paths)} collision pieces, pybullet "
                         "keeps at most 16 per compound shape")
    m = model.mass_kg if mass is None else mass
    exact = margin is not None
    # exact: the link frame at the COM (shapes offset by -com); else the part frame, COM inertial
    off = -np.asarray(model.com, dtype=float) if exact and m > 0 else np.zeros(3)
    if not exact:
        col = p.createCollisionShapeArray([p.GEOM_MESH] * len(model.collision_paths),
                                          fileNames=[str(f) for f in model.collision_paths],
                                          physicsClientId=client)
    else:
        col, all_boxes = _exact_compound(client, model.collision_paths, off)
        if all_boxes:
            margin = None      # box primitives are exact with their own (inner) margin
    vis_kw = dict(rgbaColor=rgba, visualFramePosition=off.tolist(), physicsClientId=client)
    if visual is None:
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(model.mesh_path), **vis_kw)
    else:
        vis = p.createVisualShape(p.GEOM_MESH, vertices=np.asarray(visual.vertices).tolist(),
                                  indices=np.asarray(visual.faces).ravel().tolist(), **vis_kw)
    if exact and m > 0:
        body = p.createMultiBody(m, col, vis, basePosition=pose.transform_point(model.com),
                                 baseOrientation=pose.quaternion, physicsClientId=client)
    else:
        body = p.createMultiBody(m, col, vis, basePosition=pose.position, baseOrientation=pose.quaternion,
                                 baseInertialFramePosition=model.com if m > 0 or com_frame else (0, 0, 0),
                                 physicsClientId=client)
    if m > 0 and not sleeping:
        p.changeDynamics(body, -1, lateralFriction=friction, spinningFriction=0.001,
                         rollingFriction=0.0005, localInertiaDiagonal=[
                             v * m / model.mass_kg for v in model.inertia_diag],
                         physicsClientId=client)
    elif m > 0:
        # sleeping on (pybullet's default is off): a settled pile of 10 insoles costs ~4 s of wall
        # time per simulated second awake and ~0.04 s asleep; a low threshold so a part sliding
        # slowly down a chute never freezes. Contacts and constraints wake a body.
        p.changeDynamics(body, -1, lateralFriction=friction, spinningFriction=0.001,
                         rollingFriction=0.0005, localInertiaDiagonal=[
                             v * m / model.mass_kg for v in model.inertia_diag],
                         activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING, sleepThreshold=0.005,
                         physicsClientId=client)
    else:
        p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=client)
    if margin is not None:
        p.changeDynamics(body, -1, collisionMargin=float(margin), physicsClientId=client)
    return body


def _box_piece(path: Any) -> tuple[list[float], list[float]] | None:
    """(half extents, centre) when an OBJ piece is an axis-aligned box (8 corners), else None."""
    v = []
    with open(path) as fh:
        for line in fh:
            if line.startswith("v "):
                v.append([float(t) for t in line.split()[1:4]])
    v = np.unique(np.round(np.asarray(v), 9), axis=0)
    if len(v) != 8 or any(len(np.unique(v[:, k])) != 2 for k in range(3)):
        return None
    lo, hi = v.min(0), v.max(0)
    return ((hi - lo) / 2).tolist(), ((hi + lo) / 2).tolist()


def _exact_compound(client: int, paths: list, offset: np.ndarray) -> tuple[int, bool]:
    """The compound collision shape with exact geometry: a piece that is an axis-aligned box is
    pybullet's box primitive (its margin lies inside the box: exact, and box-box contacts give
    full contact manifolds, so the gripper's pads seat on a cube as on the exact solid); other
    pieces stay convex hulls, whose margin part_body sets. Returns (shape, all pieces boxes)."""
    boxes = [_box_piece(f) for f in paths]
    if len(paths) == 1 and boxes[0] is not None:
        return p.createCollisionShape(p.GEOM_BOX, halfExtents=boxes[0][0],
                                      collisionFramePosition=(np.asarray(boxes[0][1]) + offset).tolist(),
                                      physicsClientId=client), True
    types, halves, frames, files = [], [], [], []
    for f in paths:
        box = _box_piece(f)
        if box is None:
            types.append(p.GEOM_MESH)
            halves.append([0.0, 0.0, 0.0])
            frames.append(offset.tolist())
            files.append(str(f))
        else:
            types.append(p.GEOM_BOX)
            halves.append(box[0])
            frames.append((np.asarray(box[1]) + offset).tolist())
            files.append("")
    return p.createCollisionShapeArray(types, halfExtents=halves, fileNames=files,
                                       collisionFramePositions=frames,
                                       physicsClientId=client), all(b is not None for b in boxes)


def _overlap(lo, hi, lo2, hi2, margin: float = 0.0) -> bool:
    """Do two bounding boxes (lo, hi) overlap, the first grown by margin (m)?"""
    return all(a - margin <= d and c <= b + margin for a, b, c, d in zip(lo, hi, lo2, hi2))


@dataclass
class ScenePart:
    id: str
    body: int
    model: Any
    powder: pw.PowderLayer | None
    _client: int = 0
    history: list = field(default_factory=list)   # (time, station) when the location changes
    frozen: bool = False       # a fixed body now (came to rest in a `rest.freeze_in` station)

    def pose(self) -> Pose:
        """Ground-truth pose of the part frame in the world (simulator only)."""
        pos, q = p.getBasePositionAndOrientation(self.body, physicsClientId=self._client)
        # pybullet reports the inertial (COM) frame; go back to the part frame
        com = np.asarray(self.model.com)
        r = np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)
        return Pose(tuple(np.asarray(pos) - r @ com), q)

    def mass(self) -> float:
        return self.powder.part_mass_kg if self.powder is not None else self.model.mass_kg

    def wake(self) -> None:
        """Wake the body (a settled pile sleeps; contacts with moving bodies and constraints to
        them wake it, but a constraint to the world frame driven by changeConstraint does not)."""
        p.changeDynamics(self.body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP,
                         physicsClientId=self._client)

    def upside_down(self) -> bool:
        return self.pose().rotation_matrix()[2, 2] < 0


class Scene:
    """What build_scene made. Simulator-side ground truth; behaviours never read it."""

    def __init__(self, world: Any, cfg: SceneConfig):
        self.world = world
        self.client = world.client
        self.cfg = cfg
        self.parts: dict[str, ScenePart] = {}
        self.stations: dict[str, st.StationInfo] = {}
        self.powder_removed_log: list[tuple[float, str, float]] = []
        self._sub = 0
        self._mass_synced: dict[str, float] = {}
        self.labels: list[dict] = []             # sort and pack: the label entries written
        self.rest: RestDetector | None = None     # sends resting parts to sleep (decaking)
        # parts pinned in a `rest.hold_in` station: id -> bounding box (lo, hi; fixed: it stays)
        self._pinned: dict[str, tuple] = {}
        self.woken = 0                            # pinned parts freed by the tool coming near

    # --- queries ---
    def part_by_body(self, body: int) -> ScenePart | None:
        for part in self.parts.values():
            if part.body == body:
                return part
        return None

    def locate(self, part: ScenePart | str) -> str:
        """Name of the station whose region contains the part's centre of mass, 'held' when the
        tool holds it, 'floor' below the table, else 'elsewhere'."""
        if isinstance(part, str):
            part = self.parts[part]
        if part.body in getattr(self.world, "attached", {}):
            return "held"
        pos, _ = p.getBasePositionAndOrientation(part.body, physicsClientId=self.client)
        if pos[2] < -0.05:
            return "floor"
        table = None
        for name, info in self.stations.items():
            if info.kind == "table":
                table = (name, info)
                continue
            reg = info.regions.get("area")
            if reg is not None:
                hi = np.asarray(reg.hi) + [0, 0, 0.08 if info.kind != "bin" else 0.05]
                if st.Region(reg.lo, tuple(hi)).contains(pos, margin=0.005):
                    return name
        if table is not None:
            reg = table[1].regions["area"]
            if st.Region(reg.lo, (reg.hi[0], reg.hi[1], reg.hi[2] + 0.06)).contains(pos, margin=0.005):
                return table[0]      # lying on the table top, outside every station
        return "elsewhere"

    def locations(self) -> dict[str, str]:
        return {pid: self.locate(part) for pid, part in self.parts.items()}

    def stations_config(self) -> dict[str, dict]:
        """Station entries in the cell config's `stations:` format (what the trees read).

        Besides one entry per station, the flipper gives the two named places the decaking tree
        uses: `flipper_entrance` (release point; rpy = tool pointing down, yaw = chute direction)
        and `flipper_exit` (the pick-up tray: floor centre + size)."""
        out = {name: info.station_entry() for name, info in self.stations.items()}
        flip = self.stations.get("flipper")
        if flip is not None:
            drop = flip.poses["drop"]
            yaw = math.degrees(drop.rpy()[2])
            out["flipper_entrance"] = {"position": [float(v) for v in drop.position],
                                       "rpy_deg": [180.0, 0.0, yaw]}
            tray = flip.station_entry()
            out["flipper_exit"] = {"position": tray["position"], "size": tray["size"],
                                   "rpy_deg": [0.0, 0.0, yaw]}
        return out

    def powder_report(self) -> dict[str, dict]:
        return {pid: part.powder.report() for pid, part in self.parts.items() if part.powder}

    # --- parts that are done: fixed bodies (`rest.freeze_in`) ---
    def in_sink(self, pos: Sequence[float]) -> bool:
        """Is a centre of mass inside a `rest.freeze_in` station (its region, 5 cm above the rim)?"""
        return any(reg.contains(pos, margin=0.005) for reg in self._rest_regions("freeze_in"))

    def _rest_regions(self, key: str) -> list[st.Region]:
        """The areas of the stations that `rest.<key>` names, up to 5 cm above the rim (where a
        part lying in them is); built once, on first use (the stations exist by then)."""
        cache = self.__dict__.setdefault("_rest_regions_cache", {})
        regs = cache.get(key)
        if regs is None:
            regs = cache[key] = []
            for name in getattr(self.cfg.rest, key):
                info = self.stations.get(name)
                reg = info.regions.get("area") if info is not None else None
                if reg is not None:
                    regs.append(st.Region(reg.lo, (reg.hi[0], reg.hi[1], reg.hi[2] + 0.05)))
        return regs

    def freeze(self, body: int) -> None:
        """Make a part that came to rest in an output bin a fixed body, where it lies.

        Why: every part put down in the destination bin wakes the parts under it, and an awake
        pile of insoles (16 convex pieces each) costs 5-8 ms a physics step against 0.2 ms: on
        the 10-part job the stowed pile was awake for ~20 s of wall time (docs/simcell.md,
        session 9). A part is done once it is stowed: its neighbours' jitter under the next
        one is not worth simulating, so the next part lands on a rigid pile. The suction cup
        sealing on a frozen part makes it a free body again (`thaw`)."""
        part = self.part_by_body(body)
        if part is None or part.frozen:
            return
        self._rebuild(part, 0.0)
        part.frozen = True

    def thaw(self, body: int) -> int:
        """A frozen part becomes a free body again (same pose, mass with its powder); returns
        its body id (the same id when it was not frozen)."""
        part = self.part_by_body(body)
        if part is None or not part.frozen:
            return body
        part.frozen = False
        self._pinned.pop(part.id, None)
        self._rebuild(part, part.mass())
        return part.body

    # --- parts lying still in the origin bin: fixed until the tool comes near (`rest.hold_in`) ---
    def in_hold(self, pos: Sequence[float]) -> bool:
        """Is a centre of mass inside a `rest.hold_in` station (its region, 5 cm above the rim)?"""
        return any(reg.contains(pos, margin=0.005) for reg in self._rest_regions("hold_in"))

    def pin(self, body: int) -> None:
        """A part at rest in the origin bin becomes a fixed body until the tool comes near it
        (`wake_near`) or the cup seals on it (`thaw`). Why: sim_drivers/rest.py."""
        part = self.part_by_body(body)
        if part is None or part.frozen:
            return
        self.freeze(body)
        lo, hi = p.getAABB(part.body, -1, physicsClientId=self.client)
        self._pinned[part.id] = (lo, hi)

    def movers(self) -> list[tuple[int, int, Sequence[float], Sequence[float]]]:
        """What wakes a pinned part, as (body, link, aabb lo, aabb hi): the tool's links (from
        the last wrist link on) and the bodies the tool holds (link -1)."""
        w, cid = self.world, self.client
        out = []
        arm = getattr(w, "arm_body", None)
        if arm is not None:
            links = getattr(self, "_tool_links", None)
            if links is None:
                first = max(getattr(w, "arm_joints", [0]))
                links = self._tool_links = list(range(first, p.getNumJoints(arm, physicsClientId=cid)))
            for link in links:
                out.append((arm, link, *p.getAABB(arm, link, physicsClientId=cid)))
        for body in getattr(w, "attached", {}):
            out.append((body, -1, *p.getAABB(body, -1, physicsClientId=cid)))
        return out

    def _movers_near_holds(self) -> list:
        """`movers` whose bounding box comes within the wake margin of a `hold_in` station (most
        of the time none: the tool is at the brush)."""
        m = self.cfg.rest.wake_margin_mm / 1e3
        return [mv for mv in self.movers()
                if any(_overlap(mv[2], mv[3], r.lo, r.hi, m) for r in self._rest_regions("hold_in"))]

    def _near(self, movers: list, body: int, lo, hi) -> bool:
        m, cid = self.cfg.rest.wake_margin_mm / 1e3, self.client
        for mb, link, mlo, mhi in movers:
            if mb != body and _overlap(mlo, mhi, lo, hi, m) and p.getClosestPoints(
                    mb, body, m, linkIndexA=link, physicsClientId=cid):
                return True
        return False

    def wake_near(self) -> None:
        """Free the pinned parts that the tool (`movers`) comes within `rest.wake_margin_mm` of,
        with the parts resting on them. Bounding boxes first, then pybullet's closest points: an
        insole's box is most of the bin."""
        if not self._pinned:
            return
        movers = self._movers_near_holds()
        if not movers:
            return
        for pid, (lo, hi) in list(self._pinned.items()):
            if pid in self._pinned and self._near(movers, self.parts[pid].body, lo, hi):
                self._wake_pinned(self.parts[pid])

    def near_tool(self, body: int) -> bool:
        """Is a free part within the wake margin of the tool or what it holds? (The rest
        detector does not pin such a part: it would be woken again at once.)"""
        movers = self._movers_near_holds()
        return bool(movers) and self._near(movers, body,
                                           *p.getAABB(body, -1, physicsClientId=self.client))

    def _wake_pinned(self, part: ScenePart) -> None:
        """Thaw a pinned part and, before it can move, every pinned part resting on it (a contact
        normal pointing up from it), and so on up the pile."""
        todo = [part]
        while todo:
            below = todo.pop()
            if below.id not in self._pinned:
                continue
            lo, hi = self._pinned[below.id]
            self.thaw(below.body)
            self.woken += 1
            for pid, (lo2, hi2) in list(self._pinned.items()):
                if not _overlap(lo, hi, lo2, hi2, 0.003):
                    continue
                other = self.parts[pid]
                pts = p.getClosestPoints(other.body, below.body, 0.003, physicsClientId=self.client)
                if any(c[7][2] > 0.3 for c in pts):   # normal on `below`, towards `other`: up
                    todo.append(other)

    def _rebuild(self, part: ScenePart, mass: float) -> None:
        cid = self.client
        pose = part.pose()
        rgba = p.getVisualShapeData(part.body, physicsClientId=cid)[0][7]
        p.removeBody(part.body, physicsClientId=cid)
        body = part_body(cid, part.model, pose, mass=mass, rgba=rgba, margin=self.cfg.margin_m(),
                         com_frame=True)
        if mass == 0.0:   # as the stations: asleep, never woken (world.sleep_static_bodies)
            for state in (p.ACTIVATION_STATE_ENABLE_SLEEPING, p.ACTIVATION_STATE_DISABLE_WAKEUP,
                          p.ACTIVATION_STATE_SLEEP):
                p.changeDynamics(body, -1, activationState=state, physicsClientId=cid)
        part.body = body
        if hasattr(self.world, "bodies"):
            self.world.bodies[part.id] = body

    # --- fault hook: `world.faults["flipper_jam"]` (cell.faults) ---
    def _jam_step(self, world: Any, dt: float) -> None:
        """While the fault is set, a free part entering the flipper's entrance is held there (a
        jam: fixed to the world where it is); clearing the fault frees it."""
        jams = getattr(self, "_jams", None)
        if jams is None:
            jams = self._jams = {}
        if not world.faults.get("flipper_jam"):
            if jams:
                for body, cid in jams.items():
                    p.removeConstraint(cid, physicsClientId=self.client)
                    # a removed constraint does not wake a sleeping body: wake it to fall on
                    p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP,
                                     physicsClientId=self.client)
                jams.clear()
            return
        self._jam_sub = getattr(self, "_jam_sub", 0) + 1
        if self._jam_sub % 5:
            return
        reg = self.stations["flipper"].regions.get("entrance")
        if reg is None:
            return
        zone = st.Region(tuple(np.asarray(reg.lo) - 0.03), tuple(np.asarray(reg.hi) + 0.03))
        for part in self.parts.values():
            if part.body in jams or part.body in getattr(world, "attached", {}):
                continue
            pos, orn = p.getBasePositionAndOrientation(part.body, physicsClientId=self.client)
            if zone.contains(pos):
                jams[part.body] = p.createConstraint(
                    part.body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
                    childFrameOrientation=orn, physicsClientId=self.client)

    # --- powder controller ---
    def _powder_step(self, world: Any, dt: float) -> None:
        self._sub += 1
        pc = self.cfg.powder
        if self._sub % pc.update_every:
            return
        brush = self.stations.get("brush")
        if brush is None:
            return
        self.brush_contact_step(brush, dt * pc.update_every, pc.preston_k, pc.contact_margin_mm / 1e3)

    def brush_contact_step(self, brush: st.StationInfo, dt: float, k: float, margin: float) -> float:
        """One powder update: every part touching the bristle bed loses powder. Returns kg removed."""
        bed = brush.params["bed_body"]
        forces: dict[int, float] = {}
        for c in p.getContactPoints(bodyA=bed, physicsClientId=self.client):
            forces[c[2]] = forces.get(c[2], 0.0) + c[9]
        total = 0.0
        area = brush.regions["area"]
        for body, f in forces.items():
            part = self.part_by_body(body)
            if part is None or part.powder is None or f <= 0:
                continue
            cells = part.powder.cells
            pos, q = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
            lin, ang = p.getBaseVelocity(body, physicsClientId=self.client)
            r = np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)
            origin = np.asarray(pos) - r @ np.asarray(part.model.com)
            pts = cells.centroids @ r.T + origin
            nrm = cells.normals @ r.T
            if self.cfg.powder.contact_model == "bed":
                idx, pr = pw.settle_on_bed(pts, nrm, cells.areas, f, self.cfg.powder.bed_stiffness_pa_m,
                                           area.lo[:2], area.hi[:2])
            else:
                idx, pr = pw.winkler_contact(pts, nrm, cells.areas, brush.params["tip_z"], area.lo[:2],
                                             area.hi[:2], normal_force=f, margin=margin)
            if idx.size == 0:
                continue
            rel = pts[idx] - np.asarray(pos)
            # v = lin + ang x rel, horizontal part only (sliding on the horizontal bed): the
            # products np.cross forms, written out (np.cross costs ~30 us on these arrays)
            (wx, wy, wz), (vx0, vy0, _) = ang, lin
            rx, ry, rz = rel[:, 0], rel[:, 1], rel[:, 2]
            vx = vx0 + (wy * rz - wz * ry)
            vy = vy0 + (wz * rx - wx * rz)
            speed = np.sqrt(vx * vx + vy * vy)
            removed = part.powder.apply_preston(idx, pr, speed, dt, k)
            if removed > 0:
                total += removed
                self._sync_mass(part)
        return total

    def _sync_mass(self, part: ScenePart, force: bool = False) -> None:
        """Keep the body's pybullet mass equal to part + remaining powder (0.1 g resolution)."""
        if part.frozen:
            return
        m = part.mass()
        if force or abs(self._mass_synced.get(part.id, 0.0) - m) > 1e-4:
            scale = m / part.model.mass_kg
            p.changeDynamics(part.body, -1, mass=m,
                             localInertiaDiagonal=[v * scale for v in part.model.inertia_diag],
                             physicsClientId=self.client)
            self._mass_synced[part.id] = m
            # powder is white, the printed part dark grey: shade by the powder left
            frac = 0.0 if part.powder is None or part.powder.initial.sum() <= 0 else \
                part.powder.powder_kg / part.powder.initial.sum()
            rgba = tuple(PART_RGBA[i] + (POWDER_RGBA[i] - PART_RGBA[i]) * min(1.0, frac) for i in range(3)) + (1.0,)
            p.changeVisualShape(part.body, -1, rgbaColor=rgba, physicsClientId=self.client)


# --- building -------------------------------------------------------------------------------------

def _rng(world: Any, name: str) -> np.random.Generator:
    if hasattr(world, "child_rng"):
        return world.child_rng(name)
    return np.random.default_rng(world.rng.integers(0, 2 ** 31))


def build_stations(client: int, cfg: SceneConfig) -> dict[str, st.StationInfo]:
    """All stations of a layout in `client` (also usable from a planning client)."""
    s = cfg.stations
    out: dict[str, st.StationInfo] = {}
    if cfg.layout == "empty":
        return out
    if s.table is not None:
        out["table"] = st.table(client, s.table.pose())
    if cfg.layout == "decaking":
        for name in ("origin_bin", "destination_bin", "reject_bin"):
            bc = getattr(s, name)
            if bc is not None:
                out[name] = st.bin_station(client, bc.pose(), st.BinParams(
                    inner=(bc.inner_mm[0] / 1e3, bc.inner_mm[1] / 1e3),
                    wall_height=bc.wall_height_mm / 1e3), name=name)
        if s.brush is not None:
            b = s.brush
            out["brush"] = st.brush_station(client, b.pose(), st.BrushParams(
                area=(b.area_mm[0] / 1e3, b.area_mm[1] / 1e3), base_height=b.base_height_mm / 1e3,
                bristle_length=b.bristle_length_mm / 1e3, contact_stiffness=b.contact_stiffness,
                contact_damping=b.contact_damping, friction=b.friction))
        if s.flipper is not None:
            out["flipper"] = st.flipping_station(client, s.flipper.pose(), s.flipper.params())
    boxes = dict(s.shadow_boxes)
    if cfg.layout == "sortpack" and not boxes:
        # a row of boxes around the cell's `shadow_box` station (cells/sortpack_sim.yaml)
        boxes = {"box_cube": ShadowBoxCfg(position=(-0.45, 0.10, 0.0), model="shadow_box_cube"),
                 "box_cylinder": ShadowBoxCfg(position=(-0.45, 0.21, 0.0), model="shadow_box_cylinder"),
                 "box_stairs": ShadowBoxCfg(position=(-0.45, 0.32, 0.0), model="shadow_box_stairs")}
    margin = cfg.margin_m()
    for name, bc in boxes.items():
        out[name] = st.shadow_box(client, bc.pose(), bc.model, name=name)
        if margin is not None:       # the hole's walls at their exact place (SceneConfig)
            for b in out[name].bodies:
                p.changeDynamics(b, -1, collisionMargin=margin, physicsClientId=client)
    return out


def build_scene(world: Any, scene_cfg: dict) -> Scene:
    """Build the scene into `world` from the validated `scene:` dict (see module docstring)."""
    # no `scene:` section at all -> an empty world (device tests that only need the arm); a
    # present section defaults to the decaking layout
    cfg = SceneConfig.model_validate(scene_cfg) if scene_cfg else SceneConfig(layout="empty")
    scene = Scene(world, cfg)
    scene.stations = build_stations(world.client, cfg)
    if cfg.layout == "decaking":
        spawn_pile(scene, cfg)
    elif cfg.layout == "sortpack":
        if cfg.patterned is not None:
            spawn_patterned(scene, cfg)
        else:
            spawn_on_table(scene, cfg)
    if cfg.powder.enabled and any(pt.powder for pt in scene.parts.values()):
        world.add_controller(scene._powder_step)
    if hasattr(world, "stations") and isinstance(world.stations, dict):
        world.stations.update(scene.stations_config())
    if "flipper" in scene.stations and hasattr(world, "faults"):
        world.add_controller(scene._jam_step)
    if cfg.rest.enabled and cfg.layout == "decaking" and hasattr(world, "add_monitor"):
        parts = list(scene.parts.values())
        sinks = bool(cfg.rest.freeze_in)
        holds = bool(cfg.rest.hold_in)
        scene.rest = RestDetector(world.client, cfg.rest, 1.0 / world.dt_phys,
                                  lambda: [pt.body for pt in parts if not pt.frozen],
                                  lambda: getattr(world, "attached", {}),
                                  sink=scene.in_sink if sinks else None,
                                  freeze=scene.freeze if sinks else None,
                                  hold=scene.in_hold if holds else None,
                                  pin=scene.pin if holds else None,
                                  wake=scene.wake_near if holds else None,
                                  near=scene.near_tool if holds else None)
        world.add_monitor(scene.rest)
    return scene


def _new_part(scene: Scene, name: str, idx: int, pose: Pose, rng: np.random.Generator,
              visual: Any = None) -> ScenePart:
    import workpieces

    model = workpieces.get(name)
    layer = pw.layer_for(name, rng) if (scene.cfg.caked and model.powder) else None
    mass = layer.part_mass_kg if layer else model.mass_kg
    body = part_body(scene.client, model, pose, mass=mass, rgba=POWDER_RGBA if layer else PART_RGBA,
                     margin=scene.cfg.margin_m(), visual=visual,
                     sleeping=scene.cfg.layout != "sortpack")
    pid = f"{name}_{idx}"
    part = ScenePart(pid, body, model, layer, _client=scene.client)
    scene.parts[pid] = part
    if hasattr(scene.world, "bodies"):
        scene.world.bodies[pid] = body
    if layer:
        scene._mass_synced[pid] = mass
    return part


def spawn_pile(scene: Scene, cfg: SceneConfig) -> None:
    """Drop the parts into the origin bin one layer at a time and let physics settle them."""
    rng = _rng(scene.world, "scene.spawn")
    target = scene.stations.get(cfg.spawn.into)
    if target is None:
        raise ValueError(f"scene.spawn.into: no station {cfg.spawn.into!r} "
                         f"(have: {', '.join(scene.stations)})")
    reg = target.regions["area"]
    lo, hi = np.asarray(reg.lo), np.asarray(reg.hi)
    import workpieces

    k = 0
    order = [(name, i) for name, n in sorted(cfg.parts.items()) for i in range(n)]
    for name, i in order:
        model = workpieces.get(name)
        half = 0.5 * np.asarray(model.dims[:2])
        yaw = rng.uniform(-0.35, 0.35) + (0 if (hi - lo)[0] >= (hi - lo)[1] else math.pi / 2)
        if rng.random() < 0.5:
            yaw += math.pi
        ext = np.abs([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]) @ half
        span = np.maximum((hi - lo)[:2] / 2 - ext - 0.005, 0.0)
        c = (lo[:2] + hi[:2]) / 2 + rng.uniform(-1, 1, 2) * span
        tilt = math.radians(cfg.spawn.max_tilt_deg)
        z = lo[2] + cfg.spawn.drop_height_mm / 1e3 + k * cfg.spawn.layer_gap_mm / 1e3
        pose = Pose.from_xyz_rpy(c[0], c[1], z, rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), yaw)
        _new_part(scene, name, i, pose, rng)
        k += 1
    bodies = [pt.body for pt in scene.parts.values()]
    settle(scene.client, bodies, cfg.spawn.settle_s, getattr(scene.world, "dt_phys", 1 / 240))
    # the settled pile goes to sleep now rather than after bullet's 2 s deactivation time (an
    # awake pile of 10 insoles costs several wall seconds per simulated second on this host);
    # the first contact (the cup) wakes it
    for b in bodies:
        p.changeDynamics(b, -1, activationState=p.ACTIVATION_STATE_SLEEP, physicsClientId=scene.client)


def spawn_on_table(scene: Scene, cfg: SceneConfig) -> None:
    """Sort-and-pack: parts at random positions on the table in front of the shadow boxes."""
    rng = _rng(scene.world, "scene.spawn")
    import workpieces

    names = cfg.parts if cfg.parts != {"insole": 10} else {"cube": 1, "cylinder": 1, "stairs": 1}
    k = 0
    for name, n in sorted(names.items()):
        model = workpieces.get(name)
        for i in range(n):
            # spread over the cell's `pick_area` station, 100 mm apart
            x = -0.45 + rng.uniform(-0.03, 0.03)
            y = -0.25 + 0.10 * k + rng.uniform(-0.015, 0.015)
            pose = Pose.from_xyz_rpy(x, y, 0.002, 0.0, 0.0, rng.uniform(-math.pi, math.pi))
            _new_part(scene, name, i, pose, rng)
            k += 1
            del model
    settle(scene.client, list(pt.body for pt in scene.parts.values()), 0.5,
           getattr(scene.world, "dt_phys", 1 / 240))


_LIBRARIES: dict[tuple, Any] = {}


def _pattern_library(pc: PatternsCfg) -> Any:
    """The library the patterns come from (the same one the tree identifies against: the file,
    or the generated one for size/seed, as TactileIdentify generates it). Cached per process."""
    from tactile.patterns import PatternLibrary, PatternParams, generate

    key = (pc.library, pc.library_size, pc.library_seed)
    if key not in _LIBRARIES:
        _LIBRARIES[key] = (PatternLibrary.load(pc.library) if pc.library
                           else generate(PatternParams(size=pc.library_size), pc.library_seed))
    return _LIBRARIES[key]


def spawn_patterned(scene: Scene, cfg: SceneConfig) -> list[dict]:
    """Sort-and-pack with tactile patterns (`scene.patterned`): each part's mesh gets its library
    pattern cut into the named face (tactile.augment, manifold3d; the visual mesh, which
    sim.tactile renders; the collision pieces stay the part's exact convex pieces: the 1 mm
    recess does not change how the pads hold it), the part is put on the table with its grasp
    frame at its cell station (plus the seeded jitter) and the label file (pattern id -> part,
    placement, grasp frame) is written to `labels_file`. Returns the label entries."""
    import trimesh

    import workpieces
    from tactile.augment import augment, grasp_frame, write_labels

    pc = cfg.patterned
    if cfg.parts != SceneConfig.model_fields["parts"].default:
        raise ValueError("scene: give the sort-and-pack parts either as `parts` (unpatterned, "
                         "random) or as `patterned.parts`, not both")
    lib = _pattern_library(pc)
    rng = _rng(scene.world, "scene.spawn")
    stations = getattr(scene.world, "stations", {}) or {}
    entries: list[dict] = []
    seen: dict[int, str] = {}
    count: dict[str, int] = {}
    for k, item in enumerate(pc.parts):
        if item.pattern >= len(lib):
            raise ValueError(f"scene.patterned.parts[{k}]: pattern {item.pattern} is not in the "
                             f"library ({len(lib)} patterns)")
        if item.pattern in seen:
            raise ValueError(f"scene.patterned.parts[{k}]: pattern {item.pattern} is already on "
                             f"{seen[item.pattern]}: a pattern identifies one part")
        st_cfg = stations.get(item.at)
        if st_cfg is None:
            raise ValueError(f"scene.patterned.parts[{k}]: no cell station {item.at!r} "
                             f"(have: {', '.join(sorted(stations)) or 'none'})")
        if item.part not in workpieces.names():
            raise ValueError(f"scene.patterned.parts[{k}]: unknown part {item.part!r}")
        model = workpieces.get(item.part)
        mesh = trimesh.load(model.mesh_path, force="mesh")
        aug, pl = augment(mesh, lib.triangles_mm(item.pattern), face=item.face,
                          size_mm=lib.params.size_mm, depth_mm=lib.params.depth_mm,
                          offset_mm=item.offset_mm)
        t_part_grasp = grasp_frame(mesh, pl, lib.params.size_mm)
        # the station's x axis heading and position (its roll/pitch are the tool's: ignored)
        sp = Pose.from_xyz_rpy(*st_cfg["position"], *np.radians(st_cfg.get("rpy_deg") or (0, 0, 0)))
        r = sp.rotation_matrix()
        yaw = math.atan2(r[1, 0], r[0, 0]) + math.radians(rng.uniform(-1, 1) * item.jitter_deg)
        dx, dy = rng.uniform(-1, 1, 2) * item.jitter_mm * 1e-3
        x, y, z = sp.position
        t_world_grasp = Pose.from_xyz_rpy(x + dx, y + dy, z, 0.0, 0.0, yaw).as_matrix()
        pose = Pose.from_matrix(t_world_grasp @ np.linalg.inv(t_part_grasp))
        idx = count.get(item.part, 0)
        count[item.part] = idx + 1
        part = _new_part(scene, item.part, idx, pose, rng, visual=aug)
        seen[item.pattern] = part.id
        entries.append({"pattern_id": item.pattern, "part": item.part, "part_id": part.id,
                        "station": item.at, "placement": pl.to_dict(),
                        "grasp_frame": np.round(t_part_grasp, 9).tolist()})
    write_labels(pc.labels_file, entries)
    scene.labels = entries
    # no settling: each part is put flat on the table top at its pose (settling left the cube
    # tilted 0.2 deg on its base, and the gripper then never read its squeeze)
    return entries


def settle(client: int, bodies: list[int], max_s: float, dt: float,
           lin_tol: float = 0.005, ang_tol: float = 0.1) -> float:
    """Step physics until all bodies are slow (SD Mask R-CNN's settle rule) or `max_s` passes.
    Steps the private client directly: the executive's clock has not started yet."""
    n = int(max_s / dt)
    for i in range(n):
        p.stepSimulation(physicsClientId=client)
        if i % 24 == 23:
            slow = True
            for b in bodies:
                lv, av = p.getBaseVelocity(b, physicsClientId=client)
                if np.linalg.norm(lv) > lin_tol or np.linalg.norm(av) > ang_tol:
                    slow = False
                    break
            if slow:
                return (i + 1) * dt
    return n * dt

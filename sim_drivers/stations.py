"""Station builders: table, bins, brush rack, passive flipping station (thesis Fig 3.6), shadow boxes.

Every builder takes a pybullet client id and a pose (the station frame in the world) and creates
static bodies only, so planning can rebuild the same collision geometry in its own client:

    info = brush_station(client, Pose.from_xyz_rpy(0.0, 0.45, 0.0), BrushParams())

Each returns a `StationInfo`: body ids, the station frame, named regions (axis-aligned boxes in the
world, e.g. the brush area or the flipper's pick-up area) and named poses (e.g. the flipper's drop
point). Geometry is made of boxes (exact, cheap contacts); dimensions are parameters.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from drivers.types import Pose

GREY = (0.55, 0.57, 0.6, 1.0)
DARK = (0.25, 0.25, 0.28, 1.0)
BRISTLE = (0.15, 0.15, 0.15, 1.0)
STEEL = (0.7, 0.72, 0.75, 1.0)


@dataclass
class Box:
    """A box in the station frame: half extents, centre, roll-pitch-yaw (rad)."""

    half: tuple[float, float, float]
    center: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class Region:
    """Axis-aligned box in the world (m)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]

    def contains(self, pt, margin: float = 0.0) -> bool:
        q = np.asarray(pt, float)
        return bool(np.all(q >= np.asarray(self.lo) - margin) and np.all(q <= np.asarray(self.hi) + margin))

    def to_dict(self) -> dict:
        return {"lo": list(self.lo), "hi": list(self.hi)}


@dataclass
class StationInfo:
    name: str
    kind: str
    pose: Pose
    bodies: list[int]
    regions: dict[str, Region] = field(default_factory=dict)
    poses: dict[str, Pose] = field(default_factory=dict)
    params: dict = field(default_factory=dict)

    def station_entry(self) -> dict:
        """What goes into the cell's `stations:` (trees read `position`, `rpy_deg`, `size`).

        `position` is the centre of the station's main region floor, `size` its extent, as
        behaviors/common.station_region expects; extra named regions and poses ride along.
        """
        main = self.regions.get("area") or next(iter(self.regions.values()), None)
        rpy = [math.degrees(a) for a in self.pose.rpy()]
        entry: dict = {"kind": self.kind, "rpy_deg": rpy}
        if main is not None:
            lo, hi = np.asarray(main.lo), np.asarray(main.hi)
            entry["position"] = [float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2), float(lo[2])]
            entry["size"] = [float(v) for v in (hi - lo)]
        else:
            entry["position"] = list(self.pose.position)
        entry["regions"] = {k: r.to_dict() for k, r in self.regions.items()}
        entry["poses"] = {k: {"position": list(v.position),
                              "rpy_deg": [math.degrees(a) for a in v.rpy()]} for k, v in self.poses.items()}
        entry.update({k: v for k, v in self.params.items() if isinstance(v, (int, float, str, list))})
        return entry


def _q(rpy) -> tuple[float, float, float, float]:
    return p.getQuaternionFromEuler(list(rpy))


def compound_boxes(client: int, pose: Pose, boxes: list[Box], rgba=GREY, friction: float = 0.5,
                   restitution: float = 0.0, stiffness: float | None = None,
                   damping: float | None = None, visual: bool = True) -> int:
    """One static multibody made of boxes (in the station frame)."""
    n = len(boxes)
    col = p.createCollisionShapeArray([p.GEOM_BOX] * n, halfExtents=[b.half for b in boxes],
                                      collisionFramePositions=[b.center for b in boxes],
                                      collisionFrameOrientations=[_q(b.rpy) for b in boxes],
                                      physicsClientId=client)
    vis = -1
    if visual and n > 16:
        raise ValueError("compound_boxes: at most 16 boxes per body (pybullet visual arrays)")
    if visual:
        vis = p.createVisualShapeArray([p.GEOM_BOX] * n, halfExtents=[b.half for b in boxes],
                                       visualFramePositions=[b.center for b in boxes],
                                       visualFrameOrientations=[_q(b.rpy) for b in boxes],
                                       rgbaColors=[rgba] * n, physicsClientId=client)
    body = p.createMultiBody(0, col, vis, basePosition=pose.position, baseOrientation=pose.quaternion,
                             physicsClientId=client)
    kw = {}
    if stiffness is not None:
        kw.update(contactStiffness=stiffness, contactDamping=damping if damping is not None else 1.0)
    p.changeDynamics(body, -1, lateralFriction=friction, restitution=restitution,
                     physicsClientId=client, **kw)
    return body


def _world(pose: Pose, local) -> np.ndarray:
    m = pose.as_matrix()
    return m[:3, :3] @ np.asarray(local, float) + m[:3, 3]


def _region(pose: Pose, lo_local, hi_local) -> Region:
    """World AABB of a local box (exact for yaw-only station frames)."""
    corners = np.array([[x, y, z] for x in (lo_local[0], hi_local[0]) for y in (lo_local[1], hi_local[1])
                        for z in (lo_local[2], hi_local[2])])
    w = np.array([_world(pose, c) for c in corners])
    return Region(tuple(w.min(axis=0)), tuple(w.max(axis=0)))


# --- table and bins -------------------------------------------------------------------------------

def table(client: int, pose: Pose, size: tuple[float, float] = (1.6, 1.4), thickness: float = 0.05,
          name: str = "table") -> StationInfo:
    """Table top whose upper surface is at the pose's z."""
    hx, hy = size[0] / 2, size[1] / 2
    body = compound_boxes(client, pose, [Box((hx, hy, thickness / 2), (0, 0, -thickness / 2))],
                          rgba=(0.78, 0.76, 0.7, 1.0), friction=0.6)
    return StationInfo(name, "table", pose, [body],
                       regions={"area": _region(pose, (-hx, -hy, 0), (hx, hy, 0.0))},
                       params={"size_m": [size[0], size[1]]})


@dataclass
class BinParams:
    inner: tuple[float, float] = (0.42, 0.32)   # m, inside length x width
    wall_height: float = 0.10
    wall: float = 0.008
    floor: float = 0.008
    friction: float = 0.5


def bin_station(client: int, pose: Pose, prm: BinParams = BinParams(), name: str = "bin") -> StationInfo:
    """Open box; the pose is the centre of the inside floor surface."""
    ix, iy = prm.inner[0] / 2, prm.inner[1] / 2
    w, h, f = prm.wall, prm.wall_height, prm.floor
    boxes = [Box((ix + w, iy + w, f / 2), (0, 0, -f / 2)),
             Box((w / 2, iy + w, h / 2), (ix + w / 2, 0, h / 2)),
             Box((w / 2, iy + w, h / 2), (-ix - w / 2, 0, h / 2)),
             Box((ix, w / 2, h / 2), (0, iy + w / 2, h / 2)),
             Box((ix, w / 2, h / 2), (0, -iy - w / 2, h / 2))]
    body = compound_boxes(client, pose, boxes, rgba=(0.2, 0.35, 0.6, 1.0), friction=prm.friction)
    return StationInfo(name, "bin", pose, [body],
                       regions={"area": _region(pose, (-ix, -iy, 0), (ix, iy, h))},
                       params={"wall_height_m": h})


# --- brush station --------------------------------------------------------------------------------

@dataclass
class BrushParams:
    area: tuple[float, float] = (0.34, 0.22)    # bristle bed, m (holds a 250 mm insole + path)
    base_height: float = 0.03                   # rack frame top above the table (tips at 60 mm)
    bristle_length: float = 0.03
    # compliant contact of the bristle tips (pybullet soft contact): a few mm deflection at the
    # 5-20 N the brushing uses, like a nylon tuft bed
    contact_stiffness: float = 3000.0           # N/m
    contact_damping: float = 120.0              # N s/m
    friction: float = 0.8                       # x part 0.5 (bullet multiplies) = 0.4
    tuft_pitch: float = 0.02                    # visual tufts only


def brush_station(client: int, pose: Pose, prm: BrushParams = BrushParams(),
                  name: str = "brush") -> StationInfo:
    """Stationary brush rack (Fig 3.5): a frame with a bed of bristles whose tips form the brush
    surface. Collision: one compliant box for the bristle bed (tips are dense enough that a flat
    part never drops between tufts), one rigid box for the frame. Visual: rows of tufts."""
    ax, ay = prm.area[0] / 2, prm.area[1] / 2
    frame = compound_boxes(client, pose, [Box((ax + 0.02, ay + 0.02, prm.base_height / 2),
                                              (0, 0, prm.base_height / 2))], rgba=DARK, friction=0.5)
    tip_local = prm.base_height + prm.bristle_length
    bed = compound_boxes(client, pose, [Box((ax, ay, prm.bristle_length / 2),
                                            (0, 0, prm.base_height + prm.bristle_length / 2))],
                         rgba=BRISTLE, friction=prm.friction, stiffness=prm.contact_stiffness,
                         damping=prm.contact_damping, visual=False)
    # visual tufts (no collision): a grid of thin boxes
    nx, ny = max(1, int(prm.area[0] / prm.tuft_pitch)), max(1, int(prm.area[1] / prm.tuft_pitch))
    tufts = []
    for i in range(nx):
        for j in range(ny):
            x = -ax + (i + 0.5) * prm.area[0] / nx
            y = -ay + (j + 0.5) * prm.area[1] / ny
            tufts.append(Box((0.004, 0.004, prm.bristle_length / 2),
                             (x, y, prm.base_height + prm.bristle_length / 2)))
    for k in range(0, len(tufts), 16):    # pybullet crashes on visual-shape arrays above ~16
        chunk = tufts[k:k + 16]
        vis = p.createVisualShapeArray([p.GEOM_BOX] * len(chunk), halfExtents=[b.half for b in chunk],
                                       visualFramePositions=[b.center for b in chunk],
                                       visualFrameOrientations=[(0, 0, 0, 1)] * len(chunk),
                                       rgbaColors=[BRISTLE] * len(chunk), physicsClientId=client)
        p.createMultiBody(0, -1, vis, basePosition=pose.position, baseOrientation=pose.quaternion,
                          physicsClientId=client)
    area = _region(pose, (-ax, -ay, tip_local), (ax, ay, tip_local))
    tip_z = float(_world(pose, (0, 0, tip_local))[2])
    return StationInfo(name, "brush", pose, [frame, bed],
                       regions={"area": area},
                       poses={"center": Pose(tuple(_world(pose, (0, 0, tip_local))), pose.quaternion)},
                       params={"tip_z": tip_z, "bed_body": bed, "area_m": [prm.area[0], prm.area[1]],
                               "contact_stiffness": prm.contact_stiffness})


# --- passive flipping station (Fig 3.6) -----------------------------------------------------------

@dataclass
class FlipperParams:
    """Two chutes, side by side in a 'Z': the upper one slides the part towards +x; it drops off
    the lip, its leading end strikes the mouth of the lower level (a back wall) while the rest keeps
    moving, so it pitches over and lands upside down on the lower chute, which runs back towards -x
    and ends in a flat pick-up tray with a stop.

    All lengths in m, angles in degrees. Tuned with bench/flip.py.
    """

    width: float = 0.13                 # chute inside width (insole ~92 mm)
    upper_length: float = 0.30
    upper_angle_deg: float = 30.0       # slope of the upper chute
    lip_height: float = 0.32            # height of the upper chute's lip above the tray
    mouth_gap: float = 0.11             # horizontal distance lip -> back wall of the lower level
    wall_height: float = 0.40           # back wall height above the tray
    lower_angle_deg: float = 28.0       # slope of the lower chute (descends towards -x)
    lower_length: float = 0.28
    tray_length: float = 0.30           # flat pick-up area at the exit
    side_height: float = 0.06
    friction: float = 0.25              # smooth sheet metal / PTFE on PA12
    tray_friction: float = 0.6          # rubber mat in the pick-up tray (x part 0.5 in bullet)
    thickness: float = 0.006


def flipping_station(client: int, pose: Pose, prm: FlipperParams = FlipperParams(),
                     name: str = "flipper") -> StationInfo:
    """Build the flipper. Station frame: origin on the table below the lip, x along the upper
    chute's sliding direction, z up. Tray (pick-up area) at the lowest level, towards -x."""
    t = prm.thickness
    hw = prm.width / 2
    au = math.radians(prm.upper_angle_deg)
    al = math.radians(prm.lower_angle_deg)
    tray_z = 0.02                                    # tray surface above the table
    lip = np.array([0.0, tray_z + prm.lip_height])   # (x, z) of the upper chute's lower end
    up_c = lip - 0.5 * prm.upper_length * np.array([math.cos(au), -math.sin(au)])
    top = lip - prm.upper_length * np.array([math.cos(au), -math.sin(au)])
    boxes: list[Box] = []

    def plate(c2: np.ndarray, length: float, ang: float, side_h: float) -> None:
        # a sloped plate (surface through c2) with side walls; ang > 0 = descends towards +x
        n = np.array([math.sin(ang), math.cos(ang)])     # plate normal in (x, z)
        cc = c2 - n * t / 2
        boxes.append(Box((length / 2, hw + t, t / 2), (cc[0], 0.0, cc[1]), (0.0, ang, 0.0)))
        for sy in (-1, 1):
            sc = c2 + n * side_h / 2
            boxes.append(Box((length / 2, t / 2, side_h / 2), (sc[0], sy * (hw + t / 2), sc[1]),
                             (0.0, ang, 0.0)))

    plate(up_c, prm.upper_length, au, prm.side_height)
    # lower chute: from the back wall (x = mouth_gap) down towards -x
    wall_x = prm.mouth_gap
    low_top = np.array([wall_x, tray_z + prm.lower_length * math.sin(al)])
    low_end = low_top - prm.lower_length * np.array([math.cos(al), math.sin(al)])
    plate((low_top + low_end) / 2, prm.lower_length, -al, prm.side_height)
    # tray: flat, continues from the lower chute's end towards -x, with a stop at the end. It is
    # lined with a rubber mat (its own body, high friction): on bare sheet metal the flipped part
    # arrived fast, struck the end stop and flipped back over (seen in bench/flip.py traces)
    chute_boxes = boxes
    boxes = []
    tray_c = np.array([low_end[0] - prm.tray_length / 2, tray_z])
    plate(tray_c, prm.tray_length, 0.0, prm.side_height)
    stop_x = low_end[0] - prm.tray_length
    boxes.append(Box((t / 2, hw + t, 0.03), (stop_x - t / 2, 0.0, tray_z + 0.03)))
    tray_boxes, boxes = boxes, chute_boxes
    # back wall (the mouth of the lower level) and side walls of the drop zone
    boxes.append(Box((t / 2, hw + t, prm.wall_height / 2), (wall_x + t / 2, 0.0, tray_z + prm.wall_height / 2)))
    x0 = min(lip[0], low_end[0]) - 0.02
    for sy in (-1, 1):
        boxes.append(Box(((wall_x - x0) / 2, t / 2, prm.wall_height / 2),
                         ((wall_x + x0) / 2, sy * (hw + t / 2), tray_z + prm.wall_height / 2)))
    # support pillars (visual and collision, under the upper chute), and a base plate
    body = compound_boxes(client, pose, boxes, rgba=STEEL, friction=prm.friction)
    tray = compound_boxes(client, pose, tray_boxes, rgba=DARK, friction=prm.tray_friction,
                          restitution=0.0)
    entrance = np.array([top[0] + 0.06 * math.cos(au), 0.0, top[1] - 0.06 * math.sin(au) + 0.06])
    drop_pose = Pose(tuple(_world(pose, entrance)), pose.quaternion)
    tray_lo = (stop_x, -hw, tray_z)
    tray_hi = (low_end[0], hw, tray_z + 0.05)
    entry_lo = (top[0], -hw, lip[1])
    entry_hi = (lip[0], hw, top[1] + 0.1)
    # the whole station between its side walls: a part sliding or falling through it is in the
    # flipper (part accounting at the end of a run), not somewhere unknown
    chute_lo = (min(stop_x, top[0], lip[0]), -hw, tray_z)
    chute_hi = (max(wall_x, top[0], lip[0]), hw, top[1] + 0.1)
    return StationInfo(name, "flipper", pose, [body, tray],
                       regions={"area": _region(pose, tray_lo, tray_hi),
                                "entrance": _region(pose, entry_lo, entry_hi),
                                "chute": _region(pose, chute_lo, chute_hi)},
                       poses={"drop": drop_pose,
                              "exit": Pose(tuple(_world(pose, ((tray_lo[0] + tray_hi[0]) / 2, 0.0, tray_z))),
                                           pose.quaternion)},
                       params={"upper_angle_deg": prm.upper_angle_deg, "tray_z": float(_world(pose, (0, 0, tray_z))[2]),
                               "chute_direction_rad": float(pose.rpy()[2])})


# --- shadow boxes ---------------------------------------------------------------------------------

def shadow_box(client: int, pose: Pose, model_name: str, name: str | None = None) -> StationInfo:
    """A shadow box from workpieces (static), its hole region in the world."""
    import workpieces

    from sim_drivers.scene import part_body

    model = workpieces.get(model_name)
    body = part_body(client, model, pose, mass=0.0, rgba=(0.35, 0.35, 0.4, 1.0))
    h = model.holes[0]
    lo = (h.center[0] - h.size[0] / 2, h.center[1] - h.size[1] / 2, h.center[2] - h.depth)
    hi = (h.center[0] + h.size[0] / 2, h.center[1] + h.size[1] / 2, h.center[2])
    return StationInfo(name or model_name, "shadow_box", pose, [body],
                       regions={"area": _region(pose, lo, hi)},
                       poses={"hole": Pose(tuple(_world(pose, h.center)), pose.quaternion)},
                       params={"fits": h.fits, "hole_kind": h.kind, "hole_size_m": list(h.size),
                               "hole_depth_m": h.depth, "model": model_name})

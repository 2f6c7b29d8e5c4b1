"""Parametric part geometry, built with manifold3d (exact, watertight booleans).

Every builder returns a `Shape`: the solid (as a trimesh.Trimesh in metres, part frame) plus how its
collision geometry is made:
- `pieces` (list of point arrays): an exact convex decomposition we know analytically (boxes, steps,
  shadow-box walls). Used where a clearance matters: a 30.2 mm cube into a 30.7 mm hole leaves 0.25 mm
  a side, far below what VHACD's voxelisation keeps.
- `decompose="vhacd"`: concave organic shapes (pump housing, cover, vane) go through pybullet's VHACD.
- `decompose="patches"`: the insole is a thin curved shell; we cut it into a grid of patches and
  take each patch's convex hull (adds at most the patch sagitta, < 1 mm, and is deterministic).

Dimensions that the thesis gives are used as given (insole ~250 mm, cube and cylinder 30.2 mm, stairs
46.2 x 20.3 mm, hole sizes of chapter 6); others (pump parts, stair heights, shadow-box block size)
are our assumptions and are listed in docs/scene.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import trimesh
from manifold3d import CrossSection, Manifold

from workpieces.model import Hole

MM = 1e-3


@dataclass
class Shape:
    mesh: trimesh.Trimesh
    decompose: str                      # "convex" | "analytic" | "vhacd" | "patches"
    pieces: list[np.ndarray] = field(default_factory=list)
    static: bool = False
    powder: bool = True
    holes: tuple[Hole, ...] = ()
    target_mass_kg: float | None = None  # when set, density is chosen to hit it (documented)
    description: str = ""
    extra: dict = field(default_factory=dict)


def _to_trimesh(m: Manifold) -> trimesh.Trimesh:
    mesh = m.to_mesh()
    verts = np.asarray(mesh.vert_properties)[:, :3].astype(float)
    faces = np.asarray(mesh.tri_verts).astype(np.int64)
    tm = trimesh.Trimesh(verts, faces, process=True)
    return tm


def _box_points(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> np.ndarray:
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def _rest_on_floor(m: Manifold, center_xy: bool = True) -> Manifold:
    """Translate so the footprint centre is at x = y = 0 and the lowest point at z = 0."""
    (x0, y0, z0, x1, y1, z1) = m.bounding_box()
    dx = -(x0 + x1) / 2 if center_xy else 0.0
    dy = -(y0 + y1) / 2 if center_xy else 0.0
    return m.translate((dx, dy, -z0))


# --- insole ---------------------------------------------------------------------------------------

INSOLE_LENGTH = 250 * MM
INSOLE_CLEAN_MASS = 0.022  # Table 3.2: perfectly-clean insole 22.4 +- 2.0 g


def insole_outline(n: int = 140, length: float = INSOLE_LENGTH) -> np.ndarray:
    """Right-foot insole outline (CCW, metres), heel at x = 0, toe at x = length.

    Half-widths are interpolated from control points of a typical size-42 insole (heel ~64 mm
    wide, ball ~96 mm); the medial side (y < 0) narrows at the arch. A super-ellipse envelope
    rounds heel and toe.
    """
    s_ctrl = np.array([0.0, 0.1, 0.2, 0.35, 0.5, 0.65, 0.75, 0.85, 0.95, 1.0])
    lat_ctrl = np.array([30, 32, 33, 35, 40, 46, 47, 44, 36, 30]) * MM   # +y side
    med_ctrl = np.array([30, 32, 31, 26, 27, 42, 48, 47, 40, 34]) * MM   # -y side (arch at 0.35-0.5)
    t = np.linspace(0, math.pi, n // 2)
    s = (1 - np.cos(t)) / 2                           # cosine spacing: dense at heel and toe
    env = (1 - np.abs(2 * s - 1) ** 3.0) ** (1 / 3.0)
    lat = np.interp(s, s_ctrl, lat_ctrl) * env
    med = np.interp(s, s_ctrl, med_ctrl) * env
    x = s * length
    pts_med = np.stack([x, -med], axis=1)            # heel -> toe along the medial side
    pts_lat = np.stack([x[::-1], lat[::-1]], axis=1)  # toe -> heel along the lateral side
    pts = np.concatenate([pts_med[:-1], pts_lat[:-1]])
    return pts


def _insole_surface(length: float) -> tuple[Callable, Callable]:
    """Bottom-surface height b(x, y) and thickness t(x, y) of the insole (metres)."""

    def halfwidth(x: np.ndarray) -> np.ndarray:
        s = np.clip(x / length, 0, 1)
        return np.interp(s, [0, 0.2, 0.35, 0.5, 0.65, 1.0], [31, 33, 31, 33, 44, 32]) * MM

    def bottom(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        s = np.clip(x / length, 0, 1)
        e = np.clip(np.abs(y) / halfwidth(x), 0, 1)          # 0 centre line, 1 edge
        heel_cup = 9 * MM * np.exp(-((s - 0.05) / 0.16) ** 2) * e ** 2
        arch = 11 * MM * np.exp(-((s - 0.42) / 0.13) ** 2) * np.clip(-y / halfwidth(x), 0, 1) ** 1.5
        toe_spring = 6 * MM * np.clip((s - 0.8) / 0.2, 0, 1) ** 2
        heel_rise = 2 * MM * np.exp(-((s - 0.1) / 0.2) ** 2)  # slight heel-to-ball drop
        return heel_cup + arch + toe_spring + heel_rise

    def thickness(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        s = np.clip(x / length, 0, 1)
        return np.interp(s, [0, 0.3, 0.6, 1.0], [1.8, 1.5, 1.2, 0.9])  # relative, scaled later

    return bottom, thickness


def insole(length: float = INSOLE_LENGTH) -> Shape:
    """Shoe insole, ~250 mm, contoured outline, heel cup, medial arch and toe spring.

    Part frame: x heel -> toe, y lateral (+) / medial (-), z up = top (foot) side.
    Thickness is scaled so the solid's volume at PA12 density gives the clean mass of Table 3.2.
    """
    pts = insole_outline(length=length)
    bottom, thick = _insole_surface(length)
    target_vol = INSOLE_CLEAN_MASS / 1010.0

    def build(k: float) -> Manifold:
        cs = CrossSection([pts.tolist()])
        # unit-free slab 1 mm thick; refine only splits the faces (a tall slab would also split
        # the side walls into thousands of slivers)
        slab = Manifold.extrude(cs, 1 * MM).refine_to_length(6 * MM)

        def warp(v: np.ndarray) -> np.ndarray:
            v = np.array(v, dtype=float)
            x, y, z = v[:, 0], v[:, 1], v[:, 2]
            out = np.stack([x, y, bottom(x, y) + (z / MM) * k * MM * thick(x, y)], axis=1)
            return out

        return slab.warp_batch(warp)

    m = build(1.0)
    k = target_vol / m.volume()
    m = build(k)
    m = _rest_on_floor(m)
    tm = _to_trimesh(m)
    return Shape(tm, decompose="patches", target_mass_kg=INSOLE_CLEAN_MASS,
                 description="shoe insole (chapter 3), right foot, PA12",
                 extra={"mean_thickness_m": float(m.volume() / (CrossSection([pts.tolist()]).area())),
                        "length_m": length})


def insole_patches(mesh: trimesh.Trimesh, nx: int = 8, ny: int = 2) -> list[np.ndarray]:
    """Convex pieces for a thin shell: a grid of patches (by x, y), each patch's vertices hulled.

    Neighbouring patches share the vertices on their common boundary so the pieces overlap by one
    grid row and leave no gap. 8 x 2 = 16 pieces: pybullet keeps at most 16 children in a
    compound collision shape (`createCollisionShapeArray` silently drops the rest).
    """
    v = mesh.vertices
    x0, y0 = v[:, 0].min(), v[:, 1].min()
    x1, y1 = v[:, 0].max(), v[:, 1].max()
    ex = np.linspace(x0, x1, nx + 1)
    ey = np.linspace(y0, y1, ny + 1)
    pad = 4 * MM  # overlap so hulls join (mesh edge length is ~6 mm)
    pieces = []
    for i in range(nx):
        for j in range(ny):
            sel = ((v[:, 0] >= ex[i] - pad) & (v[:, 0] <= ex[i + 1] + pad)
                   & (v[:, 1] >= ey[j] - pad) & (v[:, 1] <= ey[j + 1] + pad))
            p = v[sel]
            if len(p) >= 8:
                pieces.append(p)
    return pieces


# --- water pump parts (chapter 4, assembly of ref [138]; our own dimensions) -------------------

def pump_base_housing() -> Shape:
    """Open cylindrical volute with floor, tangential inlet tube and square flange with 4 holes.

    Part frame: z up = open side of the cup, x along the inlet tube.
    """
    seg = 48
    body = Manifold.cylinder(36 * MM, 40 * MM, 40 * MM, seg)
    pocket = Manifold.cylinder(33 * MM, 36 * MM, 36 * MM, seg).translate((0, 0, 4 * MM))
    flange = Manifold.cube((96 * MM, 96 * MM, 4 * MM), center=True).translate((0, 0, 2 * MM))
    holes = [Manifold.cylinder(6 * MM, 3 * MM, 3 * MM, 16).translate((sx * 38 * MM, sy * 38 * MM, -1 * MM))
             for sx in (-1, 1) for sy in (-1, 1)]
    tube = (Manifold.cylinder(30 * MM, 8 * MM, 8 * MM, 24).rotate((0, 90, 0))
            .translate((30 * MM, -20 * MM, 18 * MM)))
    bore = (Manifold.cylinder(40 * MM, 5 * MM, 5 * MM, 24).rotate((0, 90, 0))
            .translate((20 * MM, -20 * MM, 18 * MM)))
    m = body + flange + tube
    m = m - pocket - bore
    for h in holes:
        m = m - h
    m = _rest_on_floor(m)
    return Shape(_to_trimesh(m), decompose="vhacd", description="water-pump base housing (chapter 4)")


def pump_top_cover() -> Shape:
    """Cover plate with outlet boss, locating lip underneath and four screw holes.

    Part frame: z up = outlet side.
    """
    seg = 48
    plate = Manifold.cube((96 * MM, 96 * MM, 4 * MM), center=True).translate((0, 0, 7 * MM))
    lip = (Manifold.cylinder(5 * MM, 32.5 * MM, 32.5 * MM, seg)
           - Manifold.cylinder(6 * MM, 30 * MM, 30 * MM, seg).translate((0, 0, -0.5 * MM))).translate((0, 0, 0))
    boss = Manifold.cylinder(16 * MM, 10 * MM, 10 * MM, 32).translate((0, 0, 9 * MM))
    bore = Manifold.cylinder(40 * MM, 6 * MM, 6 * MM, 32).translate((0, 0, -5 * MM))
    m = plate + lip + boss - bore
    for sx in (-1, 1):
        for sy in (-1, 1):
            m = m - Manifold.cylinder(10 * MM, 3 * MM, 3 * MM, 16).translate((sx * 38 * MM, sy * 38 * MM, 3 * MM))
    m = _rest_on_floor(m)
    return Shape(_to_trimesh(m), decompose="vhacd", description="water-pump top cover (chapter 4)")


def pump_vane(n_blades: int = 6) -> Shape:
    """Impeller: back shroud, hub with shaft bore and curved (backward-swept) blades.

    Part frame: z up = blade side.
    """
    shroud = Manifold.cylinder(3 * MM, 30 * MM, 30 * MM, 48)
    hub = Manifold.cylinder(16 * MM, 9 * MM, 9 * MM, 32)
    bore = Manifold.cylinder(20 * MM, 3 * MM, 3 * MM, 16).translate((0, 0, -1 * MM))
    # one blade: an arc-shaped strip from r = 8 mm to r = 29 mm, 2.4 mm thick
    r = np.linspace(8 * MM, 29 * MM, 12)
    theta = 0.9 * (r - r[0]) / (r[-1] - r[0])
    half = 1.2 * MM
    inner = np.stack([r * np.cos(theta) - half * np.sin(theta) * 0, r * np.sin(theta) - half], axis=1)
    outer = np.stack([r * np.cos(theta), r * np.sin(theta) + half], axis=1)
    poly = np.concatenate([inner, outer[::-1]])
    blade = Manifold.extrude(CrossSection([poly.tolist()]), 12 * MM).translate((0, 0, 3 * MM))
    m = shroud + hub
    for i in range(n_blades):
        m = m + blade.rotate((0, 0, 360.0 * i / n_blades))
    m = m - bore
    m = _rest_on_floor(m)
    return Shape(_to_trimesh(m), decompose="vhacd", description="water-pump vane / impeller (chapter 4)")


# --- chapter 6 objects ----------------------------------------------------------------------------

CUBE_EDGE = 30.2 * MM
CYLINDER_DIAMETER = 30.2 * MM
CYLINDER_HEIGHT = 30.2 * MM       # assumption: the thesis gives only the diameter
STAIRS_L, STAIRS_W = 46.2 * MM, 20.3 * MM
STAIRS_STEP_HEIGHTS = (10 * MM, 20 * MM, 30 * MM)  # assumption: three equal steps


def cube() -> Shape:
    e = CUBE_EDGE
    m = Manifold.cube((e, e, e), center=True).translate((0, 0, e / 2))
    return Shape(_to_trimesh(m), decompose="analytic",
                 pieces=[_box_points((-e / 2, -e / 2, 0), (e / 2, e / 2, e))], powder=False,
                 description="30.2 mm cube (chapter 6)")


def cylinder(segments: int = 48) -> Shape:
    m = Manifold.cylinder(CYLINDER_HEIGHT, CYLINDER_DIAMETER / 2, CYLINDER_DIAMETER / 2, segments)
    tm = _to_trimesh(m)
    return Shape(tm, decompose="analytic", pieces=[np.asarray(tm.vertices)], powder=False,
                 description="30.2 mm diameter cylinder (chapter 6); axis along z")


def stairs() -> Shape:
    """Three-step block, L along x, W along y, steps rising towards +x."""
    n = len(STAIRS_STEP_HEIGHTS)
    step = STAIRS_L / n
    pieces = []
    m = None
    for i, h in enumerate(STAIRS_STEP_HEIGHTS):
        x0 = -STAIRS_L / 2 + i * step
        lo, hi = (x0, -STAIRS_W / 2, 0.0), (x0 + step, STAIRS_W / 2, h)
        pieces.append(_box_points(lo, hi))
        b = Manifold.cube((step, STAIRS_W, h)).translate(lo)
        m = b if m is None else m + b
    return Shape(_to_trimesh(m), decompose="analytic", pieces=pieces, powder=False,
                 description="stairs part 46.2 x 20.3 mm (chapter 6)")


SHADOW_BLOCK = (90 * MM, 90 * MM, 45 * MM)  # assumption: outer block size
SHADOW_DEPTH = 25 * MM                       # assumption: hole depth


def _shadow_box_rect(hole_l: float, hole_w: float, fits: str, kind: str) -> Shape:
    bx, by, bz = SHADOW_BLOCK
    d = SHADOW_DEPTH
    m = (Manifold.cube((bx, by, bz), center=True).translate((0, 0, bz / 2))
         - Manifold.cube((hole_l, hole_w, d + 1 * MM), center=True).translate((0, 0, bz - d / 2 + 0.5 * MM)))
    hl, hw = hole_l / 2, hole_w / 2
    zf = bz - d
    pieces = [
        _box_points((-bx / 2, -by / 2, 0), (bx / 2, by / 2, zf)),          # floor slab
        _box_points((-bx / 2, -by / 2, zf), (-hl, by / 2, bz)),            # -x wall
        _box_points((hl, -by / 2, zf), (bx / 2, by / 2, bz)),              # +x wall
        _box_points((-hl, -by / 2, zf), (hl, -hw, bz)),                    # -y wall
        _box_points((-hl, hw, zf), (hl, by / 2, bz)),                      # +y wall
    ]
    hole = Hole(fits=fits, kind=kind, size=(hole_l, hole_w), depth=d, center=(0.0, 0.0, bz))
    return Shape(_to_trimesh(m), decompose="analytic", pieces=pieces, static=True, powder=False,
                 holes=(hole,), description=f"shadow box for the {fits}: {kind} hole "
                 f"{hole_l / MM:.1f} x {hole_w / MM:.1f} mm, {d / MM:.0f} mm deep")


def _shadow_box_round(diameter: float, fits: str, n: int = 15) -> Shape:
    """Round hole: the hole is a regular n-gon whose *inscribed* circle has the hole diameter, so
    the collision pieces (one convex wedge per polygon edge) never intrude into the nominal hole.
    n = 15 wedges + the floor = 16 pieces, pybullet's limit per compound shape; the clearance at
    the flats is the nominal one, the corners add 0.35 mm."""
    bx, by, bz = SHADOW_BLOCK
    d = SHADOW_DEPTH
    zf = bz - d
    r_in = diameter / 2
    r_v = r_in / math.cos(math.pi / n)             # polygon vertex radius
    ang = [2 * math.pi * (i + 0.5) / n for i in range(n)]
    verts = [(r_v * math.cos(a), r_v * math.sin(a)) for a in ang]
    hole_poly = CrossSection([verts])
    m = (Manifold.cube((bx, by, bz), center=True).translate((0, 0, bz / 2))
         - Manifold.extrude(hole_poly, d + 1 * MM).translate((0, 0, zf)))

    def ray_to_box(a: float) -> tuple[float, float]:
        c, s = math.cos(a), math.sin(a)
        t = min((bx / 2) / abs(c) if abs(c) > 1e-12 else 1e9, (by / 2) / abs(s) if abs(s) > 1e-12 else 1e9)
        return (t * c, t * s)

    corners = [(bx / 2, by / 2), (-bx / 2, by / 2), (-bx / 2, -by / 2), (bx / 2, -by / 2)]
    pieces = [_box_points((-bx / 2, -by / 2, 0), (bx / 2, by / 2, zf))]
    for i in range(n):
        a0, a1 = ang[i], ang[(i + 1) % n] + (2 * math.pi if i == n - 1 else 0)
        pts2 = [verts[i], verts[(i + 1) % n], ray_to_box(a0), ray_to_box(a1)]
        for cx, cy in corners:
            ca = math.atan2(cy, cx) % (2 * math.pi)
            for off in (0.0, 2 * math.pi):
                if a0 < ca + off < a1:
                    pts2.append((cx, cy))
        p = np.array([[x, y, z] for (x, y) in pts2 for z in (zf, bz)])
        pieces.append(p)
    hole = Hole(fits=fits, kind="round", size=(diameter, diameter), depth=d, center=(0.0, 0.0, bz))
    return Shape(_to_trimesh(m), decompose="analytic", pieces=pieces, static=True, powder=False,
                 holes=(hole,), description=f"shadow box for the {fits}: round hole "
                 f"{diameter / MM:.1f} mm, {d / MM:.0f} mm deep")


def shadow_box_cube() -> Shape:
    return _shadow_box_rect(31.6 * MM, 31.6 * MM, "cube", "square")          # Table 6.1 / sec 6.4


def shadow_box_cube_tight() -> Shape:
    return _shadow_box_rect(30.7 * MM, 30.7 * MM, "cube", "square")          # Table 6.2


def shadow_box_cylinder() -> Shape:
    return _shadow_box_round(31.5 * MM, "cylinder")                           # sec 6.4 item 2


def shadow_box_stairs() -> Shape:
    return _shadow_box_rect(48.5 * MM, 22.3 * MM, "stairs", "rect")          # sec 6.4 item 1


BUILDERS: dict[str, Callable[[], Shape]] = {
    "insole": insole,
    "pump_base_housing": pump_base_housing,
    "pump_top_cover": pump_top_cover,
    "pump_vane": pump_vane,
    "cube": cube,
    "cylinder": cylinder,
    "stairs": stairs,
    "shadow_box_cube": shadow_box_cube,
    "shadow_box_cube_tight": shadow_box_cube_tight,
    "shadow_box_cylinder": shadow_box_cylinder,
    "shadow_box_stairs": shadow_box_stairs,
}

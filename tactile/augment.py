"""Pattern augmentation: cut a library pattern 1 mm deep into a side face of a part (manifold3d
boolean difference, as the thesis did with Blender), and write the label file.

Placement (thesis 6.2.2): centred horizontally on the side face, the top of the pattern's grid
square `edge_offset_mm` (1 mm) below the face's top edge. The face is named by its outward normal
in the part frame (`+x`, `-x`, `+y`, `-y`), the part frame has +z up. The pattern is mapped through
the frame of a tactile sensor pressed on that face (z_s into the part = -normal, y_s down = -z,
x_s = y_s x z_s), so the gel sees the library mask unmirrored.

Units: part meshes in metres (as `workpieces/`), patterns in mm; exported STL files are in mm
(printing convention).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from manifold3d import CrossSection, FillRule, Manifold

from tactile.patterns import cross2

MM = 1e-3
FACES = {"+x": (1, 0, 0), "-x": (-1, 0, 0), "+y": (0, 1, 0), "-y": (0, -1, 0)}


def _ccw(tri: np.ndarray) -> np.ndarray:
    a, b, c = tri
    return tri if cross2(b - a, c - a) > 0 else tri[::-1]


def _to_manifold(mesh: trimesh.Trimesh) -> Manifold:
    from manifold3d import Mesh

    return Manifold(Mesh(vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
                         tri_verts=np.asarray(mesh.faces, dtype=np.uint32)))


def _to_trimesh(m: Manifold) -> trimesh.Trimesh:
    mesh = m.to_mesh()
    return trimesh.Trimesh(np.asarray(mesh.vert_properties)[:, :3].astype(float),
                           np.asarray(mesh.tri_verts).astype(np.int64), process=False)
    # process=False: manifold3d output is already a valid 2-manifold; trimesh's vertex merge would
    # fuse triangles that touch at a single vertex and create a non-manifold edge.


def pattern_manifold(tri_xy_mm: np.ndarray, z0_mm: float, z1_mm: float) -> Manifold:
    """Union of the triangles (K, 3, 2 mm) extruded from z0 to z1 (mm)."""
    polys = [_ccw(np.asarray(t, dtype=float)) for t in tri_xy_mm]
    section = CrossSection(polys, FillRule.Positive)  # positive fill = union of CCW triangles
    return Manifold.extrude(section, z1_mm - z0_mm).translate((0.0, 0.0, z0_mm))


def pattern_solid(tri_xy_mm: np.ndarray, depth_mm: float = 1.0) -> trimesh.Trimesh:
    """Watertight pattern solid (mm): the triangles extruded from z = 0 to z = depth_mm."""
    return _to_trimesh(pattern_manifold(tri_xy_mm, 0.0, depth_mm))


@dataclass(frozen=True)
class Placement:
    """Where a pattern sits on a part: the sensor-aligned frame of its grid square (metres, part
    frame). A pattern point (x, y, z) mm maps to origin + (x u + y v + z w) * 1e-3."""

    face: str
    origin: tuple[float, float, float]  # grid-square corner (pattern x = y = 0) on the surface
    u: tuple[float, float, float]       # pattern +x (sensor x_s)
    v: tuple[float, float, float]       # pattern +y (sensor y_s, downwards)
    w: tuple[float, float, float]       # pattern +z (into the part, sensor z_s)

    def matrix(self) -> np.ndarray:
        """4x4 from pattern mm to part metres."""
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2] = (np.asarray(a) * MM for a in (self.u, self.v, self.w))
        m[:3, 3] = self.origin
        return m

    def to_dict(self) -> dict:
        return {"face": self.face, "origin": list(self.origin), "u": list(self.u),
                "v": list(self.v), "w": list(self.w)}

    @staticmethod
    def from_dict(d: dict) -> "Placement":
        return Placement(d["face"], tuple(d["origin"]), tuple(d["u"]), tuple(d["v"]),
                         tuple(d["w"]))

    def in_frame(self, frame_in_part: np.ndarray) -> "Placement":
        """The same placement expressed in another frame F of the part, given F's pose in the
        part frame (4x4, metres): what `part_in_gripper` needs to estimate F instead of the part
        frame (the grasp frame below)."""
        inv = np.linalg.inv(np.asarray(frame_in_part, dtype=float))
        r, t = inv[:3, :3], inv[:3, 3]
        return Placement(self.face, tuple(r @ np.asarray(self.origin) + t),
                         *(tuple(r @ np.asarray(a)) for a in (self.u, self.v, self.w)))


def grasp_frame(part: trimesh.Trimesh, pl: Placement, size_mm: float = 5.0) -> np.ndarray:
    """The frame a top grasp that reads this pattern is planned in (4x4, pose in the part frame):
    origin on the part's base (its lowest z), midway across the part along the pattern face's
    normal (the closing axis: the fingers centre the part there) and level with the pattern's
    centre along the face (the gel's centre over the pattern); x = the face's inward normal, z up.
    For a cube with its pattern on the -x face this is the part frame itself; for the stairs
    (pattern on a long side, over the tall step) it is turned 90 deg and 15.4 mm off the centre.
    The sort-and-pack behaviours' "part frame" (gel on the part's -x side) is this frame."""
    w = np.asarray(pl.w, dtype=float)               # into the part = grasp x
    x = np.array([w[0], w[1], 0.0])
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, 1.0])
    y = np.cross(z, x)
    lo, hi = part.bounds
    centre = (lo + hi) / 2
    c = pl.matrix() @ np.array([size_mm / 2, size_mm / 2, 0.0, 1.0])
    along = float(np.dot(c[:3] - centre, y))
    origin = centre + along * y
    origin[2] = lo[2]
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, origin
    return m


def placement(part: trimesh.Trimesh, face: str = "+x", size_mm: float = 5.0,
              edge_offset_mm: float = 1.0, offset_mm: float = 0.0) -> Placement:
    """Placement of a `size_mm` pattern on `face` of `part` (metres): face centre horizontally
    (shifted `offset_mm` along the pattern's x, e.g. onto the stairs' tall step), grid-square top
    `edge_offset_mm` below the top edge. The surface point is found by a ray along -normal at the
    placement height, so curved faces (the cylinder) work too."""
    if face not in FACES:
        raise ValueError(f"face must be one of {sorted(FACES)}, got {face!r}")
    n = np.asarray(FACES[face], dtype=float)
    lo, hi = part.bounds
    w = -n                                      # into the part
    v = np.array([0.0, 0.0, -1.0])              # down
    u = np.cross(v, w)                          # x_s = y_s x z_s
    centre = (lo + hi) / 2 + u * offset_mm * MM
    z_top = hi[2]
    z_mid = z_top - (edge_offset_mm + size_mm / 2) * MM
    # surface point on the face at the pattern centre (ray from outside along -n)
    start = centre.copy()
    start[2] = z_mid
    start = start + n * (np.abs(hi - lo).max() + 0.1)
    locs, _, _ = part.ray.intersects_location([start], [-n])
    if len(locs) == 0:
        raise ValueError(f"face {face} of the part has no surface at the pattern height")
    hit = locs[np.argmin(np.linalg.norm(locs - start, axis=1))]
    origin = hit - u * (size_mm / 2) * MM - v * (size_mm / 2) * MM
    return Placement(face, tuple(origin), tuple(u), tuple(v), tuple(w))


def augment(part: trimesh.Trimesh, tri_xy_mm: np.ndarray, face: str = "+x",
            size_mm: float = 5.0, depth_mm: float = 1.0, edge_offset_mm: float = 1.0,
            offset_mm: float = 0.0) -> tuple[trimesh.Trimesh, Placement]:
    """Boolean difference of a pattern into `part` (watertight, metres). Returns the augmented
    mesh and the pattern's placement. The cutter starts 0.5 mm outside the surface so that a
    curved face is cut cleanly; its depth below the tangent plane is `depth_mm`."""
    if not part.is_watertight:
        raise ValueError("part mesh is not watertight; repair it before augmentation")
    pl = placement(part, face, size_mm, edge_offset_mm, offset_mm)
    cutter = pattern_manifold(tri_xy_mm, -0.5, depth_mm).transform(pl.matrix()[:3, :])
    out = _to_manifold(part) - cutter
    result = _to_trimesh(out)
    if result.volume >= part.volume - 1e-15:
        raise ValueError("the pattern did not cut the part (check the face and the part size)")
    return result, pl


def write_labels(path: str | Path, entries: list[dict]) -> Path:
    """Label file: one entry per augmented part {pattern_id, part, stl, placement, and optionally
    grasp_frame (4x4 rows, `grasp_frame()`)}. Written atomically (a temporary file renamed), so
    a reader never sees half a file."""
    import os
    import tempfile

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps({"format": "tactile-labels/1", "labels": entries}, indent=1)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)
    return path


def read_labels(path: str | Path) -> dict[int, dict]:
    """pattern_id -> entry; a malformed file gives a ValueError naming the file and entry."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read label file: {e}") from None
    if data.get("format") != "tactile-labels/1":
        raise ValueError(f"{path}: format {data.get('format')!r}, expected 'tactile-labels/1'")
    out = {}
    for k, e in enumerate(data.get("labels", [])):
        try:
            out[int(e["pattern_id"])] = e
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"{path}: label entry {k} needs an integer 'pattern_id'") from None
    return out

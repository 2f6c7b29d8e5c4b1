"""Parts for the FCSO experiments and the flat finger (all meshes in metres).

- `bunny()`: pybullet_data's bunny.obj scaled per axis to a target box (65 x 50 x 65 mm).
- `intricate_cube()`: a 30 mm cube with three orthogonal internal channels meeting in a central
  cavity, each opening to a face through a 45-degree countersink (thesis 5.5.2 object 1).
- `l_shape()`: an L-shaped part 116 x 60 x 36 mm whose long arm carries a zig-zag edge.
- `flat_finger()`: a Robotiq Hand-E-like flat finger (plate + mounting block).
All generators build solids with manifold3d, so their output is watertight by construction.
"""
from __future__ import annotations

import os

import manifold3d as mf
import numpy as np
import trimesh

from .setops import box, to_manifold, to_trimesh

MM = 1e-3


def bunny(size_mm: tuple[float, float, float] = (65.0, 50.0, 65.0)) -> trimesh.Trimesh:
    """The Stanford bunny shipped with pybullet_data, scaled so its extents are `size_mm`.

    The mesh's axes are matched to the target by size order (its shortest axis gets the
    smallest target), then each axis is scaled to the exact extent; the result sits centred
    on the origin.
    """
    import pybullet_data  # only needed here

    path = os.path.join(pybullet_data.getDataPath(), "bunny.obj")
    mesh = trimesh.load(path, force="mesh", process=True)
    ext = mesh.extents
    target = np.sort(np.asarray(size_mm, float))[np.argsort(np.argsort(ext))] * MM
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    mesh.apply_scale(1.0)  # keep trimesh caches consistent
    mesh.vertices = mesh.vertices * (target / ext)
    if not mesh.is_volume:
        raise ValueError("bunny.obj is not a closed volume")
    return mesh


def intricate_cube(size_mm: float = 30.0, channel_mm: float = 10.0, sink_mm: float = 22.0,
                   cavity_mm: float = 18.0, sink_sides: int = 4) -> trimesh.Trimesh:
    """A cube with internal channels and a central cavity, open on every face through a
    countersink (a pyramid with `sink_sides` sides, circumscribed diameter `sink_mm` at the
    face, narrowing to `channel_mm`; 0 = a round 45-degree cone).

    A pyramidal countersink also locks the rotation about the face normal, which a round one
    leaves free. The channels do not undercut along any face normal, so a pad closing along an
    axis can enter the countersink.
    """
    s = size_mm * MM
    r_ch, r_sk = channel_mm * MM / 2, sink_mm * MM / 2
    body = mf.Manifold.cube((s, s, s), center=True)
    cut = mf.Manifold.sphere(cavity_mm * MM / 2, 64)
    sink_h = r_sk - r_ch  # 45 degrees
    for rot in ((0, 0, 0), (90, 0, 0), (0, 90, 0)):
        ch = mf.Manifold.cylinder(s + 2 * MM, r_ch, r_ch, 48, center=True)
        seg = sink_sides or 64
        top = mf.Manifold.cylinder(sink_h + 1e-4, r_ch, r_sk + 1e-4, seg).translate(
            (0, 0, s / 2 - sink_h))
        bot = mf.Manifold.cylinder(sink_h + 1e-4, r_sk + 1e-4, r_ch, seg).translate(
            (0, 0, -s / 2 - 1e-4))
        cut = cut + (ch + top + bot).rotate(rot)
    return to_trimesh(body - cut).process(validate=True)


def l_shape(length_mm: float = 116.0, width_mm: float = 60.0, height_mm: float = 36.0,
            arm_mm: float = 24.0, tooth_pitch_mm: float = 6.0, tooth_depth_mm: float = 3.0,
            zigzag_mm: tuple[float, float] = (36.0, 108.0)) -> trimesh.Trimesh:
    """An L-shaped part: a long arm (length x arm) and a short arm (arm x width) in plan,
    `height_mm` tall, with V-notches (a zig-zag edge) cut into the long arm's outer edge
    between x = zigzag_mm[0] and zigzag_mm[1]. Centred on its bounding box."""
    Lx, Wy, H, a = length_mm * MM, width_mm * MM, height_mm * MM, arm_mm * MM
    body = box(np.array([0, 0, 0]), np.array([Lx, a, H])) + box(
        np.array([0, 0, 0]), np.array([a, Wy, H]))
    p, d = tooth_pitch_mm * MM, tooth_depth_mm * MM
    x = zigzag_mm[0] * MM
    notches = []
    while x + p <= zigzag_mm[1] * MM + 1e-9:
        tri = mf.CrossSection([[(x, -1e-4), (x + p, -1e-4), (x + p / 2, d)]])
        notches.append(mf.Manifold.extrude(tri, H + 2e-4).translate((0, 0, -1e-4)))
        x += p
    if notches:
        body = body - mf.Manifold.batch_boolean(notches, mf.OpType.Add)
    mesh = to_trimesh(body).process(validate=True)
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh


def flat_finger(width_mm: float = 20.0, thickness_mm: float = 6.0, length_mm: float = 60.0,
                mount_mm: tuple[float, float] = (16.0, 12.0)) -> trimesh.Trimesh:
    """A Hand-E-like flat finger in the finger frame: inner (gripping) face on y = 0 facing -y,
    fingertip at z = 0, a mounting block (thickness x height) at the top for the carriage."""
    w, t, l = width_mm * MM, thickness_mm * MM, length_mm * MM
    mt, mh = mount_mm[0] * MM, mount_mm[1] * MM
    plate = box(np.array([-w / 2, 0, 0]), np.array([w / 2, t, l]))
    mount = box(np.array([-w / 2, 0, l - mh]), np.array([w / 2, mt, l]))
    return to_trimesh(plate + mount).process(validate=True)


def load_part(source: str, scale_to_mm: tuple[float, float, float] | None = None,
              units: str = "mm") -> trimesh.Trimesh:
    """A built-in part name (bunny, intricate_cube, l_shape) or an STL/OBJ path.

    Files are read in `units` (mm by default, as STL is usually written) and converted to metres.
    Raises ValueError with a plain message when the file is missing or not a closed volume.
    """
    builtins = {"bunny": bunny, "intricate_cube": intricate_cube, "l_shape": l_shape}
    if source in builtins:
        mesh = builtins[source](scale_to_mm) if (source == "bunny" and scale_to_mm) else builtins[source]()
        if scale_to_mm and source != "bunny":
            mesh.vertices = (mesh.vertices - mesh.bounds.mean(0)) * (
                np.asarray(scale_to_mm) * MM / mesh.extents)
        return mesh
    if not os.path.exists(source):
        raise ValueError(f"part file not found: {source}")
    try:
        mesh = trimesh.load(source, force="mesh")
    except Exception as e:  # trimesh raises many types for bad files
        raise ValueError(f"cannot read mesh {source}: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{source}: no triangles found")
    mesh.apply_scale({"mm": MM, "m": 1.0, "cm": 0.01}[units])
    if not mesh.is_volume:
        trimesh.repair.fill_holes(mesh)
        trimesh.repair.fix_normals(mesh)
    if not mesh.is_volume:
        raise ValueError(f"{source}: mesh is not a closed volume (watertight) - repair it first")
    if scale_to_mm:
        mesh.vertices = (mesh.vertices - mesh.bounds.mean(0)) * (
            np.asarray(scale_to_mm) * MM / mesh.extents)
    to_manifold(mesh)  # fail early with a clear message
    return mesh

"""Finger design (5.2.3): fuse the chosen fingerpad onto the flat finger -> print-ready STL."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import manifold3d as mf
import numpy as np
import trimesh

from .setops import box, to_manifold, to_trimesh


@dataclass
class PrintCheck:
    watertight: bool
    winding_consistent: bool
    bodies: int
    volume_mm3: float

    @property
    def ok(self) -> bool:
        return self.watertight and self.winding_consistent and self.bodies == 1 and self.volume_mm3 > 0


def fuse(pad: mf.Manifold, finger: trimesh.Trimesh, L: float, W: float,
         overlap: float = 1e-4) -> mf.Manifold:
    """Union of the pad (y in [-T, 0]) with the flat finger (gripping face on y = 0).

    A thin bridge across y = 0 makes the union one body even where the two only touch."""
    bridge = box(np.array([-L / 2, -overlap, 0.0]), np.array([L / 2, overlap, W]))
    return mf.Manifold.batch_boolean([to_manifold(finger), pad, bridge], mf.OpType.Add)


def clean_mesh(m: mf.Manifold, scale: float = 1.0) -> trimesh.Trimesh:
    """The solid as an indexed mesh the way an STL reader rebuilds it: coincident vertices merged
    and the zero-area slivers a boolean can leave removed (an STL cannot keep them apart)."""
    mesh = to_trimesh(m.set_tolerance(1e-7))  # collapse the sub-0.1 um slivers first
    mesh.apply_scale(scale)
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    return mesh


def check(m: mf.Manifold) -> PrintCheck:
    """Watertightness and body count of a solid, as a slicer would see the exported STL."""
    mesh = clean_mesh(m, 1000.0)
    return PrintCheck(bool(mesh.is_watertight), bool(mesh.is_winding_consistent),
                      len(mesh.split(only_watertight=False)), float(abs(mesh.volume)))


def write_stl(m: mf.Manifold, path: str | Path) -> PrintCheck:
    """Write the solid as a binary STL in millimetres (what printers expect); returns the check
    of the file as read back."""
    mesh = clean_mesh(m, 1000.0)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    mesh.export(str(path))
    back = trimesh.load(str(path), force="mesh")
    bodies = len(back.split(only_watertight=False))
    return PrintCheck(bool(back.is_watertight), bool(back.is_winding_consistent), bodies,
                      float(abs(back.volume)))

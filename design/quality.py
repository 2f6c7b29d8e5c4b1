"""Geometric grasp quality (5.4): RLES of the contact normals, contact area A, E = A / RLES,
Q_i = min over poses, best = argmax Q_i."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import SphericalVoronoi, cKDTree

from .sampler import PadGrid, SampleFrame, SideMap, cast, make_scene


def _fibonacci(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


def rles(normals: np.ndarray, decimals: int = 4) -> float:
    """Radius of the Largest Empty Sphere among unit normals mapped onto the unit sphere.

    The candidate centres are the spherical Voronoi vertices of the (deduplicated) points (each is
    the circumcentre of a Delaunay triangle of the sphere, i.e. of a convex-hull facet); a KD-tree
    gives each candidate's nearest point, and RLES is the largest of those (chord) distances.
    With fewer than 4 distinct normals, or coplanar ones, the Voronoi diagram is undefined and a
    dense Fibonacci lattice of candidate centres is used instead.
    """
    n = np.asarray(normals, float).reshape(-1, 3)
    n = n[np.linalg.norm(n, axis=1) > 1e-9]
    if len(n) == 0:
        return 2.0
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    pts = np.unique(np.round(n, decimals), axis=0)
    pts = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    tree = cKDTree(pts)
    centres = None
    if len(pts) >= 4:
        try:
            sv = SphericalVoronoi(pts, radius=1.0, center=np.zeros(3), threshold=1e-6)
            centres = sv.vertices
        except (ValueError, RuntimeError):  # coplanar / degenerate sets
            centres = None
    if centres is None:
        centres = _fibonacci(4000)
    d, _ = tree.query(centres)
    return float(d.max())


@dataclass
class Contact:
    """Contact of one finger's pad with the part at one planned grasp."""

    area: float           # surface area in contact [m^2]
    normals: np.ndarray   # (k,3) world-frame part normals at the contact cells
    shift: float          # how far the finger stops short (>0) or would penetrate (<0) [m]


def pad_surface(pad_mesh, grid: PadGrid, T: float) -> np.ndarray:
    """Height u of a pad's gripping surface over the pad grid (ray cast toward +y)."""
    scene = make_scene(pad_mesh)
    start = -T - 0.02
    t, _ = cast(scene, grid.points(start), np.array([0.0, 1.0, 0.0]))
    y = start + t
    return (y + T).reshape(len(grid.z), len(grid.x))


def contact(pad_u: np.ndarray, sm: SideMap, frame: SampleFrame, grid: PadGrid,
            tol: float, max_slope: float = 5.0) -> Contact:
    """Close the finger until it touches the part, then collect the cells in contact.

    gap = pad surface - part surface per cell; the finger stops at the smallest gap, and cells
    within `tol` of it touch. A cell's surface area is its projected area over |n . e_u|
    (capped at `max_slope` for walls nearly parallel to the closing axis).
    """
    m = sm.present & np.isfinite(pad_u)
    if not m.any():
        return Contact(0.0, np.zeros((0, 3)), np.inf)
    gap = pad_u - sm.height
    shift = float(gap[m].min())
    touch = m & (gap - shift <= tol)
    nrm = sm.normals[touch]
    cosang = np.abs(nrm @ frame.e_u)
    area = float(np.sum(grid.cell ** 2 / np.maximum(cosang, 1.0 / max_slope)))
    return Contact(area, nrm, shift)


def own_imprint_quality(maps: dict, frames: dict, grid: PadGrid) -> tuple[float, float, float]:
    """(E, A, RLES) of a sample pair gripped by pads carved for it alone: every cell of the part
    inside S touches. Used to rank sample pairs before combination."""
    normals, area = [], 0.0
    for s, sm in maps.items():
        cosang = np.abs(sm.normals[sm.present] @ frames[s].e_u)
        area += float(np.sum(grid.cell ** 2 / np.maximum(cosang, 0.2)))
        normals.append(sm.normals[sm.present])
    r = rles(np.vstack(normals))
    return area / r, area, r

"""Exact convex decomposition of polyhedral solids by plane cuts (collision shapes for pybullet).

pybullet simulates a moving body's mesh as a compound of convex hulls, so a fingerpad that is
meant to seat in a countersink must be given as convex pieces. An approximate decomposition
(VHACD, or an octree of hulls accepted on a *mean* gap) bridges concave corners: measured on the
FCSO cube, the octree hulls filled the countersinks so that the pads stood 4 mm deep in the part
at the designed pose and could never seat (see docs/fcso.md).

This module cuts a solid (manifold3d) recursively with the planes of its own faces until every
piece is convex to within `tol` (the deepest point of the piece's surface below its convex
hull). For a solid bounded by planes this is exact: the pieces' union is the solid. Curved
concave walls (a faceted cylinder) are cut facet by facet until the sagitta is below `tol`.

Choice of the cut: among the piece's face planes that have the piece on both sides, the `k`
largest (by face area) are tried and the one that leaves the least concavity volume
(hull volume - volume, summed over both halves) wins. This is a greedy version of the
plane-cut search of CoACD (Wei et al. 2022), without its tree search.
"""
from __future__ import annotations

import manifold3d as mf
import numpy as np
from scipy.spatial import ConvexHull


def _mesh(m: mf.Manifold) -> tuple[np.ndarray, np.ndarray]:
    me = m.to_mesh()
    return (np.asarray(me.vert_properties, float)[:, :3],
            np.asarray(me.tri_verts, np.int64))


def concavity(V: np.ndarray, F: np.ndarray) -> tuple[float, ConvexHull]:
    """Deepest point of a closed mesh's surface below its convex hull [m], and the hull.

    Tested on the vertices, the triangle centroids and the edge midpoints (a concave region of a
    triangulated surface always reaches its depth at one of them for the planar-faced solids
    that matter here)."""
    h = ConvexHull(V)
    tri = V[F]
    pts = np.vstack([V, tri.mean(1), (tri[:, 0] + tri[:, 1]) / 2, (tri[:, 1] + tri[:, 2]) / 2,
                     (tri[:, 0] + tri[:, 2]) / 2])
    depth = -(pts @ h.equations[:, :3].T + h.equations[:, 3])  # >= 0 inside every hull face
    return float(depth.min(axis=1).max()), h


def cut_planes(V: np.ndarray, F: np.ndarray, tol: float) -> list[tuple[np.ndarray, float, float]]:
    """The solid's face planes (normal, offset, face area) that have vertices more than `tol`
    on both sides, largest area first. Coplanar faces are merged (1e-3 on the normal, 1 um)."""
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    a = np.linalg.norm(n, axis=1)
    ok = a > 1e-14
    n, area, tri = n[ok] / a[ok, None], a[ok] / 2, tri[ok]
    off = np.einsum("ij,ij->i", n, tri[:, 0])
    _, inv = np.unique(np.round(np.column_stack([n * 1e3, off * 1e6])), axis=0,
                       return_inverse=True)
    inv = inv.ravel()
    total = np.bincount(inv, area)
    out = []
    for k in np.argsort(-total):
        sel = np.nonzero(inv == k)[0]
        nn = n[sel[0]]
        oo = float(np.average(off[sel], weights=area[sel]))
        s = V @ nn - oo
        if s.min() < -tol and s.max() > tol:
            out.append((nn, oo, float(total[k])))
    return out


def convex_pieces(solid: mf.Manifold, tol: float = 2e-5, k: int = 12,
                  max_pieces: int = 2000) -> list[np.ndarray]:
    """Split `solid` into convex pieces; returns each piece's hull vertices (n_i x 3).

    tol: accepted concavity per piece [m] (20 um by default, 1/5 of the contact margin).
    Raises RuntimeError beyond `max_pieces` (a solid with many curved concave walls)."""
    out: list[np.ndarray] = []
    stack = [solid]
    while stack:
        m = stack.pop()
        for c in m.decompose():
            # a cut can leave a flat, zero-volume shell whose hull would be a phantom solid
            if c.volume() < 1e-12:  # < 0.001 mm^3
                continue
            V, F = _mesh(c)
            dev, hull = concavity(V, F)
            cands = cut_planes(V, F, tol)[:k] if dev > tol else []
            if not cands:
                out.append(V[hull.vertices])
                continue
            best = None
            for nn, oo, _ in cands:
                a, b = c.split_by_plane(tuple(float(x) for x in nn), oo)
                score = sum(max(0.0, x.hull().volume() - x.volume())
                            for x in (a, b) if not x.is_empty())
                if best is None or score < best[0]:
                    best = (score, a, b)
            stack += [best[1], best[2]]
            if len(out) + len(stack) > max_pieces:
                raise RuntimeError(f"convex decomposition needs more than {max_pieces} pieces "
                                   f"(tolerance {tol * 1e3:.3f} mm)")
    return out

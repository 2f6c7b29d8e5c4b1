"""Set operators on solids (manifold3d) and the 5.3.2 volume-ratio filter.

Everything is in the *finger frame* of a sample S (see `sampler.SampleFrame`):
x across the pad (s, width L), y along the closing axis (y = 0 is the pad's back face where it
meets the flat finger, y = -T is the inner face of S that penetrates the part), z up (z = 0 is
the fingertip). The part lies on the -y side and is pushed toward +y by the closing finger.
"""
from __future__ import annotations

from dataclasses import dataclass

import manifold3d as mf
import numpy as np
import trimesh


def to_manifold(mesh: trimesh.Trimesh) -> mf.Manifold:
    """A trimesh (watertight) -> manifold3d solid. Raises ValueError when not a valid solid."""
    m = mf.Manifold(mf.Mesh(vert_properties=np.ascontiguousarray(mesh.vertices, dtype=np.float32),
                            tri_verts=np.ascontiguousarray(mesh.faces, dtype=np.uint32)))
    if m.status() != mf.Error.NoError:
        raise ValueError(f"mesh is not a closed manifold solid ({m.status()})")
    return m


def to_trimesh(m: mf.Manifold) -> trimesh.Trimesh:
    """manifold3d solid -> trimesh (vertices as float64)."""
    mesh = m.to_mesh()
    v = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    f = np.asarray(mesh.tri_verts, dtype=np.int64)
    return trimesh.Trimesh(v, f, process=False)


def box(lo: np.ndarray, hi: np.ndarray) -> mf.Manifold:
    """Axis-aligned box solid between corners lo and hi."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return mf.Manifold.cube(tuple(hi - lo)).translate(tuple(lo))


def transform(m: mf.Manifold, T: np.ndarray) -> mf.Manifold:
    """Apply a 4x4 rigid transform."""
    return m.transform(np.ascontiguousarray(np.asarray(T, float)[:3, :4], dtype=np.float32))


def sample_box(L: float, W: float, T: float) -> mf.Manifold:
    """The rectangular sample S in the finger frame."""
    return box(np.array([-L / 2, -T, 0.0]), np.array([L / 2, 0.0, W]))


EPS = 1e-5  # 10 um: cutters overhang S so that no face of S - M is coplanar with a cut


def sample_cutter(L: float, W: float, T: float) -> mf.Manifold:
    """S grown by EPS on every side but its back: intersect the part with this to get the
    solid that is subtracted from S (I_n itself is measured with the exact S)."""
    return box(np.array([-L / 2 - EPS, -T - EPS, -EPS]), np.array([L / 2 + EPS, -EPS, W + EPS]))


def volume_ratio(inter: mf.Manifold) -> float:
    """R = (V_B - V_I) / V_B with V_B the (finger-frame, axis-aligned) bounding box of I_n."""
    if inter.is_empty():
        return 0.0
    v_i = inter.volume()
    bb = np.asarray(inter.bounding_box(), float)  # (xmin, ymin, zmin, xmax, ymax, zmax)
    v_b = float(np.prod(bb[3:] - bb[:3]))
    if v_b <= 0:
        return 0.0
    return max(0.0, (v_b - v_i) / v_b)


def surface_faces(inter: mf.Manifold, L: float, W: float, T: float, tol: float = 1e-6):
    """Faces of I_n that belong to the part's surface (not to the cut faces of S).

    Returns (normals (k,3), areas (k,)) in the finger frame.
    """
    mesh = to_trimesh(inter)
    if len(mesh.faces) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    tri = mesh.triangles  # (k,3,3)
    planes = [(0, -L / 2), (0, L / 2), (1, -T), (1, 0.0), (2, 0.0), (2, W)]
    on_cut = np.zeros(len(tri), bool)
    for ax, val in planes:
        on_cut |= np.all(np.abs(tri[:, :, ax] - val) < tol, axis=1)
    keep = ~on_cut
    return mesh.face_normals[keep], mesh.area_faces[keep]


def largest_cluster_is_perpendicular(normals: np.ndarray, areas: np.ndarray,
                                     cluster_deg: float) -> bool:
    """Normal clustering for invalid R (5.3.2).

    Normals are grouped by their angle to the sample's surface normal (+y in the finger frame,
    pointing from the part to the finger); angles closer than `cluster_deg` chain into one
    cluster (1-D single linkage). True when the cluster with the most area is the one around 0
    degrees, i.e. the dominant surface is parallel to the face of S (a flat, 'bad' geometry).
    """
    if len(areas) == 0 or areas.sum() <= 0:
        return True
    ang = np.degrees(np.arccos(np.clip(normals[:, 1], -1.0, 1.0)))
    order = np.argsort(ang)
    a_sorted, w_sorted = ang[order], areas[order]
    breaks = np.nonzero(np.diff(a_sorted) > cluster_deg)[0] + 1
    groups = np.split(np.arange(len(a_sorted)), breaks)
    best = max(groups, key=lambda g: w_sorted[g].sum())
    mean_angle = float(np.average(a_sorted[best], weights=w_sorted[best]))
    return mean_angle < cluster_deg


@dataclass
class Geometry:
    """G_n: one extracted geometry (the part inside one sample) and its filter verdict."""

    inter: mf.Manifold      # I_n in the finger frame
    ratio: float            # R
    depth: float            # d_n [m] (0 for bad geometries)
    depth_raw: float        # d_n as measured, before labelling
    good: bool
    reason: str             # why it was labelled as it was
    cut: mf.Manifold | None = None  # the part inside the slightly larger cutter (for S - M)


def label_geometry(inter: mf.Manifold, heights: np.ndarray, present: np.ndarray,
                   cell_x: np.ndarray, cell_z: np.ndarray, L: float, W: float, T: float,
                   D: float, th: float, cluster_deg: float) -> Geometry:
    """Apply the 5.3.2 filter to one intersection I_n.

    heights: the part's surface height u (0..D, measured from the inner face of S toward the
    finger) on the pad grid; present: where the part lies inside S at all; cell_x/cell_z: grid
    centres (finger frame). d_n = D - (lowest surface height inside the bounding box of I_n), and
    d_n = D when the box contains an empty column (the part does not fill its own bounding box,
    the 'empty regions' of Fig. 5.7B).
    """
    R = volume_ratio(inter)
    if inter.is_empty() or not present.any():
        return Geometry(inter, R, 0.0, 0.0, False, "empty intersection")
    bb = np.asarray(inter.bounding_box(), float)
    in_bb = ((cell_x[None, :] >= bb[0]) & (cell_x[None, :] <= bb[3])
             & (cell_z[:, None] >= bb[2]) & (cell_z[:, None] <= bb[5]))
    if not in_bb.any():
        in_bb = present
    if np.any(in_bb & ~present):
        d = D
    else:
        d = float(D - heights[in_bb].min())
    d = float(np.clip(d, 0.0, D))
    if R < th:
        return Geometry(inter, R, 0.0, d, False, f"R={R:.3f} < th")
    if d >= D - 1e-9:
        n, a = surface_faces(inter, L, W, T)
        if largest_cluster_is_perpendicular(n, a, cluster_deg):
            return Geometry(inter, R, 0.0, d, False, "d_n = D and dominant normals face S (flat)")
        return Geometry(inter, R, d, d, True, "d_n = D, normals varied")
    if d <= 1e-9:
        return Geometry(inter, R, 0.0, d, False, "d_n = 0")
    return Geometry(inter, R, d, d, True, "R >= th")


def fingerpad(geoms: list[Geometry], L: float, W: float, T: float, D: float,
              K: float) -> tuple[mf.Manifold, float]:
    """P = S - (union of good I_n [+ flat block B]) for one finger; returns (P, d_B).

    Cases of 5.3.2: only good -> S - M_N; only bad -> flat pad T - D thick (B fills u < D);
    mixed -> B with d_B = min(d_n) * K joins the union. The flat face of B lies d_B below the
    deepest point of the geometries (u = D - d_B from the inner face), so that the shallowest
    good geometry (relief d_min < d_B) survives whole and the bad poses get a flat seat.
    """
    S = sample_box(L, W, T)
    good = [g for g in geoms if g.good]
    bad = [g for g in geoms if not g.good]
    parts = [getattr(g, "cut", None) or g.inter for g in good]
    d_b = 0.0
    if bad:
        d_b = min(g.depth for g in good) * K if good else 0.0
        face = D - d_b  # height of B's face above the inner face of S
        if face > 1e-9:
            parts.append(box(np.array([-L / 2 - EPS, -T - EPS, -EPS]),
                             np.array([L / 2 + EPS, -T + face, W + EPS])))
    if not parts:
        return S, d_b
    M = mf.Manifold.batch_boolean(parts, mf.OpType.Add) if len(parts) > 1 else parts[0]
    return S - M, d_b

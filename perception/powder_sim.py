"""Artificial powder on CAD meshes (thesis section 4.3).

Two generators, both: Poisson-disk sample the surface -> move every sample outwards -> Poisson
surface reconstruction of the moved points.

- naive (4.3.1): every sample moves along its normal by U[max(0, p*D - 5 mm), p*D], where D is the
  sum of the bounding-box dimensions and p the powder fraction (0..1).
- enhanced (4.3.2): a ray from every sample P along its outward normal meets the convex hull at Q
  (Moller-Trumbore ray/triangle test, trimesh's implementation). Concave samples (|PQ| > tol) move
  to E = P + (f + k) |PQ| n, with f the enlarging factor and k ~ U[0, k_max] a per-sample random
  term so that equal f still gives unique models; samples on the hull get a small half-normal push.
  f = 1 fills the concavities up to the hull.

Units are those of the input mesh; the 5 mm of the naive method and the small hull push are given
in metres and scaled when the mesh is in millimetres (detected from its size, see `_unit_scale`).
Open3D does the reconstruction (its Poisson reconstruction is the reference
implementation of Kazhdan's method; writing our own would be slower and worse); trimesh does the
hull and ray casting.
"""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

METHODS = ("naive", "enhanced")
NAIVE_BAND_M = 0.005        # width of the naive push interval (thesis: 5 mm)
HULL_PUSH_SIGMA_M = 0.0008  # enhanced: half-normal push on convex (hull) points
HULL_TOL_FRACTION = 0.004   # |PQ| below this fraction of D counts as "P on the hull"
K_MAX = 0.05                # enhanced: k ~ U[0, K_MAX]


@dataclass
class PowderResult:
    vertices: np.ndarray      # (V, 3)
    faces: np.ndarray         # (F, 3)
    points: np.ndarray        # moved sample points (N, 3)
    displacement: np.ndarray  # per-sample push length (N,)
    method: str
    amount: float             # p (naive) or f (enhanced)
    seed: int


def _unit_scale(extent: np.ndarray) -> float:
    """1.0 for meshes in metres, 1000.0 for meshes in millimetres (parts here are < 2 m)."""
    return 1000.0 if float(np.max(extent)) > 2.0 else 1.0


def _sample(vertices: np.ndarray, faces: np.ndarray, n_points: int, seed: int):
    """Poisson-disk (minimum-distance rejection) samples with the normals of their triangles.

    trimesh's `sample_surface_even` keeps the face index of each sample, so normals are exact;
    Open3D's Poisson-disk sampler was tried first and returned normals of the wrong faces near
    edges. Normals are made outward-consistent by `fix_normals` on watertight meshes.
    """
    import trimesh

    tm = trimesh.Trimesh(vertices, faces, process=True)
    if tm.is_watertight:
        tm.fix_normals()
    pts, fidx = trimesh.sample.sample_surface_even(tm, int(n_points), seed=int(seed))
    return np.asarray(pts, dtype=float), np.asarray(tm.face_normals[fidx], dtype=float)


def naive_displacement(n: int, p: float, D: float, band: float, rng: np.random.Generator) -> np.ndarray:
    """Push lengths U[max(0, p*D - band), p*D] for n samples (section 4.3.1 step 3-4)."""
    hi = p * D
    lo = max(0.0, hi - band)
    return rng.uniform(lo, hi, size=n)


def hull_distances(points: np.ndarray, normals: np.ndarray, vertices: np.ndarray,
                   faces: np.ndarray) -> np.ndarray:
    """|PQ|: distance along the outward normal from every P to the convex hull (0 if on it)."""
    import trimesh
    from trimesh.ray.ray_triangle import RayMeshIntersector

    hull = trimesh.Trimesh(vertices, faces, process=True).convex_hull
    D = float(np.sum(hull.extents))
    eps = 1e-5 * D
    # Start the ray a hair inside so samples lying on the hull hit it at ~0 distance.
    origins = points - eps * normals
    ray = RayMeshIntersector(hull)
    loc, idx_ray, _ = ray.intersects_location(origins, normals, multiple_hits=False)
    dist = np.zeros(len(points))
    if len(idx_ray):
        d = np.einsum("ij,ij->i", loc - origins[idx_ray], normals[idx_ray]) - eps
        dist[idx_ray] = np.clip(d, 0.0, None)
    return dist


def enhanced_displacement(pq: np.ndarray, f: float, D: float, scale: float,
                          rng: np.random.Generator) -> np.ndarray:
    """Push lengths (f + k)|PQ| on concave samples, half-normal on hull samples (4.3.2 steps 4-5)."""
    tol = HULL_TOL_FRACTION * D
    k = rng.uniform(0.0, K_MAX, size=len(pq))
    hull_push = np.abs(rng.normal(0.0, HULL_PUSH_SIGMA_M * scale, size=len(pq)))
    return np.where(pq > tol, (f + k) * pq, hull_push)


def _poisson(points: np.ndarray, normals: np.ndarray, depth: int, bbox_min: np.ndarray,
             bbox_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
    density = np.asarray(density)
    # Poisson closes the surface far from the samples with low-density sheets: drop them.
    mesh.remove_vertices_by_mask(density < np.quantile(density, 0.03))
    mesh = mesh.crop(o3d.geometry.AxisAlignedBoundingBox(bbox_min, bbox_max))
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    return np.asarray(mesh.vertices).copy(), np.asarray(mesh.triangles).copy()


def powder_mesh(vertices: np.ndarray, faces: np.ndarray, method: str, amount: float, seed: int = 0,
                n_points: int = 6000, poisson_depth: int = 8) -> PowderResult:
    """Powder a triangle mesh. `amount` is p (naive, 0..1) or f (enhanced, 0..1)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not 0.0 <= amount <= 1.0:
        raise ValueError(f"amount (p or f) must be in [0, 1], got {amount}")
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    rng = np.random.default_rng(seed)
    extent = vertices.max(0) - vertices.min(0)
    D = float(np.sum(extent))
    scale = _unit_scale(extent)
    pts, nrm = _sample(vertices, faces, n_points, seed)
    if method == "naive":
        disp = naive_displacement(len(pts), amount, D, NAIVE_BAND_M * scale, rng)
    else:
        pq = hull_distances(pts, nrm, vertices, faces)
        disp = enhanced_displacement(pq, amount, D, scale, rng)
    moved = pts + disp[:, None] * nrm
    margin = 0.02 * D
    v, f = _poisson(moved, nrm, poisson_depth, moved.min(0) - margin, moved.max(0) + margin)
    return PowderResult(v, f, moved, disp, method, float(amount), int(seed))


def powder_stl(in_path: str | Path, out_path: str | Path, method: str, amount: float, seed: int = 0,
               preview: str | Path | None = None, n_points: int = 6000) -> PowderResult:
    """Read an STL, powder it, write the powdered STL (and optionally a preview PNG)."""
    import trimesh

    in_path = Path(in_path)
    if not in_path.is_file():
        raise FileNotFoundError(f"{in_path}: no such mesh file")
    tm = trimesh.load_mesh(in_path, force="mesh")
    if len(tm.faces) == 0:
        raise ValueError(f"{in_path}: mesh has no triangles")
    res = powder_mesh(tm.vertices, tm.faces, method, amount, seed, n_points=n_points)
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(res.vertices, res.faces, process=False).export(out_path)
    if preview is not None:
        save_preview(tm.vertices, tm.faces, res, preview, title=f"{in_path.stem}: {method} {amount:g}")
    return res


def save_preview(v0: np.ndarray, f0: np.ndarray, res: PowderResult, path: str | Path,
                 title: str = "") -> None:
    """Side-by-side shaded views of the CAD mesh and the powdered mesh."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(8, 4), dpi=90)
    lo = np.minimum(v0.min(0), res.vertices.min(0) if len(res.vertices) else v0.min(0))
    hi = np.maximum(v0.max(0), res.vertices.max(0) if len(res.vertices) else v0.max(0))
    for i, (v, f, name) in enumerate([(v0, f0, "CAD"), (res.vertices, res.faces, "powdered")]):
        ax = fig.add_subplot(1, 2, i + 1, projection="3d")
        if len(f) > 6000:  # keep the preview cheap: quadric decimation keeps the surface closed
            v, f = _decimate(v, f, 6000)
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
        shade = 0.35 + 0.65 * np.clip(n @ np.array([0.3, -0.5, 0.8]) / 1.0, 0, 1)
        col = np.c_[shade, shade, shade, np.ones_like(shade)]
        ax.add_collection3d(Poly3DCollection(tri, facecolors=col, edgecolor="none"))
        ax.set_xlim(lo[0], hi[0]); ax.set_ylim(lo[1], hi[1]); ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(np.maximum(hi - lo, 1e-6))
        ax.set_title(name); ax.set_axis_off()
    fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def _decimate(v: np.ndarray, f: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    m = m.simplify_quadric_decimation(target_number_of_triangles=n)
    return np.asarray(m.vertices), np.asarray(m.triangles)


def add_subcommand(subparsers) -> None:
    """`cell powder IN.stl --method naive|enhanced --amount P_OR_F --seed S -o OUT.stl`."""
    p = subparsers.add_parser("powder", help="add artificial powder to an STL (thesis 4.3)")
    p.add_argument("input", help="input STL")
    p.add_argument("--method", choices=METHODS, default="enhanced")
    p.add_argument("--amount", type=float, required=True,
                   help="powder fraction p (naive, e.g. 0.05) or enlarging factor f (enhanced, e.g. 0.3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--points", type=int, default=6000, help="Poisson-disk samples")
    p.add_argument("-o", "--output", required=True, help="output STL")
    p.add_argument("--preview", help="preview PNG (default: OUTPUT with .png)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    preview = args.preview or str(Path(args.output).with_suffix(".png"))
    try:
        res = powder_stl(args.input, args.output, args.method, args.amount, args.seed, preview,
                         n_points=args.points)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}")
        return 2
    print(f"{args.output}: {len(res.faces)} triangles, mean push {res.displacement.mean():.4g}, "
          f"preview {preview}")
    return 0

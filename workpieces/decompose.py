"""Convex decomposition of concave parts with pybullet's VHACD (run once, results cached)."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh


def vhacd_pieces(mesh: trimesh.Trimesh, stem: Path, resolution: int = 200_000,
                 max_hulls: int = 16) -> list[trimesh.Trimesh]:
    """Decompose `mesh` with VHACD; return one convex Trimesh per hull.

    pybullet writes all hulls into one OBJ; we split it into separate convex pieces so the caller
    can build a compound shape (one `createCollisionShapeArray` entry per piece) and so each piece
    is convex by construction (we re-hull it; VHACD's output is already convex up to round-off).
    """
    import pybullet as p

    src = Path(str(stem) + "_in.obj")
    out = Path(str(stem) + "_out.obj")
    log = Path(str(stem) + "_log.txt")
    src.write_text(mesh.export(file_type="obj"))
    # VHACD prints to stdout through C; silence it by redirecting fd 1 for the call
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as devnull:
            os.dup2(devnull.fileno(), 1)
            p.vhacd(str(src), str(out), str(log), resolution=resolution,
                    maxNumVerticesPerCH=64, concavity=0.002, planeDownsampling=4,
                    convexhullDownsampling=4, pca=0, mode=0, convexhullApproximation=1)
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    loaded = trimesh.load(str(out), force="mesh", process=False)
    parts = loaded.split(only_watertight=False)
    hulls = [trimesh.convex.convex_hull(part.vertices) for part in parts if len(part.vertices) >= 4]
    hulls = [h for h in hulls if h.volume > 1e-10]
    hulls.sort(key=lambda h: -h.volume)
    # pybullet keeps at most 16 children per compound shape: merge the smallest hulls into
    # their nearest neighbours' hulls until 16 remain (each merge is again convex: the hull of both)
    while len(hulls) > max_hulls:
        small = hulls.pop()
        c = small.centroid
        k = min(range(len(hulls)), key=lambda i: np.linalg.norm(hulls[i].centroid - c))
        hulls[k] = trimesh.convex.convex_hull(np.vstack([hulls[k].vertices, small.vertices]))
    hulls.sort(key=lambda h: -h.volume)
    if not hulls:
        raise RuntimeError(f"VHACD produced no hulls for {src}")
    src.unlink(missing_ok=True)
    return hulls

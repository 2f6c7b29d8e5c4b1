"""Pattern library generator (thesis section 6.2.2, eqs 6.2 and 6.3).

A pattern is a set of triangles of a Delaunay triangulation of a square grid made by staggered-row
sampling. Triangles are placed by simulated annealing (linear multiplicative cooling
T_k = T0 / (1 + a k)) towards a target connectivity: N triangles are drawn at random (N in
[n_min, n_max]), the target is a random integer in [N - 2, N], and the connectivity is the size of
the largest group of selected triangles joined through shared edges (breadth-first search).
A candidate joins the library only if the library's minimum dispersion stays above alpha, where the
dispersion of two patterns is the log-Hu-moment distance of eq 6.2:

    d(P_i, P_j) = sum_m |H_m,i - H_m,j| / |H_m,i|,   H = -sign(h) log10 |h|

Pattern coordinates (mm): x to the right, y downwards, z into the part, as seen by a tactile sensor
pressed on the part (the sensor frame of `tactile.gelsight_sim`); the pattern's grid square is
[0, size_mm]^2 and its cut goes from z = 0 (part surface) to z = depth_mm into the part. A library
mask is therefore exactly what the sensor sees, no mirroring.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import cv2
import numpy as np
from scipy.spatial import Delaunay


@dataclass(frozen=True)
class PatternParams:
    """Library generation settings; the defaults are the thesis's (section 6.2.2)."""

    n_min: int = 10            # fewest triangles per pattern
    n_max: int = 20            # most triangles per pattern
    grid: int = 4              # grid cells per side (4 x 4)
    alpha: float = 0.1         # minimum dispersion of the library (eq 6.3)
    size: int = 1095           # number of patterns
    size_mm: float = 5.0       # side of the pattern's grid square
    depth_mm: float = 1.0      # depth of the cut into the part
    t0: float = 2.0            # initial annealing temperature (cost units: triangles)
    cooling: float = 0.05      # a in T_k = T0 / (1 + a k)
    max_iters: int = 4000      # annealing steps per pattern before giving up on it
    max_candidates: int = 200_000  # bound on candidates tried for the whole library
    raster_px: int = 128       # mask resolution used for the Hu moments and the mask images

    def validate(self) -> None:
        if not (1 <= self.n_min <= self.n_max):
            raise ValueError(f"need 1 <= n_min <= n_max, got n_min={self.n_min} n_max={self.n_max}")
        if self.grid < 2:
            raise ValueError(f"grid must be >= 2 cells per side, got {self.grid}")
        if self.size < 1:
            raise ValueError(f"library size must be >= 1, got {self.size}")
        if self.alpha < 0:
            raise ValueError(f"alpha must be >= 0, got {self.alpha}")
        n_tri = len(staggered_grid(self.grid, self.size_mm).triangles)
        if self.n_max > n_tri:
            raise ValueError(f"n_max={self.n_max} exceeds the {n_tri} triangles of a {self.grid}x"
                             f"{self.grid} grid")


@dataclass(frozen=True)
class Grid:
    """Delaunay triangulation of the staggered grid: points (mm), triangles, edge neighbours."""

    points: np.ndarray        # (P, 2) mm
    triangles: np.ndarray     # (T, 3) point indices
    neighbours: tuple[tuple[int, ...], ...]  # per triangle, triangles sharing an edge

    def triangle_xy(self, idx: Iterable[int]) -> np.ndarray:
        """(K, 3, 2) vertex coordinates (mm) of the given triangles."""
        return self.points[self.triangles[np.asarray(list(idx), dtype=int)]]


def cross2(a: np.ndarray, b: np.ndarray) -> float:
    """z component of the cross product of two 2-D vectors."""
    return float(a[0] * b[1] - a[1] * b[0])


def staggered_grid(cells: int = 4, size_mm: float = 5.0) -> Grid:
    """Staggered-row sampling of a square: rows of points, every other row shifted by half a cell
    (with the square's edge points kept so the grid fills the square), then Delaunay."""
    pts = []
    for j in range(cells + 1):
        if j % 2 == 0:
            xs = np.arange(cells + 1, dtype=float)
        else:
            xs = np.concatenate([[0.0], np.arange(cells, dtype=float) + 0.5, [float(cells)]])
        pts += [(x, float(j)) for x in xs]
    points = np.asarray(pts) * (size_mm / cells)
    tri = Delaunay(points)
    # drop slivers a degenerate triangulation could leave on the straight borders
    keep = []
    for t in tri.simplices:
        a, b, c = points[t]
        if abs(cross2(b - a, c - a)) > 1e-9:
            keep.append(t)
    triangles = np.asarray(keep, dtype=int)
    edge_owner: dict[tuple[int, int], list[int]] = {}
    for k, t in enumerate(triangles):
        for e in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0])):
            edge_owner.setdefault(tuple(sorted(e)), []).append(k)
    nbrs: list[set[int]] = [set() for _ in triangles]
    for owners in edge_owner.values():
        for a in owners:
            for b in owners:
                if a != b:
                    nbrs[a].add(b)
    return Grid(points, triangles, tuple(tuple(sorted(s)) for s in nbrs))


def connectivity(selected: Iterable[int], neighbours: tuple[tuple[int, ...], ...]) -> int:
    """Size of the largest edge-connected group of selected triangles (breadth-first search)."""
    sel = set(selected)
    best = 0
    seen: set[int] = set()
    for start in sel:
        if start in seen:
            continue
        queue = [start]
        seen.add(start)
        size = 0
        while queue:
            t = queue.pop()
            size += 1
            for n in neighbours[t]:
                if n in sel and n not in seen:
                    seen.add(n)
                    queue.append(n)
        best = max(best, size)
    return best


def anneal(grid: Grid, n: int, target: int, rng: np.random.Generator, t0: float = 2.0,
           cooling: float = 0.05, max_iters: int = 4000) -> list[int] | None:
    """Simulated annealing of the placement of `n` triangles towards connectivity `target`.

    Move: swap one selected triangle for an unselected one. Cost: |connectivity - target|.
    Cooling: linear multiplicative, T_k = t0 / (1 + cooling * k). Returns the sorted triangle
    indices once the cost reaches 0, or None if `max_iters` steps did not get there.
    """
    n_tri = len(grid.triangles)
    state = list(rng.choice(n_tri, size=n, replace=False))
    cost = abs(connectivity(state, grid.neighbours) - target)
    for k in range(max_iters):
        if cost == 0:
            return sorted(int(s) for s in state)
        temp = t0 / (1.0 + cooling * k)
        i = int(rng.integers(n))
        sel = set(state)
        free = [t for t in range(n_tri) if t not in sel]
        j = free[int(rng.integers(len(free)))]
        cand = state.copy()
        cand[i] = j
        c_cost = abs(connectivity(cand, grid.neighbours) - target)
        delta = c_cost - cost
        if delta <= 0 or rng.random() < math.exp(-delta / max(temp, 1e-9)):
            state, cost = cand, c_cost
    return sorted(int(s) for s in state) if cost == 0 else None


def rasterise(tri_xy: np.ndarray, mm_per_pixel: float, shape: tuple[int, int],
              origin_mm: tuple[float, float] = (0.0, 0.0), angle_rad: float = 0.0,
              centre_mm: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Fill triangles (K, 3, 2 in mm) into a uint8 mask (0/255) of `shape` (rows, cols).

    A point p (mm) is first rotated by `angle_rad` about `centre_mm` (image convention: x right,
    y down), then drawn at pixel ((p - origin_mm) / mm_per_pixel) with pixel centres at integers.
    """
    mask = np.zeros(shape, dtype=np.uint8)
    pts = np.asarray(tri_xy, dtype=float).reshape(-1, 2)
    if angle_rad:
        c, s = math.cos(angle_rad), math.sin(angle_rad)
        rel = pts - np.asarray(centre_mm)
        pts = np.stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]], 1) + centre_mm
    pix = (pts - np.asarray(origin_mm)) / mm_per_pixel
    shift = 4  # sub-pixel vertex precision for fillPoly
    fixed = np.round(pix * (1 << shift)).astype(np.int32).reshape(-1, 3, 2)
    cv2.fillPoly(mask, list(fixed), 255, lineType=cv2.LINE_8, shift=shift)
    return mask


def log_hu(mask: np.ndarray) -> np.ndarray:
    """The 7 log-transformed Hu moments H = -sign(h) log10|h| of a binary mask."""
    h = cv2.HuMoments(cv2.moments((mask > 0).astype(np.uint8), binaryImage=True)).ravel()
    sign = np.where(h < 0, -1.0, 1.0)
    return -sign * np.log10(np.maximum(np.abs(h), 1e-30))


def dispersion(h_i: np.ndarray, h_lib: np.ndarray) -> np.ndarray:
    """Eq 6.2 from one pattern's log Hu moments `h_i` (7,) to each row of `h_lib` (K, 7)."""
    h_lib = np.atleast_2d(h_lib)
    return np.sum(np.abs(h_i[None, :] - h_lib) / np.maximum(np.abs(h_i[None, :]), 1e-12), axis=1)


@dataclass
class PatternLibrary:
    """A generated library: the grid, each pattern's triangles, their log Hu moments."""

    params: PatternParams
    seed: int
    grid: Grid
    patterns: list[tuple[int, ...]]
    hu: np.ndarray                       # (K, 7)
    generation_time_s: float = 0.0
    candidates_tried: int = 0
    _cloud_cache: dict = field(default_factory=dict, repr=False)

    def __len__(self) -> int:
        return len(self.patterns)

    def triangles_mm(self, i: int) -> np.ndarray:
        """(K, 3, 2) triangle vertices of pattern `i` in pattern coordinates (mm)."""
        return self.grid.triangle_xy(self.patterns[i])

    def mask(self, i: int, px: int | None = None) -> np.ndarray:
        """Mask image (uint8 0/255) of pattern `i` over its grid square, `px` x `px` pixels."""
        px = px or self.params.raster_px
        return rasterise(self.triangles_mm(i), self.params.size_mm / px, (px, px))

    def min_dispersion(self) -> float:
        """delta(S) of eq 6.3 over all ordered pairs (inf for fewer than two patterns)."""
        if len(self) < 2:
            return math.inf
        best = math.inf
        for k in range(len(self)):
            d = dispersion(self.hu[k], np.delete(self.hu, k, axis=0))
            best = min(best, float(d.min()))
        return best

    # --- geometry outputs ------------------------------------------------------------------------
    def solid(self, i: int):
        """Watertight trimesh (mm) of pattern `i`: its triangles extruded from z = 0 to depth_mm."""
        from tactile.augment import pattern_solid

        return pattern_solid(self.triangles_mm(i), self.params.depth_mm)

    def point_cloud(self, i: int, voxel_mm: float = 0.1) -> np.ndarray:
        """Voxelised point cloud (M, 3) mm of pattern `i`'s solid, as the thesis: the STL mesh is
        subdivided to edges <= voxel_mm (trimesh) and voxel-downsampled (Open3D)."""
        key = (i, voxel_mm)
        if key not in self._cloud_cache:
            import open3d as o3d
            import trimesh

            mesh = self.solid(i)
            v, _ = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=voxel_mm)
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(v, dtype=float)))
            pc = pc.voxel_down_sample(voxel_mm)
            self._cloud_cache[key] = np.asarray(pc.points)
            if len(self._cloud_cache) > 64:  # bounded cache
                self._cloud_cache.pop(next(iter(self._cloud_cache)))
        return self._cloud_cache[key]

    # --- persistence -----------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the library index (JSON: params, seed, grid, patterns, Hu moments)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = {
            "format": "tactile-pattern-library/1",
            "params": asdict(self.params),
            "seed": self.seed,
            "generation_time_s": self.generation_time_s,
            "candidates_tried": self.candidates_tried,
            "grid_points_mm": self.grid.points.round(9).tolist(),
            "grid_triangles": self.grid.triangles.tolist(),
            "patterns": [list(p) for p in self.patterns],
            "hu": self.hu.tolist(),
        }
        path.write_text(json.dumps(data))
        return path

    @staticmethod
    def load(path: str | Path) -> "PatternLibrary":
        """Read a library written by `save`; a malformed file gives a ValueError naming it."""
        path = Path(path)
        try:
            data = json.loads(path.read_text())
            if data.get("format") != "tactile-pattern-library/1":
                raise ValueError(f"format is {data.get('format')!r}, expected "
                                 "'tactile-pattern-library/1'")
            params = PatternParams(**data["params"])
            grid = staggered_grid(params.grid, params.size_mm)
            if not np.allclose(grid.points, np.asarray(data["grid_points_mm"]), atol=1e-6) or \
                    grid.triangles.tolist() != data["grid_triangles"]:
                raise ValueError("grid in the file differs from the one these params produce")
            pats = [tuple(int(t) for t in p) for p in data["patterns"]]
            hu = np.asarray(data["hu"], dtype=float).reshape(len(pats), 7)
        except (OSError, KeyError, TypeError, json.JSONDecodeError, ValueError) as e:
            raise ValueError(f"{path}: not a readable pattern library: {e}") from None
        return PatternLibrary(params, int(data["seed"]), grid, pats, hu,
                              float(data.get("generation_time_s", 0.0)),
                              int(data.get("candidates_tried", 0)))


def generate(params: PatternParams = PatternParams(), seed: int = 0,
             progress: Callable[[int], None] | None = None) -> PatternLibrary:
    """Generate a library of `params.size` patterns, deterministic for `seed`.

    `progress(k)` is called each time a pattern is accepted (for a progress bar). Raises
    RuntimeError if `max_candidates` candidates could not fill the library (alpha too strict for
    the grid).
    """
    params.validate()
    t_start = time.perf_counter()
    rng = np.random.default_rng(seed)
    grid = staggered_grid(params.grid, params.size_mm)
    mm_pp = params.size_mm / params.raster_px
    patterns: list[tuple[int, ...]] = []
    seen: set[tuple[int, ...]] = set()
    hu = np.zeros((params.size, 7))
    tried = 0
    while len(patterns) < params.size:
        if tried >= params.max_candidates:
            raise RuntimeError(
                f"only {len(patterns)} of {params.size} patterns after {tried} candidates: "
                f"alpha={params.alpha} is too strict for a {params.grid}x{params.grid} grid")
        tried += 1
        n = int(rng.integers(params.n_min, params.n_max + 1))
        target = int(rng.integers(max(1, n - 2), n + 1))
        sel = anneal(grid, n, target, rng, params.t0, params.cooling, params.max_iters)
        if sel is None:
            continue
        key = tuple(sel)
        if key in seen:
            continue
        seen.add(key)
        h = log_hu(rasterise(grid.triangle_xy(sel), mm_pp, (params.raster_px, params.raster_px)))
        k = len(patterns)
        if k:
            # eq 6.3: the library's minimum dispersion must stay above alpha; d is not symmetric
            # (it divides by the first pattern's moments), so both orders are checked.
            d_fwd = dispersion(h, hu[:k])
            d_bwd = np.sum(np.abs(hu[:k] - h) / np.maximum(np.abs(hu[:k]), 1e-12), axis=1)
            if min(d_fwd.min(), d_bwd.min()) <= params.alpha:
                continue
        hu[k] = h
        patterns.append(key)
        if progress is not None:
            progress(k + 1)
    return PatternLibrary(params, seed, grid, patterns, hu, time.perf_counter() - t_start, tried)

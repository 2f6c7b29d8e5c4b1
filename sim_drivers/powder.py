"""Powder layer on a part and its removal by brushing (Preston's law). No pybullet in here.

Model
-----
* The part's surface is split into cells (`surface_cells`): faces grouped by a voxel of their
  centroid and by their dominant normal direction, so the top and bottom of a thin insole fall in
  different cells. Each cell has a centroid, unit normal and area in the part frame, a side
  ("top" when the normal's part-frame z >= 0, else "bottom") and an occlusion value in [0, 1]
  (fraction of hemisphere rays from the cell that hit the part itself: 0 on open convex faces,
  high in pockets, heel cup, between vanes).
* Caked powder (`seed_powder`): areal mass  sigma_i ~ (1 + concave_gain * occlusion_i) * exp(noise_i)
  where noise is Gaussian, spatially smoothed over `correlation_m`, seeded; scaled to a total.
  For the insole the caked total is drawn in [45, 50] g (thesis Table 3.1 / issue 4), so the powder
  is 23-28 g on a 22 g part. Other parts get the insole's mean areal density times their area.
* Removal (`PowderLayer.apply_preston`): per cell, Preston's law on areal mass
      d(sigma_i)/dt = -k * p_i * v_i        (kg m^-2 s^-1; p in Pa, v in m/s; k in kg/J)
  i.e. removed mass dm_i = k p_i v_i A_i dt, never more than what the cell holds. ONE coefficient k
  (`PRESTON_K`), calibrated by `calibrate_preston` (see docs/scene.md).
* Brush contact (`winkler_contact`): the bristle bed is a Winkler foundation: a cell facing the
  brush and below the bristle-tip plane by delta_i carries pressure proportional to delta_i; the
  pressures are scaled so that they sum to the measured normal force (from the physics contacts).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

# Calibrated Preston coefficient (kg of powder per joule of normal-force x sliding distance).
# Produced by `python -m sim_drivers.powder --calibrate` (bench/results/powder_calibration.json);
# see docs/scene.md for the brushing conditions and the thesis figure it is fitted to.
PRESTON_K = 6.158e-4

# Brushing conditions used for the calibration: what the decaking tree's Brush leaf uses by
# default (the thesis gives 20 s per side, a spiral then a rectangle; forces "by trial and error").
# Change them together with the tree's defaults and re-run the calibration.
CALIBRATION_BRUSHING = {
    # defaults of behaviors/decaking.py Brush and trees/brush_side.yaml
    "normal_force_n": 6.0,
    "speed_m_s": 0.08,
    "time_per_side_s": 20.0,          # thesis: brushing time limited to 20 s per side
    "spiral_max_radius_m": 0.04,
    "spiral_pitch_m": 0.01,
    "rect_width_m": 0.08,
    "rect_height_m": 0.04,
    "spiral_fraction": 0.6,           # share of the side's time on the spiral, then the rectangle
    "winkler_stiffness_pa_m": 2.0e5,  # bristle bed (BED_STIFFNESS_PA_M)
}
# Bristle bed stiffness (Pa per m of bristle deflection): 6 N on an insole sole sinks it ~3 mm, and
# the sim cell's brush contact uses the same bed (sim_drivers/scene.py PowderCfg.contact_model).
BED_STIFFNESS_PA_M = 2.0e5
THESIS_REMOVED_FRACTION = 0.42     # Table 3.2: robot removed 42.0 +- 24.4 % of the powder
INSOLE_CAKED_RANGE_KG = (0.045, 0.050)


# --- cells ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SurfaceCells:
    """Cells of a part surface, in the part frame."""

    centroids: np.ndarray   # (N, 3) m
    normals: np.ndarray     # (N, 3) unit
    areas: np.ndarray       # (N,) m^2
    occlusion: np.ndarray   # (N,) in [0, 1]

    @property
    def n(self) -> int:
        return len(self.areas)

    @property
    def top(self) -> np.ndarray:
        top = self.__dict__.get("_top")
        if top is None:   # the cells never change: computed once (apply_preston asks at 50 Hz)
            top = self.__dict__["_top"] = self.normals[:, 2] >= 0.0
        return top

    def to_npz(self, path: Path) -> None:
        np.savez(path, centroids=self.centroids, normals=self.normals, areas=self.areas,
                 occlusion=self.occlusion)

    @staticmethod
    def from_npz(path: Path) -> "SurfaceCells":
        d = np.load(path)
        return SurfaceCells(d["centroids"], d["normals"], d["areas"], d["occlusion"])


def surface_cells(vertices: np.ndarray, faces: np.ndarray, cell_size: float = 0.012,
                  occlusion_rays: int = 24, seed: int = 0,
                  ray_hits: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None
                  ) -> SurfaceCells:
    """Group mesh faces into cells of about `cell_size` and compute per-cell occlusion.

    `ray_hits(origins, dirs) -> bool[n]` tests whether rays hit the part (trimesh by default).
    """
    v = np.asarray(vertices, float)
    f = np.asarray(faces, np.int64)
    tri = v[f]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(cross, axis=1)
    ok = area2 > 1e-14
    tri, cross, area2 = tri[ok], cross[ok], area2[ok]
    n = cross / area2[:, None]
    a = area2 / 2
    c = tri.mean(axis=1)
    axis = np.argmax(np.abs(n), axis=1)
    sign = np.sign(n[np.arange(len(n)), axis]).astype(int)
    vox = np.floor(c / cell_size).astype(np.int64)
    keys = np.column_stack([vox, axis, sign])
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    m = inv.max() + 1
    areas = np.bincount(inv, weights=a, minlength=m)
    cent = np.stack([np.bincount(inv, weights=a * c[:, k], minlength=m) for k in range(3)], 1) / areas[:, None]
    nsum = np.stack([np.bincount(inv, weights=a * n[:, k], minlength=m) for k in range(3)], 1)
    nrm = nsum / np.maximum(np.linalg.norm(nsum, axis=1, keepdims=True), 1e-12)
    keep = areas > 1e-8   # drop slivers
    cent, nrm, areas = cent[keep], nrm[keep], areas[keep]

    if ray_hits is None:
        def ray_hits(o: np.ndarray, d: np.ndarray) -> np.ndarray:
            return rays_hit_mesh(o, d, v, f)

    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(occlusion_rays, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    origins, ds, owner = [], [], []
    for i in range(len(areas)):
        d = dirs * np.sign(dirs @ nrm[i])[:, None]          # flip into the cell's hemisphere
        d = d[(d @ nrm[i]) > 0.05]
        origins.append(np.repeat(cent[i][None] + nrm[i] * 1e-4, len(d), axis=0))
        ds.append(d)
        owner.append(np.full(len(d), i))
    o, d, w = np.concatenate(origins), np.concatenate(ds), np.concatenate(owner)
    hits = np.asarray(ray_hits(o, d), bool)
    occ = np.bincount(w, weights=hits.astype(float), minlength=len(areas)) / np.maximum(
        np.bincount(w, minlength=len(areas)), 1)
    return SurfaceCells(cent, nrm, areas, occ)


def rays_hit_mesh(origins: np.ndarray, dirs: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                  chunk: int = 256, eps: float = 1e-9) -> np.ndarray:
    """Vectorised Moller-Trumbore: does each ray (t > 0) hit any triangle? (numpy, no BVH; the
    trimesh fallback without embree was ~50x slower here.)"""
    tri = np.asarray(vertices, float)[np.asarray(faces, np.int64)]
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    out = np.zeros(len(origins), bool)
    for s in range(0, len(origins), chunk):
        o = origins[s:s + chunk, None, :]
        d = dirs[s:s + chunk, None, :]
        pv = np.cross(d, e2[None])
        det = np.sum(e1[None] * pv, axis=2)
        ok = np.abs(det) > eps
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = o - v0[None]
        u = np.sum(tv * pv, axis=2) * inv
        qv = np.cross(tv, e1[None])
        w = np.sum(d * qv, axis=2) * inv
        t = np.sum(e2[None] * qv, axis=2) * inv
        hit = ok & (u >= 0) & (w >= 0) & (u + w <= 1) & (t > 1e-6)
        out[s:s + chunk] = hit.any(axis=1)
    return out


# --- powder layer ---------------------------------------------------------------------------------

def seed_powder(cells: SurfaceCells, total_kg: float, rng: np.random.Generator,
                concave_gain: float = 2.0, sigma: float = 0.45, correlation_m: float = 0.03
                ) -> np.ndarray:
    """Caked powder mass per cell (kg), summing to `total_kg`; more where occlusion is high."""
    noise = rng.normal(size=cells.n)
    if cells.n > 1 and correlation_m > 0:
        # spatially correlated variation: Gaussian-weighted average of neighbours' noise
        d2 = np.sum((cells.centroids[:, None, :] - cells.centroids[None, :, :]) ** 2, axis=2)
        w = np.exp(-d2 / (2 * correlation_m ** 2))
        noise = (w @ noise) / np.sqrt(np.sum(w ** 2, axis=1))
    dens = (1.0 + concave_gain * cells.occlusion) * np.exp(sigma * noise)
    mass = dens * cells.areas
    return mass * (total_kg / mass.sum())


@dataclass
class PowderLayer:
    """Powder mass per cell on one part, with removal bookkeeping."""

    cells: SurfaceCells
    mass: np.ndarray                 # (N,) kg, current
    clean_mass_kg: float
    initial: np.ndarray = field(init=False)
    removed_by_side: dict = field(init=False)

    def __post_init__(self) -> None:
        self.mass = np.asarray(self.mass, float).copy()
        self.initial = self.mass.copy()
        self.removed_by_side = {"top": 0.0, "bottom": 0.0}

    @property
    def powder_kg(self) -> float:
        return float(self.mass.sum())

    @property
    def part_mass_kg(self) -> float:
        """Clean part plus the powder it still carries."""
        return self.clean_mass_kg + self.powder_kg

    def side_mass(self, side: str) -> float:
        sel = self.cells.top if side == "top" else ~self.cells.top
        return float(self.mass[sel].sum())

    def apply_preston(self, idx: np.ndarray, pressure: np.ndarray, speed: np.ndarray, dt: float,
                      k: float = PRESTON_K) -> float:
        """Remove k * p * v * A * dt from cells `idx` (clipped at what they hold); return kg removed."""
        idx = np.asarray(idx, np.int64)
        if idx.size == 0 or dt <= 0:
            return 0.0
        want = k * np.asarray(pressure, float) * np.asarray(speed, float) * self.cells.areas[idx] * dt
        take = np.minimum(np.maximum(want, 0.0), self.mass[idx])
        self.mass[idx] -= take
        top = self.cells.top[idx]
        self.removed_by_side["top"] += float(take[top].sum())
        self.removed_by_side["bottom"] += float(take[~top].sum())
        return float(take.sum())

    def report(self) -> dict:
        """Masses in grams, as the thesis reports them (Tables 3.1 / 3.2)."""
        before = self.clean_mass_kg + float(self.initial.sum())
        removed = float(self.initial.sum() - self.mass.sum())
        top = self.cells.top
        return {
            "clean_mass_g": 1e3 * self.clean_mass_kg,
            "mass_before_g": 1e3 * before,
            "mass_after_g": 1e3 * self.part_mass_kg,
            "powder_before_g": 1e3 * float(self.initial.sum()),
            "powder_after_g": 1e3 * self.powder_kg,
            "powder_removed_g": 1e3 * removed,
            "powder_removed_pct": 100.0 * removed / max(float(self.initial.sum()), 1e-12),
            "removed_top_g": 1e3 * self.removed_by_side["top"],
            "removed_bottom_g": 1e3 * self.removed_by_side["bottom"],
            "powder_top_before_g": 1e3 * float(self.initial[top].sum()),
            "powder_bottom_before_g": 1e3 * float(self.initial[~top].sum()),
        }


# --- brush contact --------------------------------------------------------------------------------

def winkler_contact(points_w: np.ndarray, normals_w: np.ndarray, areas: np.ndarray,
                    tip_z: float, rect_lo: Sequence[float], rect_hi: Sequence[float],
                    normal_force: float | None = None, stiffness_pa_m: float | None = None,
                    margin: float = 0.0, facing_cos: float = 0.3
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Cells pressed into a horizontal bristle bed (tips at `tip_z`, area [rect_lo, rect_hi] in XY).

    Returns (indices, pressures in Pa). A cell is in contact when it faces down (normal z <
    -facing_cos), lies over the bed and is below the tip plane (+ `margin`, which absorbs the
    difference between the collision hulls and the surface cells). Pressure is proportional to the
    bristle deflection; with `normal_force` given the pressures are scaled to sum to it (the physics
    engine's contact force), else `stiffness_pa_m` * deflection.
    """
    z = points_w[:, 2]
    inside = ((points_w[:, 0] >= rect_lo[0]) & (points_w[:, 0] <= rect_hi[0])
              & (points_w[:, 1] >= rect_lo[1]) & (points_w[:, 1] <= rect_hi[1]))
    delta = tip_z + margin - z
    sel = inside & (normals_w[:, 2] < -facing_cos) & (delta > 0)
    idx = np.nonzero(sel)[0]
    if idx.size == 0:
        return idx, np.zeros(0)
    d = delta[idx]
    if normal_force is not None:
        support = float(np.sum(d * areas[idx]))
        p = normal_force * d / max(support, 1e-12)
    else:
        p = float(stiffness_pa_m) * d
    return idx, p


def settle_on_bed(points: np.ndarray, normals: np.ndarray, areas: np.ndarray, force: float,
                  stiffness_pa_m: float, lo: Sequence[float], hi: Sequence[float],
                  facing_cos: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Kinematic calibration helper: press a rigid part vertically into a Winkler bed until it
    carries `force`; return (indices, pressures). The bed force is piecewise linear in the tip
    height, so it is solved exactly over the cells sorted by height."""
    inside = ((points[:, 0] >= lo[0]) & (points[:, 0] <= hi[0]) & (points[:, 1] >= lo[1])
              & (points[:, 1] <= hi[1]) & (normals[:, 2] < -facing_cos))
    cand = np.nonzero(inside)[0]
    if cand.size == 0:
        return cand, np.zeros(0)
    order = cand[np.argsort(points[cand, 2])]
    z, a = points[order, 2], areas[order]
    ca, cza = np.cumsum(a), np.cumsum(z * a)
    # with the lowest m cells engaged: F = k * (tip * A_m - sum z A) -> tip_m
    tip = (force / stiffness_pa_m + cza) / ca
    nxt = np.append(z[1:], np.inf)
    m = int(np.argmax(tip <= nxt))       # first m whose tip stays below the next cell
    t = tip[m]
    idx = order[:m + 1]
    pr = stiffness_pa_m * np.maximum(t - points[idx, 2], 0.0)
    return idx, pr


# --- calibration ----------------------------------------------------------------------------------

def _brush_side_kinematic(layer: PowderLayer, side: str, k: float, cond: dict, dt: float = 0.05,
                          brush_half: tuple[float, float] = (0.15, 0.10)) -> None:
    """Brush one side of a part over a flat bed following the tree's spiral + rectangle paths at
    constant speed and normal force (part flat, path in the part's XY)."""
    from planning.brush_paths import rectangle_path, spiral_path

    cells = layer.cells
    pts, nrm = cells.centroids.copy(), cells.normals.copy()
    if side == "top":          # flipped: rotate 180 deg about the part's x axis
        pts[:, 1:] *= -1
        nrm[:, 1:] *= -1
    pts[:, :2] -= pts[:, :2].mean(axis=0)
    v = cond["speed_m_s"]
    t_side = cond["time_per_side_s"]
    t_sp = t_side * cond["spiral_fraction"]
    sp = spiral_path((0, 0), cond["spiral_max_radius_m"], cond["spiral_pitch_m"], v, t_sp)
    rc = rectangle_path((0, 0), cond["rect_width_m"], cond["rect_height_m"], 0.0, v, t_side - t_sp)
    path = np.vstack([sp, rc])
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s_total = min(float(seg.sum()), v * t_side)
    n_steps = int(round(t_side / dt))
    s_samples = np.linspace(0, s_total, n_steps)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    xs = np.interp(s_samples, cum, path[:, 0])
    ys = np.interp(s_samples, cum, path[:, 1])
    lo, hi = (-brush_half[0], -brush_half[1]), (brush_half[0], brush_half[1])
    for x, y in zip(xs, ys):
        p = pts + [x, y, 0.0]
        idx, pr = settle_on_bed(p, nrm, cells.areas, cond["normal_force_n"],
                                cond["winkler_stiffness_pa_m"], lo, hi)
        layer.apply_preston(idx, pr, np.full(idx.size, v), dt, k)


def kinematic_removal(k: float, seeds: Sequence[int], cond: dict | None = None) -> list[dict]:
    """Reports for insoles (one per seed) brushed 'bottom' then 'top' with coefficient k."""
    cond = dict(CALIBRATION_BRUSHING if cond is None else cond)
    out = []
    for s in seeds:
        layer = insole_layer(np.random.default_rng(s))
        _brush_side_kinematic(layer, "bottom", k, cond)
        _brush_side_kinematic(layer, "top", k, cond)
        out.append(layer.report())
    return out


def calibrate_preston(seeds: Sequence[int] = tuple(range(8)), target: float = THESIS_REMOVED_FRACTION,
                      cond: dict | None = None, iters: int = 14) -> dict:
    """Bisect k (log scale) so the mean removed fraction over `seeds` matches `target`."""
    lo, hi = 1e-6, 1e-1
    for _ in range(iters):
        mid = math.sqrt(lo * hi)
        mean = float(np.mean([r["powder_removed_pct"] for r in kinematic_removal(mid, seeds, cond)])) / 100
        if mean < target:
            lo = mid
        else:
            hi = mid
    k = math.sqrt(lo * hi)
    reps = kinematic_removal(k, seeds, cond)
    pct = np.array([r["powder_removed_pct"] for r in reps])
    return {"preston_k_kg_per_j": k, "target_removed_fraction": target,
            "removed_pct_mean": float(pct.mean()), "removed_pct_sd": float(pct.std(ddof=1)),
            "seeds": list(seeds), "conditions": dict(CALIBRATION_BRUSHING if cond is None else cond),
            "per_part": reps}


# --- per part -------------------------------------------------------------------------------------

_CELLS: dict[str, SurfaceCells] = {}


def cells_for(name: str, cell_size: float = 0.012) -> SurfaceCells:
    """Surface cells of a workpiece (cached on disk next to its mesh)."""
    key = f"{name}@{cell_size}"
    if key in _CELLS:
        return _CELLS[key]
    import workpieces

    model = workpieces.get(name)
    path = model.mesh_path.with_name(f"{name}_cells_{int(cell_size * 1e4)}.npz")
    if path.exists():
        cells = SurfaceCells.from_npz(path)
    else:
        import trimesh   # only to make the cells (trimesh takes ~0.3 s to import)

        mesh = trimesh.load(model.mesh_path, force="mesh")
        cells = surface_cells(mesh.vertices, mesh.faces, cell_size,
                              ray_hits=_bullet_ray_hits(model.mesh_path))
        tmp = path.with_name(path.stem + f".{id(cells)}.tmp.npz")
        cells.to_npz(tmp)
        tmp.replace(path)
    _CELLS[key] = cells
    return cells


def _bullet_ray_hits(mesh_path: Path) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Ray test against the part as a concave triangle mesh in a private pybullet client
    (BVH-accelerated; the only pybullet use in this module, for the one-off cell generation)."""
    def hits(o: np.ndarray, d: np.ndarray) -> np.ndarray:
        import pybullet as p

        cid = p.connect(p.DIRECT)
        try:
            col = p.createCollisionShape(p.GEOM_MESH, fileName=str(mesh_path),
                                         flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=cid)
            p.createMultiBody(0, col, physicsClientId=cid)
            out = np.zeros(len(o), bool)
            for s in range(0, len(o), 4000):
                res = p.rayTestBatch([tuple(x) for x in o[s:s + 4000]],
                                     [tuple(x) for x in o[s:s + 4000] + 0.5 * d[s:s + 4000]],
                                     physicsClientId=cid)
                out[s:s + 4000] = [r[0] >= 0 for r in res]
            return out
        finally:
            p.disconnect(cid)
    return hits


def caked_powder_kg(name: str, rng: np.random.Generator) -> float:
    """Powder mass a freshly unpacked part carries (insole: total 45-50 g, Table 3.1)."""
    import workpieces

    model = workpieces.get(name)
    ins = workpieces.get("insole")
    mean_insole_powder = float(np.mean(INSOLE_CAKED_RANGE_KG)) - ins.mass_kg
    if name == "insole":
        return float(rng.uniform(*INSOLE_CAKED_RANGE_KG)) - model.mass_kg
    areal = mean_insole_powder / ins.surface_area_m2
    return float(areal * model.surface_area_m2 * rng.uniform(0.9, 1.1))


def layer_for(name: str, rng: np.random.Generator) -> PowderLayer:
    """A seeded caked powder layer for a workpiece."""
    import workpieces

    cells = cells_for(name)
    total = caked_powder_kg(name, rng)
    return PowderLayer(cells, seed_powder(cells, total, rng), workpieces.get(name).mass_kg)


def insole_layer(rng: np.random.Generator) -> PowderLayer:
    return layer_for("insole", rng)


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(description="Preston coefficient calibration for the powder model")
    ap.add_argument("--calibrate", action="store_true")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--out", default="bench/results/powder_calibration.json")
    a = ap.parse_args(argv)
    if not a.calibrate:
        ap.print_help()
        return 0
    res = calibrate_preston(tuple(range(a.seeds)))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))
    print(f"k = {res['preston_k_kg_per_j']:.4g} kg/J  removed {res['removed_pct_mean']:.1f} "
          f"+- {res['removed_pct_sd']:.1f} % (target {100 * res['target_removed_fraction']:.0f} %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The FCSO chain of Fig. 5.2: stable poses -> grasp sampler -> fingerpads with set operators ->
geometric grasp quality -> finger design. `run(cfg)` returns everything the CLI reports."""
from __future__ import annotations

import itertools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import manifold3d as mf
import numpy as np
import trimesh

from . import fuse as fuse_mod
from .config import Config
from .parts import flat_finger, load_part, MM
from .quality import contact, own_imprint_quality, pad_surface, rles
from .sampler import PadGrid, SamplePair, SamplerSettings, make_scene, sample_pose
from .setops import Geometry, fingerpad, label_geometry, sample_box, sample_cutter, to_manifold, to_trimesh, transform
from .stable_poses import StablePose, select_poses, stable_poses

MAX_CANDIDATES = 20000


class FCSOError(Exception):
    """A design that cannot be produced (no feasible grasp, too many candidates, ...)."""


@dataclass
class PoseRun:
    key: str                 # "part#pose"
    part: str
    pose: StablePose
    pairs: list[SamplePair]  # all feasible pairs
    kept: list[SamplePair]   # the N_s pairs that enter the combination
    stats: dict
    geoms: dict = field(default_factory=dict)  # (k, side) -> Geometry


@dataclass
class Candidate:
    i: int
    choice: tuple            # kept-pair index per pose
    rles: list
    area: list               # [m^2] per pose, both fingers
    E: list                  # [mm^2] per pose
    Q: float                 # [mm^2]
    d_b: dict                # side -> d_B [m]


@dataclass
class Result:
    cfg: Config
    poses: list[PoseRun]
    candidates: list[Candidate]
    best: Candidate
    pads: dict               # side -> Manifold (of the best)
    fingers: dict            # side -> Manifold (fused)
    checks: dict             # side -> PrintCheck
    runtime_s: float
    timings: dict
    grid: PadGrid
    files: dict = field(default_factory=dict)

    @property
    def n_candidates(self) -> int:
        return len(self.candidates)


def settings(cfg: Config) -> SamplerSettings:
    s, g, f = cfg.sample, cfg.gripper, cfg.feasibility
    return SamplerSettings(
        L=s.length_mm * MM, W=s.width_mm * MM, T=s.thickness_mm * MM, D=s.penetration_mm * MM,
        stride=s.stride_mm * MM, opening=g.opening_mm * MM,
        min_contact_area=f.min_contact_area_mm2 * MM ** 2,
        table_clearance=f.table_clearance_mm * MM, approach_clearance=f.approach_clearance_mm * MM,
        finger_length=g.finger_length_mm * MM,
        closing_axes=tuple({"x": 0, "y": 1}[a] for a in s.closing_axes),
        slide_axes=tuple(s.slide_axes), grid=cfg.quality.grid_mm * MM)


def _overlap(a: SamplePair, b: SamplePair, L: float, W: float) -> float:
    if a.axis != b.axis:
        return 0.0
    da = max(0.0, L - abs(a.a0 - b.a0))
    dz = max(0.0, W - abs(a.z0 - b.z0))
    return da * dz / (L * W)


def _keep(pairs: list[SamplePair], grid: PadGrid, n_max: int | None, overlap_max: float,
          L: float, W: float) -> list[SamplePair]:
    """Rank pairs by the quality of a pad carved for them alone; keep the best non-overlapping."""
    scored = sorted(pairs, key=lambda p: -own_imprint_quality(p.maps, p.frames, grid)[0])
    kept: list[SamplePair] = []
    for p in scored:
        if n_max is not None and len(kept) >= n_max:
            break
        if all(_overlap(p, q, L, W) <= overlap_max for q in kept):
            kept.append(p)
    return kept


def run(cfg: Config, progress: Callable[[str], None] = lambda s: None,
        write: bool = True) -> Result:
    """Run the whole pipeline; writes STLs, the table and renders to cfg.output.dir if `write`."""
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    st = settings(cfg)
    grid = PadGrid.make(st.L, st.W, st.grid)
    fl = cfg.filter
    poses: list[PoseRun] = []

    # 1-2. stable poses and grasp sampling
    for part in cfg.parts:
        src = part.source
        if src not in ("bunny", "intricate_cube", "l_shape"):
            src = cfg.resolve(src)
        try:
            mesh = load_part(src, part.scale_to_mm)
        except ValueError as e:
            raise FCSOError(f"part {part.name!r}: {e}") from None
        all_poses = stable_poses(mesh, part.poses.min_probability)
        try:
            chosen = select_poses(all_poses, part.poses.count if part.poses.indices is None else None,
                                  part.poses.indices, part.poses.seed)
        except ValueError as e:
            raise FCSOError(f"part {part.name!r}: {e}") from None
        progress(f"[poses] {part.name}: {len(all_poses)} stable poses, planning for "
                 f"{[p.index for p in chosen]}")
        for sp in chosen:
            key = f"{part.name}#{sp.index}"
            scene = make_scene(sp.mesh)
            pairs, stats = sample_pose(sp.mesh, key, st, scene)
            kept = _keep(pairs, grid, cfg.search.max_pairs_per_pose, cfg.search.overlap_max,
                         st.L, st.W)
            for k, p in enumerate(kept):
                p.label = f"{key}:{chr(ord('A') + k) if k < 26 else k}"
            progress(f"[sampler] {key}: {stats['windows']} windows, {len(pairs)} feasible, "
                     f"kept N_s = {len(kept)} (rejected: contact {stats['contact']}, table "
                     f"{stats['table']}, collision {stats['collision']}, opening {stats['opening']}, "
                     f"palm {stats['palm']})")
            if not kept:
                raise FCSOError(f"{key}: no feasible grasp (windows {stats}); try a smaller "
                                f"sample, a smaller stride or another pose")
            poses.append(PoseRun(key, part.name, sp, pairs, kept, stats))
    timings["sampling_s"] = time.perf_counter() - t0

    # 3. set operators: I_n per kept pair and finger, with the 5.3.2 labels
    t1 = time.perf_counter()
    S = sample_box(st.L, st.W, st.T)
    S_cut = sample_cutter(st.L, st.W, st.T)
    for pr in poses:
        obj = to_manifold(pr.pose.mesh)
        for k, p in enumerate(pr.kept):
            for side in (-1, 1):
                fr = p.frames[side]
                obj_f = transform(obj, fr.world_to_finger())
                inter = obj_f ^ S
                sm = p.maps[side]
                g = pr.geoms[(k, side)] = label_geometry(
                    inter, np.clip(sm.height, 0.0, st.D), sm.present, grid.x, grid.z,
                    st.L, st.W, st.T, st.D, fl.volume_ratio_threshold, fl.normal_cluster_deg)
                g.cut = obj_f ^ S_cut
    n_good = sum(g.good for pr in poses for g in pr.geoms.values())
    progress(f"[setops] {sum(len(pr.geoms) for pr in poses)} intersections, {n_good} good")
    timings["intersections_s"] = time.perf_counter() - t1

    # 4. every combination (one pair per pose) -> pads -> quality
    t2 = time.perf_counter()
    sizes = [len(pr.kept) for pr in poses]
    C = int(np.prod(sizes))
    if C > MAX_CANDIDATES:
        raise FCSOError(f"C = {' * '.join(map(str, sizes))} = {C} candidates is too many "
                        f"(max {MAX_CANDIDATES}); lower search.max_pairs_per_pose")
    progress(f"[combine] C = {' * '.join(map(str, sizes))} = {C} candidate fingerpads")
    tol = cfg.quality.contact_tolerance_mm * MM
    pad_cache: dict = {}
    cands: list[Candidate] = []
    for i, choice in enumerate(itertools.product(*[range(n) for n in sizes]), start=1):
        per_pose_normals = [[] for _ in poses]
        per_pose_area = [0.0 for _ in poses]
        d_b = {}
        for side in (-1, 1):
            ck = (side, choice)
            if ck not in pad_cache:
                geoms = [pr.geoms[(choice[m], side)] for m, pr in enumerate(poses)]
                P, db = fingerpad(geoms, st.L, st.W, st.T, st.D, fl.block_factor)
                pad_cache[ck] = (P, db, pad_surface(to_trimesh(P), grid, st.T))
            P, db, pad_u = pad_cache[ck]
            d_b[side] = db
            for m, pr in enumerate(poses):
                p = pr.kept[choice[m]]
                c = contact(pad_u, p.maps[side], p.frames[side], grid, tol)
                per_pose_area[m] += c.area
                per_pose_normals[m].append(c.normals)
        R = [rles(np.vstack(n)) for n in per_pose_normals]
        E = [a / MM ** 2 / r for a, r in zip(per_pose_area, R)]
        cands.append(Candidate(i, choice, R, per_pose_area, E, float(min(E)), d_b))
        if i % max(1, C // 10) == 0 or i == C:
            progress(f"[quality] {i}/{C} evaluated, best Q so far "
                     f"{max(c.Q for c in cands):.1f} mm^2")
    best = max(cands, key=lambda c: c.Q)
    timings["combine_quality_s"] = time.perf_counter() - t2

    # 5. finger design
    t3 = time.perf_counter()
    g = cfg.gripper
    if g.finger_stl:
        finger = load_part(cfg.resolve(g.finger_stl))
    else:
        finger = flat_finger(g.finger_width_mm, g.finger_thickness_mm, g.finger_length_mm)
    pads = {s: pad_cache[(s, best.choice)][0] for s in (-1, 1)}
    fingers = {s: fuse_mod.fuse(pads[s], finger, st.L, st.W) for s in (-1, 1)}
    checks = {s: fuse_mod.check(fingers[s]) for s in (-1, 1)}
    timings["fuse_s"] = time.perf_counter() - t3
    res = Result(cfg, poses, cands, best, pads, fingers, checks, 0.0, timings, grid)
    res.runtime_s = time.perf_counter() - t0
    progress(f"[design] best i = {best.i} with Q = {best.Q:.1f} mm^2 "
             f"({', '.join(poses[m].kept[k].label for m, k in enumerate(best.choice))}); "
             f"fingers watertight: {all(c.ok for c in checks.values())}")
    if write:
        write_outputs(res, progress)
    return res


def table_rows(res: Result) -> list[dict]:
    """Table 5.1 as rows: per candidate i, RLES, A [mm^2] and E per pose, and Q."""
    rows = []
    for c in res.candidates:
        row = {"i": c.i, "pairs": [res.poses[m].kept[k].label for m, k in enumerate(c.choice)]}
        for m, pr in enumerate(res.poses):
            row[f"rles[{pr.key}]"] = round(c.rles[m], 4)
            row[f"A_mm2[{pr.key}]"] = round(c.area[m] / MM ** 2, 1)
            row[f"E[{pr.key}]"] = round(c.E[m], 1)
        row["Q"] = round(c.Q, 1)
        rows.append(row)
    return rows


def table_text(res: Result) -> str:
    """A fixed-width text table like Table 5.1."""
    keys = [pr.key for pr in res.poses]
    cols = ["i"] + [f"RLES {k}" for k in keys] + [f"A {k}" for k in keys] + \
           [f"E {k}" for k in keys] + ["Q_i"]
    w = max(10, max(len(c) for c in cols) + 1)
    lines = ["".join(c.rjust(w) for c in cols)]
    for c in res.candidates:
        vals = [str(c.i)] + [f"{r:.4f}" for r in c.rles] + [f"{a / MM ** 2:.1f}" for a in c.area] \
            + [f"{e:.1f}" for e in c.E] + [f"{c.Q:.1f}"]
        mark = "  <- best" if c is res.best else ""
        lines.append("".join(v.rjust(w) for v in vals) + mark)
    lines.append(f"A in mm^2 (both fingers), E = A / RLES in mm^2, Q_i = min over poses. "
                 f"C = {len(res.candidates)}.")
    return "\n".join(lines)


def summary(res: Result) -> dict:
    """JSON-ready description of the run."""
    return {
        "candidates": res.n_candidates,
        "best": {"i": res.best.i, "Q_mm2": res.best.Q,
                 "pairs": [res.poses[m].kept[k].label for m, k in enumerate(res.best.choice)],
                 "d_B_mm": {str(s): v / MM for s, v in res.best.d_b.items()}},
        "runtime_s": res.runtime_s, "timings_s": res.timings,
        "poses": [{"key": pr.key, "probability": pr.pose.probability,
                   "windows": pr.stats["windows"], "feasible": len(pr.pairs),
                   "N_s": len(pr.kept), "rejected": {k: v for k, v in pr.stats.items()
                                                     if k != "windows"},
                   "pairs": [{"label": p.label, "axis": "xy"[p.axis], "a0_mm": p.a0 / MM,
                              "z0_mm": p.z0 / MM, "width_mm": p.width / MM,
                              "geometries": {str(s): {"R": pr.geoms[(k, s)].ratio,
                                                      "d_mm": pr.geoms[(k, s)].depth_raw / MM,
                                                      "good": pr.geoms[(k, s)].good,
                                                      "why": pr.geoms[(k, s)].reason}
                                             for s in (-1, 1)}}
                             for k, p in enumerate(pr.kept)]} for pr in res.poses],
        "print_checks": {("left" if s < 0 else "right"): vars(c) | {"ok": c.ok}
                         for s, c in res.checks.items()},
        "table": table_rows(res),
        "files": res.files,
    }


def write_outputs(res: Result, progress: Callable[[str], None] = lambda s: None) -> None:
    """STLs of both fused fingers and pads, the table (txt + json) and the renders."""
    out = Path(res.cfg.resolve(res.cfg.output.dir)) if not Path(res.cfg.output.dir).is_absolute() \
        else Path(res.cfg.output.dir)
    out.mkdir(parents=True, exist_ok=True)
    for s, name in ((-1, "left"), (1, "right")):
        chk = fuse_mod.write_stl(res.fingers[s], out / f"finger_{name}.stl")
        fuse_mod.write_stl(res.pads[s], out / f"pad_{name}.stl")
        res.files[f"finger_{name}"] = str(out / f"finger_{name}.stl")
        if not chk.ok:
            progress(f"[warning] finger_{name}.stl failed the print check: {chk}")
    (out / "table.txt").write_text(table_text(res) + "\n")
    res.files["table_txt"] = str(out / "table.txt")
    if res.cfg.output.renders:
        from . import render
        res.files.update(render.render_all(res, out))
    res.files["summary_json"] = str(out / "fcso.json")
    (out / "fcso.json").write_text(json.dumps(summary(res), indent=2, default=float))
    progress(f"[output] wrote {len(res.files)} files to {out}")

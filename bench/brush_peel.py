"""Brush-peel rig: does a held insole stay on the cup while it is brushed, by where it is held?

One insole lies alone in the origin bin of the simulated decaking cell. The rig (this bench; it
may read the simulator's truth, the behaviours never do) sets the pick point at a chosen distance
from the part's centre of mass along its long axis, then the decaking behaviours run: Pick, then
Brush side 1 for `--brush-time` s. Per trial: whether the part was still on the cup at the end,
how often the suction overload rule let go for an instant (the cup re-seals at once while the
bristles press the part into it: `drops`), the brushing force used, and the powder removed. A
pile's outcomes are chaotic (bench/decaking_seeds.py); this isolates the peel mechanism.

    python bench/brush_peel.py            # offsets -90 -60 60 90 mm, tilts 0 and 3 deg, seeds 1 2
    python bench/brush_peel.py --offsets 0 60 --variants plain levelled --pick-tilts 0

Variants: plain (tool straight down, no force cap), levelled (Brush turns the tool so the part's
plane is level: `level_part`), capped (levelled + `max_peel_moment` 0.18 N m).
Figures to bench/results/brush_peel.json.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from cell.behavior import BehaviorParams, behavior, param  # noqa: E402
from cell.demo import CELL  # noqa: E402
from behaviors.common import ProcessBehaviour  # noqa: E402
from cell.behavior import Port  # noqa: E402
from py_trees.common import Status  # noqa: E402
from drivers.interfaces import Vacuum  # noqa: E402
from perception.localize import PartCandidate  # noqa: E402

RESULTS: dict = {}

VARIANTS = {
    "plain": {"level_part": False, "max_peel_moment": 0.0},
    "levelled": {"level_part": True, "max_peel_moment": 0.0},
    "capped": {"level_part": True, "max_peel_moment": 0.18},
}


def _world(node):
    return node.device("vacuum").world


class RigTargetParams(BehaviorParams):
    offset_mm: float = param(0.0, ge=-150, le=150, doc="pick point from the COM along the long axis")
    tilt_deg: float = param(0.0, ge=-15, le=15,
                            doc="approach this far off the surface normal, about the part's short "
                                "axis (the part then hangs tilted in the cup, as after a pick on a "
                                "curved patch or a part leaning in the pile)")


@behavior("RigTarget")
class RigTarget(ProcessBehaviour):
    """Bench only: the pick target from the simulator's truth (pick point `offset_mm` from the
    lone part's centre of mass along its long axis, on its top surface)."""

    Params = RigTargetParams
    ports = {"target": Port.output(PartCandidate, "the rig's pick target")}
    devices = {"vacuum": Vacuum}

    def process(self):
        import pybullet as p

        yield from self.sleep(0.5)
        w = _world(self)
        part = next(iter(w.scene.parts.values()))
        pos, orn = p.getBasePositionAndOrientation(part.body, physicsClientId=w.client)
        R = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        axis = R[:, 0] - (R[:, 0] @ [0, 0, 1.0]) * np.array([0, 0, 1.0])
        axis /= np.linalg.norm(axis)
        up = R[:, 2] if R[2, 2] > 0 else -R[:, 2]
        centre = np.asarray(pos[:2]) + self.params.offset_mm / 1000.0 * axis[:2]
        side = np.array([-axis[1], axis[0]])
        best = None  # the flattest cup disc near that point (as Localize looks for one)
        for along in (-0.005, 0.0, 0.005):
            for across in np.arange(-0.02, 0.0201, 0.005):
                c = centre + along * axis[:2] + across * side
                fit = _disc_plane(p, w, part.body, c)
                if fit is not None and (best is None or fit[0] < best[0]):
                    best = fit
        if best is None:
            raise RuntimeError(f"rig: no part surface under the cup at {self.params.offset_mm} mm")
        _, point, normal = best
        if self.params.tilt_deg:
            a = np.radians(self.params.tilt_deg)
            k = np.array([side[0], side[1], 0.0])
            normal = normal * np.cos(a) + np.cross(k, normal) * np.sin(a) + k * (k @ normal) * (1 - np.cos(a))
        RESULTS.update(part=part.body, tilt_deg=float(np.degrees(np.arccos(min(1.0, abs(R[2, 2]))))),
                       before=part.powder.report() if part.powder else None)
        self.write("target", PartCandidate(0, np.asarray(pos), normal, point, 0.02, 1000,
                                           "insole", 1.0, True, [], major_axis=np.array([*axis[:2], 0.0]),
                                           part_normal=up))
        return Status.SUCCESS


def _disc_plane(p, w, body: int, c: np.ndarray, r: float = 0.025):
    """(max deviation from the best plane, centre point, plane normal up) of the part's top surface
    under a cup disc at c (rays straight down over the disc); None if a ray misses the part."""
    pts = [(0.0, 0.0)] + [(rr * r * np.cos(a), rr * r * np.sin(a))
                          for rr, n in ((0.5, 8), (0.95, 16)) for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]
    starts = [[c[0] + x, c[1] + y, 0.5] for x, y in pts]
    ends = [[c[0] + x, c[1] + y, -0.1] for x, y in pts]
    hits = p.rayTestBatch(starts, ends, physicsClientId=w.client)
    if any(h[0] != body for h in hits):
        return None
    q = np.array([h[3] for h in hits])
    A = np.column_stack([q[:, 0], q[:, 1], np.ones(len(q))])
    coef, *_ = np.linalg.lstsq(A, q[:, 2], rcond=None)
    dev = float(np.max(np.abs(A @ coef - q[:, 2])))
    n = np.array([-coef[0], -coef[1], 1.0])
    return dev, q[0], n / np.linalg.norm(n)


@behavior("RigRecord")
class RigRecord(ProcessBehaviour):
    """Bench only: what the simulator says after the brushing (part on the cup? drops, powder)."""

    devices = {"vacuum": Vacuum}

    def process(self):
        from sim_drivers.devices.vacuum import suction_cup

        w = _world(self)
        cup = suction_cup(w)
        part = next(iter(w.scene.parts.values()))
        RESULTS.update(held=part.body in w.attached, drops=cup.drops,
                       after=part.powder.report() if part.powder else None)
        return Status.SUCCESS
        yield  # noqa: unreachable (a generator)


def tree_yaml(offset_mm: float, brush_time: float, variant: dict, tilt_deg: float = 0.0) -> dict:
    return {"tree": "brush_peel_rig", "root": {"sequence": {"name": "rig", "children": [
        {"RigTarget": {"name": "rig_target", "offset_mm": offset_mm, "tilt_deg": tilt_deg}},
        {"Pick": {"name": "pick"}},
        {"selector": {"name": "brush_or_not", "children": [
            {"Brush": {"name": "brush", "side": 1, "time_limit": brush_time, **variant}},
            {"Succeed": {"name": "brush_failed"}}]}},
        {"RigRecord": {"name": "record"}}]}}}


def trial(offset_mm: float, variant: str, seed: int, brush_time: float, out: Path,
          tilt_deg: float = 0.0) -> dict:
    from cell.runner import run_tree

    cfg = yaml.safe_load(CELL.read_text())
    cfg["world"]["scene"]["parts"] = {"insole": 1}
    cfg["name"] = "brush-peel-rig"
    d = out / f"{variant}_{offset_mm:+.0f}_t{tilt_deg:g}_{seed}"
    d.mkdir(parents=True, exist_ok=True)
    (d / "cell.yaml").write_text(yaml.safe_dump(cfg, sort_keys=False))
    (d / "tree.yaml").write_text(yaml.safe_dump(tree_yaml(offset_mm, brush_time, VARIANTS[variant], tilt_deg),
                                                sort_keys=False))
    RESULTS.clear()
    res = run_tree(d / "tree.yaml", d / "cell.yaml", seed=seed, cycles=1, journal_path=d / "journal.sqlite",
                   params_from_cli=False, max_sim_s=brush_time + 40.0)
    events = _events(d / "journal.sqlite")
    brushed = [e for k, e in events if k == "brushed"]
    lost = [e for k, e in events if k == "part_state" and e.get("state") == "lost"]
    limited = [e for k, e in events if k == "brush_force_limited"]
    before, after = RESULTS.get("before"), RESULTS.get("after")
    removed = None
    if before and after and before.get("mass_before_g") is not None:
        removed = after.get("powder_removed_pct")
    return {"offset_mm": offset_mm, "tilt_deg": tilt_deg, "variant": variant, "seed": seed,
            "exit": res.exit_reason,
            "part_tilt_deg": round(RESULTS.get("tilt_deg", float("nan")), 2),
            "held_at_end": bool(RESULTS.get("held")), "lost_while_brushing": bool(lost),
            "brushed_s": brushed[0]["duration_s"] if brushed else None,
            "drops": RESULTS.get("drops"), "force_n": limited[0]["force_n"] if limited else None,
            "lever_arm_mm": limited[0]["lever_arm_mm"] if limited else None,
            "powder_removed_pct": None if removed is None else round(removed, 1)}


def _in_fresh_process(*args) -> dict:
    """trial(*args) in its own process: OMPL's random generator is seeded once per process, so
    a trial after another in the same process would plan differently from the same seed alone."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as ex:
        return ex.submit(trial, *args).result()


def _events(db: Path) -> list[tuple[str, dict]]:
    import sqlite3

    c = sqlite3.connect(db)
    try:
        return [(k, json.loads(d or "{}")) for k, d in c.execute("SELECT kind, data FROM events ORDER BY rowid")]
    finally:
        c.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # an insole seals only on its heel and forefoot: within ~30 mm of its centre the arch and heel
    # cup curve too much for the 50 mm cup
    ap.add_argument("--offsets", type=float, nargs="+", default=[-90, -60, 60, 90])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--brush-time", type=float, default=20.0)
    ap.add_argument("--pick-tilts", type=float, nargs="+", default=[0.0, 3.0],
                    help="deg: the cup approaches this far off the surface normal (part held tilted)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "brush_peel.json"))
    args = ap.parse_args(argv)
    runs = ROOT / "runs" / "brush_peel"
    rows, t0 = [], time.monotonic()
    total = len(args.offsets) * len(args.variants) * len(args.seeds) * len(args.pick_tilts)
    for tilt in args.pick_tilts:
        for off in args.offsets:
            for var in args.variants:
                for seed in args.seeds:
                    r = _in_fresh_process(off, var, seed, args.brush_time, runs, tilt)
                    rows.append(r)
                    print(f"[{len(rows)}/{total}] tilt {tilt:g} deg, offset {off:+.0f} mm {var:9} seed {seed}: "
                          f"{'held' if r['held_at_end'] else 'NOT HELD'}"
                          f"{' (no seal at the pick)' if r['drops'] is None else ''}, "
                          f"{r['drops']} overload releases, force {r['force_n'] or 'set'} N, "
                          f"removed {r['powder_removed_pct']} % ({time.monotonic() - t0:.0f} s)", flush=True)
    summary = {}
    for tilt in args.pick_tilts:
        for var in args.variants:
            for off in args.offsets:
                sel = [r for r in rows if r["variant"] == var and r["offset_mm"] == off and r["tilt_deg"] == tilt]
                picked = [r for r in sel if r["drops"] is not None]  # the cup sealed at the pick
                rem = [r["powder_removed_pct"] for r in picked if r["powder_removed_pct"] is not None]
                summary[f"tilt {tilt:g} deg, {var} {off:+.0f} mm"] = {
                    "trials": len(sel), "picked": len(picked), "held": sum(r["held_at_end"] for r in picked),
                    "overload_releases_mean": round(statistics.mean(r["drops"] for r in picked), 1) if picked else None,
                    "powder_removed_mean_pct": round(statistics.mean(rem), 1) if rem else None}
    print("\npick tilt, variant, pick offset from the COM: picked (sealed), held to the end of brushing, "
          "overload releases, powder removed")
    for k, v in summary.items():
        print(f"  {k:32} {v['picked']}/{v['trials']} picked, {v['held']} held, "
              f"{v['overload_releases_mean']} releases, {v['powder_removed_mean_pct']} % removed")
    out = {"command": "python bench/brush_peel.py " + " ".join(argv or sys.argv[1:]),
           "brush_time_s": args.brush_time, "pick_tilts_deg": args.pick_tilts, "summary": summary, "trials": rows,
           "wall_s": round(time.monotonic() - t0, 1)}
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

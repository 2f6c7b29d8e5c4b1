"""Planning benchmark: the decaking cell's station-to-station moves (cells/sim.yaml).

For each of N decaking cycles (each with a different pick point in the origin bin) it plans every
move of the cycle (planning/cell_moves.py: pick, brush, flipper entrance, flipper exit pick, brush,
destination bin, then the reject bin) with the held insole attached while carrying, and records:

- planning time per move (wall clock, this process; IK, Cartesian lines, RRT-Connect, shortcut,
  timing, blended-trajectory check), p50 / p95,
- success rate; an independent re-check of every executed trajectory at a quarter of the
  planner's resolution counts `collisions` (configurations in real contact) and
  `margin_violations` (configurations closer than the clearance margin to a body),
- executed duration of the timed trajectory vs a straight joint interpolation (the old
  lift -> straight joint move -> descend, same ruckig limits) where that one is collision-free.

    .venv/bin/python bench/planning.py               # 5 cycles -> bench/results/planning.json
    .venv/bin/python bench/planning.py --cycles 10 --time-limit 2.0 --set rrt_range_rad=1.2
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from cell.cellconfig import load_cell_config  # noqa: E402
from planning.cell_moves import INSOLE_HALF, decaking_moves  # noqa: E402
from planning.collision import CollisionModel  # noqa: E402
from planning.errors import PlanningError  # noqa: E402
from planning.planner import Planner, PlanningConfig  # noqa: E402


def _recheck(model: CollisionModel, P: np.ndarray, step: float) -> tuple[int, int, float]:
    """Re-check the executed trajectory (linear between samples) every `step` rad: returns
    (configurations in real contact, configurations inside the clearance margin, smallest
    distance seen among those inside the margin). A part picked off a support (flipper tray)
    starts touching it: that one pair is allowed until the first configuration clear of it, as
    the planner allows it along the retreat line."""
    contacts = inside = 0
    closest = float("inf")
    first = model.check(P[0])
    if first is not None and "held part" in str(first):
        model.allowed = {frozenset((first.a, first.b))}
    try:
        for a, b in zip(P[:-1], P[1:]):
            n = max(1, int(np.ceil(np.max(np.abs(b - a)) / step)))
            for s in np.linspace(0.0, 1.0, n + 1)[1:]:
                q = a + s * (b - a)
                if model.allowed:
                    allowed, model.allowed = model.allowed, set()
                    touching = model.check(q) is not None
                    model.allowed = allowed if touching else set()
                hit = model.check(q)
                if hit is not None:
                    inside += 1
                    contacts += hit.distance <= 0.0
                    closest = min(closest, hit.distance)
    finally:
        model.allowed = set()
    return contacts, inside, closest


def _straight(planner: Planner, model: CollisionModel, q0: np.ndarray, move) -> float | None:
    """Duration of the straight alternative (retreat line, straight joint move to the goal or to
    the point above it, approach line) when every part of it is collision-free; else None."""
    try:
        pieces = []
        q = q0
        if move.retreat > 0:
            T = planner.kin.fk(q)
            T[2, 3] += move.retreat
            line = planner.cartesian_line(q, T, "retreat")
            pieces.append(line)
            q = line[-1]
        goal = move.goal.copy()
        if move.approach > 0:
            goal[2, 3] += move.approach
        qg = planner.ik(goal, q)
        if not model.segment_clear(q, qg, planner.cfg.resolution_rad)[0]:
            return None
        pieces.append(np.array([q, qg]))
        if move.approach > 0:
            pieces.append(planner.cartesian_line(qg, move.goal, "approach"))
    except PlanningError:
        return None
    total = 0.0
    blend = planner.cfg.blend
    planner.cfg.blend = False  # rest between and inside the pieces, like the old straight moves
    try:
        for piece in pieces:
            total += planner.time(piece).duration
    finally:
        planner.cfg.blend = blend
    return total


def _p95(values: list[float]) -> float | None:
    return round(float(np.percentile(values, 95)), 1) if values else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cell", default="cells/sim.yaml")
    ap.add_argument("--cycles", type=int, default=5)
    ap.add_argument("--time-limit", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "bench/results/planning.json"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a planning: key, e.g. --set rrt_range_rad=1.2")
    args = ap.parse_args(argv)
    import yaml

    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key.strip()] = yaml.safe_load(value)
    cfg = load_cell_config(ROOT / args.cell, check_adapters=False)
    pcfg = PlanningConfig.model_validate({**(getattr(cfg, "planning", None) or {}),
                                          "time_limit_s": args.time_limit, "seed": args.seed,
                                          **overrides})
    t_build = time.perf_counter()
    model = CollisionModel(cfg.world, margin=pcfg.margin_m)
    build_s = time.perf_counter() - t_build
    planner = Planner(model, pcfg, max_tcp_speed=cfg.safety.max_tcp_speed)
    rng = np.random.default_rng(args.seed)
    # pick points spread over the bin's middle (a 250 mm insole along x in a 300 x 280 mm bin)
    offsets = [(float(rng.uniform(-0.01, 0.01)), float(rng.uniform(-0.05, 0.05)))
               for _ in range(args.cycles)]
    moves = decaking_moves(cfg.stations, offsets)
    q = np.asarray(model.home, float)
    rows, times, cpu = [], [], []
    collisions = margin_violations = 0
    min_distance = float("inf")
    for mv in moves:
        if mv.holding:
            model.attach_box("insole", INSOLE_HALF)
        else:
            model.detach()
        row = {"move": mv.name, "holding": mv.holding}
        try:
            res = planner.plan_move(q, mv.goal, retreat=mv.retreat, approach=mv.approach)
        except PlanningError as e:
            row.update(ok=False, error=f"{type(e).__name__}: {e}")
            rows.append(row)
            print(f"{mv.name:22s} FAILED {e}")
            try:
                q = planner.ik(mv.goal, q)
            except PlanningError:
                pass
            continue
        hits, inside, closest = _recheck(model, res.timed.positions, pcfg.resolution_rad / 4)
        collisions += hits
        margin_violations += inside
        if inside:
            min_distance = min(min_distance, closest)
        straight = _straight(planner, model, q, mv)
        times.append(res.plan_time_s)
        cpu.append(res.cpu_time_s)
        row.update(ok=True, method=res.method, plan_ms=round(res.plan_time_s * 1e3, 1),
                   plan_cpu_ms=round(res.cpu_time_s * 1e3, 1),
                   checks=res.checks, vertices=len(res.path), duration_s=round(res.timed.duration, 3),
                   blended=res.timed.blended, collisions=hits, margin_violations=inside,
                   straight_duration_s=None if straight is None else round(straight, 3))
        rows.append(row)
        print(f"{mv.name:22s} {res.method:32s} {row['plan_ms']:8.1f} ms  {res.checks:5d} checks  "
              f"{res.timed.duration:5.2f} s  (straight: "
              f"{'blocked' if straight is None else f'{straight:.2f} s'})")
        q = res.timed.positions[-1]
    model.detach()
    ok = [r for r in rows if r["ok"]]
    both = [r for r in ok if r["straight_duration_s"] is not None]
    result = {
        "cell": args.cell,
        "moves": len(rows),
        "success_rate": round(len(ok) / max(1, len(rows)), 4),
        "collisions": collisions,
        "margin_violations": margin_violations,
        "min_distance_inside_margin_m": None if margin_violations == 0 else round(min_distance, 4),
        "recheck_resolution_rad": pcfg.resolution_rad / 4,
        "plan_time_p50_ms": round(float(np.percentile(times, 50)) * 1e3, 1) if times else None,
        "plan_time_p95_ms": round(float(np.percentile(times, 95)) * 1e3, 1) if times else None,
        "plan_time_max_ms": round(float(np.max(times)) * 1e3, 1) if times else None,
        "plan_cpu_p50_ms": round(float(np.percentile(cpu, 50)) * 1e3, 1) if cpu else None,
        "plan_cpu_p95_ms": round(float(np.percentile(cpu, 95)) * 1e3, 1) if cpu else None,
        "load_average_1min": round(os.getloadavg()[0], 1),
        "cpu_count": os.cpu_count(),
        "rrt_moves": sum("rrt_connect" in r.get("method", "") for r in ok),
        "reused_moves": sum("reused" in r.get("method", "") for r in ok),
        "plan_time_p95_ms_without_reuse": _p95([r["plan_ms"] for r in ok if "reused" not in r["method"]]),
        "straight_blocked_moves": sum(r["straight_duration_s"] is None for r in ok),
        "executed_duration_s": round(sum(r["duration_s"] for r in both), 3),
        "straight_duration_s": round(sum(r["straight_duration_s"] for r in both), 3),
        "compared_moves": len(both),
        "collision_model_build_s": round(build_s, 3),
        "margin_m": pcfg.margin_m,
        "resolution_rad": pcfg.resolution_rad,
        "time_limit_s": pcfg.time_limit_s,
        "overrides": overrides,
        "cycles": args.cycles,
        "seed": args.seed,
        "per_move": rows,
        "note": "plan_time_*: wall clock on the shared dev machine (see load_average_1min and "
                "cpu_count); plan_cpu_*: CPU time of the planning thread, what one free core "
                "would take",
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "per_move"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

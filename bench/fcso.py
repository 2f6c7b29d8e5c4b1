"""FCSO benchmark: bunny design time and candidate table, and the pybullet precision/stability
tests of FCSO fingers versus flat fingers (thesis Fig. 5.11). Writes bench/results/fcso.json.

    .venv/bin/python bench/fcso.py [--trials 10] [--skip-sim]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from design import config, pipeline  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--skip-sim", action="store_true")
    args = ap.parse_args()
    out: dict = {}

    cfg = config.load(ROOT / "design/configs/bunny.yaml")
    cfg.output.dir = str(ROOT / "out/fcso/bench_bunny")
    cfg.output.renders = False
    t0 = time.perf_counter()
    res = pipeline.run(cfg, write=False)
    out["bunny_runtime_s"] = round(time.perf_counter() - t0, 3)
    out["bunny_candidates"] = res.n_candidates
    out["bunny_best_q"] = round(res.best.Q, 2)
    out["bunny_best_i"] = res.best.i
    out["bunny_N_s"] = [len(p.kept) for p in res.poses]
    out["bunny_feasible_pairs"] = [len(p.pairs) for p in res.poses]
    out["bunny_timings_s"] = {k: round(v, 3) for k, v in res.timings.items()}
    out["bunny_fingers_print_ok"] = all(c.ok for c in res.checks.values())
    print(pipeline.table_text(res))
    print(f"bunny: C = {res.n_candidates}, best Q = {res.best.Q:.1f} mm^2, "
          f"{out['bunny_runtime_s']:.2f} s")

    for name in ("cube", "lshape", "multi"):
        c = config.load(ROOT / f"design/configs/{name}.yaml")
        c.output.renders = False
        t = time.perf_counter()
        r = pipeline.run(c, write=False)
        out[f"{name}_candidates"] = r.n_candidates
        out[f"{name}_best_q"] = round(r.best.Q, 2)
        out[f"{name}_runtime_s"] = round(time.perf_counter() - t, 3)
        print(f"{name}: C = {r.n_candidates}, best Q = {r.best.Q:.1f}, {out[f'{name}_runtime_s']} s")

    if not args.skip_sim:
        from design import grasp_test as gt
        c = config.load(ROOT / "design/configs/cube.yaml")
        c.output.renders = False
        r = pipeline.run(c, write=False)
        rig = gt.RigSpec()
        out["sim_rig"] = {"grip_force_n": rig.grip_force, "mu": rig.mu, "mu_table": rig.mu_table,
                          "close_speed_m_s": rig.close_speed, "dt_s": rig.dt,
                          "solver_iterations": rig.solver_iterations,
                          "collision_margin_m": rig.margin,
                          "collision": "exact plane-cut convex pieces (design.convex), "
                                       "fingers welded base bodies"}
        # static seat check: the part-finger gap at the designed closure q_d + offset
        from design import rig_check
        qd = rig_check.designed_closure(r)
        offs = [-0.5, -0.2, -0.1, 0.0]
        out["seat_check_offsets_mm"] = offs
        for method in ("planes", "octree"):
            g = rig_check.seat_gaps(gt.plan_from_result(r, 0, False),
                                    gt.RigSpec(margin=1e-5, collision=method),
                                    [qd + o * 1e-3 for o in offs])
            out[f"seat_gap_mm_fcso_{method}"] = [round(x * 1e3, 3) for x in g]
            print(f"seat check, fcso pad, {method}: gap {out[f'seat_gap_mm_fcso_{method}']} mm "
                  f"at q_d {offs} mm")
        for flat in (False, True):
            tag = "flat" if flat else "fcso"
            plan = gt.plan_from_result(r, 0, flat)
            t = time.perf_counter()
            pr = gt.precision_test(plan, rig, n=args.trials)
            out[f"precision_time_s_{tag}"] = round(time.perf_counter() - t, 1)
            st = gt.stability_test(plan, rig)
            out[f"precision_spread_mm_{tag}"] = round(pr.spread_mm, 3)
            out[f"precision_spread_deg_{tag}"] = round(pr.spread_deg, 3)
            out[f"precision_held_{tag}"] = f"{pr.held}/{pr.trials}"
            out[f"precision_final_positions_mm_{tag}"] = [[float(x) for x in p]
                                                          for p in pr.final_positions_mm]
            out[f"precision_asymmetry_mm_{tag}"] = pr.asymmetry_mm
            out[f"holding_force_n_{tag}"] = round(st.holding_force_n, 2)
            out[f"holding_readings_n_{tag}"] = [round(x, 2) for x in st.readings_n]
            out[f"holding_slipped_{tag}"] = st.slipped
            print(f"{tag}: spread {pr.spread_mm:.3f} mm / {pr.spread_deg:.3f} deg "
                  f"(held {pr.held}/{pr.trials}); holding force {st.holding_force_n:.1f} N "
                  f"{st.readings_n} ({time.perf_counter() - t:.0f} s)")

    path = ROOT / "bench/results/fcso.json"
    old = json.loads(path.read_text()) if path.exists() else {}
    if args.skip_sim:
        out = {**old, **out}
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

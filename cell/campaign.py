"""`cell campaign FAULTS... --runs N --seed S --jobs 2 [--ray ADDRESS]`: many simulated runs with
injected faults, in parallel, and one report (text, JSON, PNG).

Each (scenario, run index) is one job: the tree runs on the cell with a FaultInjector for that
scenario and seed S + index, journaled to its own SQLite file (no writer contention), then
analysed from the journal (cell/faults/match.py). `--baseline K` adds K runs without faults
(the cycle-time reference). Jobs run in local processes (`--jobs`, spawn: one pybullet world per
process) or on a Ray cluster (`--ray ADDRESS`, `--ray local` starts a local instance), so a
campaign of thousands of runs scales past one machine.

The report: faults injected, detected, recovered by type; parts lost (the simulator's ground
truth: a part off every station) and journal/truth mismatches; mean time to detect; cycle time
with and without faults; node coverage per tree and the recovery branches (fallback alternatives)
the campaign never ran.
"""
from __future__ import annotations

import json
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any


def run_job(job: dict) -> dict:
    """One campaign run (in a worker process or a Ray task). Never raises: errors are results."""
    import traceback

    from cell.faults.injector import FaultInjector
    from cell.faults.match import analyse_run
    from cell.faults.spec import load_scenario
    from cell.runner import run_tree
    try:
        import behaviors  # noqa: F401 -- registers the behaviours in this process
        scenarios = [load_scenario(p) for p in job["scenarios"]]
        inj = FaultInjector(scenarios, seed=job["seed"], detect_window_s=job.get("window_s", 60.0))
        hooks = [inj.on_run]
        if job.get("operator"):   # an unattended run: a scripted operator answers every pause
            from cell.operator import AutoOperator
            hooks.append(AutoOperator(job["operator"], job.get("operator_delay_s", 5.0)).on_run)
        Path(job["journal"]).parent.mkdir(parents=True, exist_ok=True)
        cell = seeded_cell(job) if job.get("vary_world", True) else job["cell"]
        res = run_tree(job["tree"], cell, seed=job["seed"], cycles=job.get("cycles"),
                       params=job.get("params") or {}, journal_path=job["journal"],
                       device_wrappers=[inj.device_wrapper], pre_tick_hooks=[inj.pre_tick],
                       tick_hooks=[inj.tick_hook], on_run=lambda run: [h(run) for h in hooks],
                       max_sim_s=job.get("max_sim_s"), max_ticks=job.get("max_ticks"))
        if res.run_id is None:
            return {"job": job, "error": f"run did not start: {res.exit_reason}"}
        out = analyse_run(job["journal"], res.run_id)
        out["job"] = job
        return out
    except Exception as e:  # noqa: BLE001 -- one broken run must not end the campaign
        return {"job": job, "error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}


def seeded_cell(job: dict) -> str:
    """The job's cell config with its top-level `seed` set to the job's seed, written next to the
    journal. The simulated world draws its scene (part poses, powder) and its noise from the cell
    config's seed, not from the run's, so without this every run of a campaign would see the same
    bin and repeat the same run."""
    import yaml
    text = Path(job["cell"]).read_text()
    cfg = yaml.safe_load(text)
    if not isinstance(cfg, dict) or cfg.get("seed") == job["seed"]:
        return job["cell"]
    cfg["seed"] = int(job["seed"])
    path = Path(job["journal"]).with_suffix(".cell.yaml")
    path.write_text(f"# {job['cell']} with seed {job['seed']} (cell campaign: one world per seed)\n"
                    + yaml.safe_dump(cfg, sort_keys=False))
    return str(path)


def make_jobs(scenarios: list[str], tree: str, cell: str, runs: int, seed: int, out: Path,
              baseline: int = 0, twins: bool = False, **common: Any) -> list[dict]:
    """The campaign's runs: `baseline` fault-free runs (seeds S..), each scenario `runs` times
    (seeds S..S+runs-1), and with `twins` one fault-free run per seed with the faulted runs'
    settings: the same world, so a symptom the twin also journals is no evidence of the fault."""
    jobs = []
    k = 0
    for i in range(baseline):
        jobs.append({"label": "baseline", "scenarios": [], "tree": tree, "cell": cell,
                     "seed": seed + i, "journal": str(out / "journals" / f"baseline_{i}.db"), **common})
    if twins and scenarios:
        for i in range(runs):
            jobs.append({"label": "twin", "scenarios": [], "tree": tree, "cell": cell, "seed": seed + i,
                         "journal": str(out / "journals" / f"twin_{i}.db"), **common})
    for sc in scenarios:
        name = Path(sc).stem
        for i in range(runs):
            jobs.append({"label": name, "scenarios": [sc], "tree": tree, "cell": cell, "seed": seed + i,
                         "journal": str(out / "journals" / f"{name}_{i}.db"), **common})
            k += 1
    return jobs


def run_jobs(jobs: list[dict], n_jobs: int = 2, ray_address: str | None = None,
             progress: Any = None) -> list[dict]:
    if ray_address:
        import ray
        ray.init(address=None if ray_address == "local" else ray_address,
                 include_dashboard=False, ignore_reinit_error=True, log_to_driver=False,
                 **({"num_cpus": n_jobs} if ray_address == "local" else {}))
        try:
            task = ray.remote(num_cpus=1)(run_job)
            refs = [task.remote(j) for j in jobs]
            results = []
            pending = list(refs)
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                results.extend(ray.get(done))
                if progress:
                    progress(len(results), len(jobs))
            return results
        finally:
            ray.shutdown()
    if n_jobs <= 1:
        results = []
        for j in jobs:
            results.append(run_job(j))
            if progress:
                progress(len(results), len(jobs))
        return results
    import multiprocessing as mp
    ctx = mp.get_context("spawn")
    results = []
    # one fresh process per run: OMPL's sampler can be seeded only before its first use in a
    # process, so a reused worker planned differently from the same seed run alone (`cell campaign
    # --runs 1 --seed S` must reproduce run S of a campaign); a start costs ~1 s against ~20 s a run
    with ctx.Pool(n_jobs, maxtasksperchild=1) as pool:
        for r in pool.imap_unordered(run_job, jobs):
            results.append(r)
            if progress:
                progress(len(results), len(jobs))
    return results


MILESTONE = "in_flipper"   # the first part's first side brushed and flipped


def summarize(results: list[dict]) -> dict:
    by_type: dict[str, Counter] = defaultdict(Counter)
    latencies: dict[str, list[float]] = defaultdict(list)
    recover_s: dict[str, list[float]] = defaultdict(list)
    evidence: dict[str, Counter] = defaultdict(Counter)
    evidence_text: dict[tuple[str, str], str] = {}
    cyc_fault, cyc_base = [], []
    ok_fault: list[float] = []
    ok_base: list[float] = []
    cyc_hit: dict[str, list[float]] = defaultdict(list)
    trees: dict[str, dict] = {}
    parts_total = parts_lost = misplaced = violations = 0
    errors = []
    baseline_symptoms: list = []
    baseline_runs = 0
    milestone_t: dict[str, list[float]] = defaultdict(list)
    milestone_runs: Counter = Counter()
    twins = {r["job"].get("seed"): r.get("symptoms") or [] for r in results
             if "error" not in r and r["job"].get("label") == "twin"}
    for r in results:
        if "error" in r:
            errors.append({"label": r["job"].get("label"), "seed": r["job"].get("seed"), "error": r["error"]})
            continue
        if r["job"].get("label") == "twin":
            # a fault-free twin: evidence for the signatures' specificity, not a campaign run
            baseline_symptoms.extend(r.get("symptoms") or [])
            baseline_runs += 1
            parts_total += r.get("parts_total") or 0
            parts_lost += r.get("parts_lost") or 0
            continue
        base = r["job"].get("label") == "baseline"
        twin = twins.get(r["job"].get("seed"))
        for c in r["cycles"]:
            (cyc_base if base else cyc_fault).append(c["duration_s"])
            if c["outcome"] == "SUCCESS":
                (ok_base if base else ok_fault).append(c["duration_s"])
        for f in r["faults"]:
            # the cycle the fault hit: a finished part's cycle that was running when it fired
            hit = [c for c in r["cycles"] if c.get("start_s") is not None
                   and c["start_s"] - 1e-9 <= f["t"] <= c["end_s"] + 1e-9]
            if hit and hit[0]["outcome"] == "SUCCESS":
                cyc_hit[f["type"]].append(hit[0]["duration_s"])
        if base:
            baseline_symptoms.extend(r.get("symptoms") or [])
            baseline_runs += 1
        ms = (r.get("milestones") or {}).get(MILESTONE)
        types_here = {f["type"] for f in r["faults"] if f["outcome"] != "not_applied"}
        for key in (["baseline"] if base else sorted(types_here)):
            milestone_runs[key] += 1
            if ms is not None:
                milestone_t[key].append(float(ms))
        for f in r["faults"]:
            c = by_type[f["type"]]
            if f["outcome"] == "not_applied":
                c["not_applied"] += 1
                continue
            c["injected"] += 1
            c["detected"] += "detected_at" in f
            if "detected_at" in f and twin is not None:
                # the fault-free twin (same world) journals a symptom of this type between the
                # injection and 2 s after the detection: the detection may be that, not the fault
                c["twinned"] += 1
                c["also_in_twin"] += _twin_matches(f, twin)
            c[f["outcome"]] += 1
            if f["outcome"] in ("recovered", "operator") and f.get("recovered_at") is not None:
                recover_s[f["type"]].append(float(f["recovered_at"]) - float(f["detected_at"]))
            if f.get("latency_s") is not None:
                latencies[f["type"]].append(float(f["latency_s"]))
            if f.get("by"):   # which symptom caught it: node (last two path parts) and the evidence
                by_node = "/".join(str(f["by"]).split("/")[-2:])
                evidence[f["type"]][by_node] += 1
                evidence_text.setdefault((f["type"], by_node), str(f.get("evidence") or "")[:160])
        parts_total += r.get("parts_total") or 0
        parts_lost += r.get("parts_lost") or 0
        misplaced += r.get("misplaced") or 0
        violations += len(r.get("violations") or [])
        if r.get("tree_name"):
            t = trees.setdefault(r["tree_name"], {"nodes": {}, "recovery": set(), "visited": set()})
            t["nodes"].update({p: ty for p, ty in r["nodes"]})
            t["recovery"].update(r["recovery"])
            t["visited"].update(r["visited"])
    types = {}
    for name, c in sorted(by_type.items()):
        lat = latencies.get(name, [])
        rs = recover_s.get(name, [])
        types[name] = {"injected": c["injected"], "detected": c["detected"],
                       "recovered": c["recovered"], "operator": c["operator"],
                       "rejected": c["rejected"], "stopped": c["stopped"],
                       "unrecovered": c["unrecovered"], "undetected": c["undetected"],
                       "not_applied": c["not_applied"],
                       "detected_with_twin": c["twinned"], "detected_also_in_twin": c["also_in_twin"],
                       "mean_time_to_detect_s": (sum(lat) / len(lat)) if lat else None,
                       "mean_time_to_recover_s": (sum(rs) / len(rs)) if rs else None,
                       "hit_cycle_s": (sum(cyc_hit[name]) / len(cyc_hit[name])) if cyc_hit.get(name) else None,
                       "hit_cycles_n": len(cyc_hit.get(name, [])),
                       "first_flip_s": (sum(milestone_t[name]) / len(milestone_t[name])) if milestone_t.get(name) else None,
                       "first_flip_reached": f"{len(milestone_t.get(name, []))}/{milestone_runs.get(name, 0)}",
                       "detected_by": [{"node": n, "count": k, "example": evidence_text.get((name, n), "")}
                                       for n, k in evidence[name].most_common()]}
    injected = sum(t["injected"] for t in types.values())
    detected = sum(t["detected"] for t in types.values())
    twinned = sum(t["detected_with_twin"] for t in types.values())
    also = sum(t["detected_also_in_twin"] for t in types.values())
    recovered = sum(t["recovered"] for t in types.values())
    by_operator = sum(t["operator"] for t in types.values())
    all_lat = [v for vs in latencies.values() for v in vs]
    coverage = {}
    n_all = n_vis = 0
    for name, t in trees.items():
        nodes = t["nodes"]
        vis = [p for p in nodes if p in t["visited"]]
        n_all += len(nodes)
        n_vis += len(vis)
        coverage[name] = {"nodes": len(nodes), "visited": len(vis),
                          "pct": 100.0 * len(vis) / len(nodes) if nodes else 0.0,
                          "never_run": sorted(p for p in nodes if p not in t["visited"]),
                          "recovery_never_exercised": sorted(p for p in t["recovery"] if p not in t["visited"]),
                          "recovery_exercised": sorted(p for p in t["recovery"] if p in t["visited"])}
    mean = (lambda xs: sum(xs) / len(xs) if xs else None)
    return {
        "runs": len(results), "run_errors": errors,
        "faults_injected": injected, "fault_types": len(types), "faults_detected": detected,
        "faults_recovered": recovered, "faults_recovered_by_operator": by_operator,
        "detection_rate": detected / injected if injected else None,
        # detections whose fault-free twin run shows no matching symptom around that time
        "faults_detected_with_twin": twinned,
        "faults_detected_attributed": (twinned - also) if twinned else None,
        "recovery_rate": recovered / injected if injected else None,
        "recovery_rate_with_operator": (recovered + by_operator) / injected if injected else None,
        "mean_time_to_detect_s": mean(all_lat),
        "parts_total": parts_total, "parts_lost": parts_lost, "parts_misplaced": misplaced,
        "accounting_violations": violations,
        "cycle_time_s": {"with_faults_mean": mean(cyc_fault), "baseline_mean": mean(cyc_base),
                         "with_faults_n": len(cyc_fault), "baseline_n": len(cyc_base),
                         # a part's cycle (SUCCESS: stowed); failed cycles end in milliseconds
                         "baseline_part_mean": mean(ok_base), "baseline_part_n": len(ok_base),
                         "with_faults_part_mean": mean(ok_fault), "with_faults_part_n": len(ok_fault),
                         # the first part's arrival in the flipper (end of its first side), every run
                         "baseline_first_flip_mean": mean(milestone_t.get("baseline", [])),
                         "baseline_first_flip_reached": f"{len(milestone_t.get('baseline', []))}/{milestone_runs.get('baseline', 0)}"},
        "node_coverage_pct": 100.0 * n_vis / n_all if n_all else 0.0,
        "coverage": coverage, "by_type": types,
        "signature_false_alarms": signature_false_alarms(baseline_symptoms, baseline_runs),
    }


def _twin_matches(fault: dict, twin_symptoms: list, after_s: float = 2.0) -> bool:
    """Whether the fault-free twin journals a symptom matching the fault's signature between the
    injection and `after_s` after the detection."""
    import re

    from cell.faults.catalog import FAULT_TYPES

    ft = FAULT_TYPES.get(fault["type"])
    if ft is None:
        return False
    lo, hi = float(fault["t"]) - 1e-6, float(fault["detected_at"]) + after_s
    return any(lo <= float(t) <= hi and re.search(ft.signature, text, re.IGNORECASE)
               for t, _node, text in twin_symptoms)


def signature_false_alarms(symptoms: list, runs: int) -> dict:
    """How specific each fault type's signature is: the symptoms of fault-free (baseline) runs that
    it matches. A signature that matches there would 'detect' its fault from an unrelated event
    (the window after an injection is long), so detection by it is weak evidence."""
    import re

    from cell.faults.catalog import FAULT_TYPES
    out = {"baseline_runs": runs, "baseline_symptoms": len(symptoms), "by_type": {}}
    for name, ft in FAULT_TYPES.items():
        hits = [s for s in symptoms if re.search(ft.signature, s[2], re.IGNORECASE)]
        out["by_type"][name] = {"matches": len(hits), "examples": sorted({h[2][:120] for h in hits})[:3]}
    return out


def format_report(s: dict) -> str:
    lines = [f"fault campaign: {s['runs']} runs, {s['faults_injected']} faults injected over "
             f"{s['fault_types']} types",
             f"  detected {s['faults_detected']}/{s['faults_injected']}"
             + (f" ({100 * s['detection_rate']:.1f} %)" if s["detection_rate"] is not None else "")
             + f", recovered {s['faults_recovered']}"
             + (f" ({100 * s['recovery_rate']:.1f} %)" if s["recovery_rate"] is not None else "")
             + (f", {s.get('faults_recovered_by_operator', 0)} more after an operator resume"
                if s.get("faults_recovered_by_operator") else ""),
             f"  mean time to detect: " + (f"{s['mean_time_to_detect_s']:.3f} s"
                                           if s["mean_time_to_detect_s"] is not None else "n/a"),
             f"  parts: {s['parts_total']} in all runs, lost {s['parts_lost']}, journal/truth "
             f"mismatches {s['parts_misplaced']}, accounting violations {s['accounting_violations']}"]
    ct = s["cycle_time_s"]
    f = (lambda v: "n/a" if v is None else f"{v:.2f} s")
    lines.append(f"  cycle time of a finished part: baseline (fault-free runs) {f(ct.get('baseline_part_mean'))} "
                 f"(n={ct.get('baseline_part_n', 0)}), in faulted runs {f(ct.get('with_faults_part_mean'))} "
                 f"(n={ct.get('with_faults_part_n', 0)}); all cycles incl. failed parts: with faults "
                 f"{f(ct['with_faults_mean'])} (n={ct['with_faults_n']}), baseline {f(ct['baseline_mean'])} "
                 f"(n={ct['baseline_n']})")
    lines.append("")
    if ct.get("baseline_first_flip_reached"):
        lines.append(f"  first part into the flipper: baseline {f(ct.get('baseline_first_flip_mean'))} "
                     f"(reached in {ct['baseline_first_flip_reached']} runs); per type below (flip s)")
    hdr = (f"  {'type':30s} {'inj':>4s} {'det':>4s} {'rec':>4s} {'oper':>4s} {'rej':>4s} {'stop':>4s} "
           f"{'unrec':>5s} {'ttd s':>7s} {'ttr s':>7s} {'hit cycle s':>12s} {'flip s':>13s}")
    lines.append(hdr)
    g = (lambda v, d=2: "-" if v is None else f"{v:.{d}f}")
    for name, t in s["by_type"].items():
        hit = "-" if not t.get("hit_cycles_n") else f"{t['hit_cycle_s']:.1f} (n={t['hit_cycles_n']})"
        lines.append(f"  {name:30s} {t['injected']:4d} {t['detected']:4d} {t['recovered']:4d} "
                     f"{t.get('operator', 0):4d} {t['rejected']:4d} {t['stopped']:4d} {t['unrecovered']:5d} "
                     f"{g(t['mean_time_to_detect_s'], 3):>7s} {g(t.get('mean_time_to_recover_s'), 1):>7s} {hit:>12s} "
                     f"{g(t.get('first_flip_s'), 1) + ' (' + t.get('first_flip_reached', '-') + ')':>13s}")
    lines.append("  (rec: the tree recovered alone; oper: recovered after the operator resumed a pause; "
                 "ttr: detection to recovery; hit cycle: a finished part's cycle the fault fired in; "
                 "flip s: when the first part reached the flipper, mean over the runs that got there)")
    for tree, c in s["coverage"].items():
        lines += ["", f"  node coverage of tree {tree!r}: {c['visited']}/{c['nodes']} nodes ({c['pct']:.1f} %)"]
        if c["recovery_never_exercised"]:
            lines.append("  recovery branches never exercised:")
            lines += [f"    - {p}" for p in c["recovery_never_exercised"]]
        if c["never_run"]:
            lines.append("  nodes never run:")
            lines += [f"    - {p}" for p in c["never_run"]]
    lines += ["", "  detected by (node: count, an example of the symptom):"]
    for name, t in s["by_type"].items():
        for d in t.get("detected_by", [])[:3]:
            lines.append(f"    {name:28s} {d['node']:40s} {d['count']:3d}  {d['example'][:90]!r}")
    if s.get("faults_detected_with_twin"):
        also = {k: t["detected_also_in_twin"] for k, t in s["by_type"].items() if t.get("detected_also_in_twin")}
        lines += ["", f"  attribution: {s['faults_detected_attributed']} of {s['faults_detected_with_twin']} "
                      f"detections have no matching symptom in their fault-free twin (same world, no "
                      f"fault) between the injection and 2 s after the detection"
                      + ("; the twin shows one for " + ", ".join(f"{k} ({v})" for k, v in also.items())
                         if also else "")]
    fa = s.get("signature_false_alarms") or {}
    if fa.get("baseline_runs"):
        noisy = {k: v for k, v in fa["by_type"].items() if v["matches"]}
        lines += ["", f"  signature specificity: {fa['baseline_symptoms']} symptoms in "
                      f"{fa['baseline_runs']} fault-free runs; signatures matching them: "
                      + (", ".join(f"{k} ({v['matches']})" for k, v in noisy.items()) or "none")]
        for k, v in noisy.items():
            lines += [f"    - {k}: e.g. {e!r}" for e in v["examples"][:1]]
    na = sum(t.get("not_applied", 0) for t in s["by_type"].values())
    if na:
        lines += ["", f"  {na} faults could not be applied (not counted as injected): "
                      + ", ".join(f"{k} {t['not_applied']}" for k, t in s["by_type"].items() if t.get("not_applied"))]
    if s["run_errors"]:
        lines += ["", f"  {len(s['run_errors'])} runs failed to run:"]
        lines += [f"    - {e['label']} seed {e['seed']}: {e['error']}" for e in s["run_errors"][:10]]
    return "\n".join(lines)


def write_png(s: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(s["by_type"])
    if not names:
        return
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 0.45 * len(names) + 2.2),
                                  gridspec_kw={"width_ratios": [3, 1.4]})
    y = list(range(len(names)))
    # one bar per type: what became of each injected fault (an outcome per fault, they add up)
    outcomes = (("recovered", "recovered by the tree", "#2a9d52"),
                ("operator", "after an operator resume", "#8fd19e"),
                ("rejected", "part rejected", "#e9c46a"),
                ("stopped", "run stopped (safe stop)", "#f4a261"),
                ("unrecovered", "detected, not recovered in the run", "#b0b0b0"),
                ("undetected", "undetected", "#d62828"))
    left = [0.0] * len(names)
    for key, label, colour in outcomes:
        vals = [float(s["by_type"][n].get(key, 0) or 0) for n in names]
        if not any(vals):
            continue
        ax.barh(y, vals, left=left, height=0.6, label=label, color=colour, edgecolor="white")
        left = [a + b for a, b in zip(left, vals)]
    for i, n in enumerate(names):
        b = s["by_type"][n]
        ax.text(left[i] + 0.2, i, f"{b['detected']}/{b['injected']} detected", va="center", fontsize=8)
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_xlabel("faults injected, by what became of them")
    ax.set_xlim(0, max(left) * 1.3 + 1)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"{s['faults_injected']} faults, {s['fault_types']} types: {s['faults_detected']} detected; "
                 f"parts lost {s['parts_lost']} of {s['parts_total']}")
    ttd = [s["by_type"][n]["mean_time_to_detect_s"] or 0.0 for n in names]
    ax2.barh(list(y), ttd, color="#c77d2e")
    ax2.set_yticks(list(y), [""] * len(names))
    ax2.invert_yaxis()
    ax2.set_xlabel("mean time to detect (s, sim)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_subcommand(subparsers: Any) -> None:
    p = subparsers.add_parser("campaign", help="run many simulated runs with injected faults",
                              description="Run each fault scenario N times (seeds S..S+N-1) on the "
                                          "tree and cell, in parallel, and write a report.")
    p.add_argument("faults", nargs="+", help="fault scenario files (faults/*.yaml)")
    p.add_argument("--tree", default="trees/decaking.yaml")
    p.add_argument("--cell", default="cells/sim_fault_small.yaml")
    p.add_argument("--runs", type=int, default=1, help="runs per scenario")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--jobs", type=int, default=2, help="parallel local processes")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="run on a Ray cluster (ADDRESS, or 'local' to start one here)")
    p.add_argument("--baseline", type=int, default=0, help="runs without faults (cycle-time reference)")
    p.add_argument("--cycles", type=int, default=None)
    p.add_argument("--max-sim-s", type=float, default=60.0, help="clock limit per run (s)")
    p.add_argument("-p", dest="params", action="append", metavar="NAME=VALUE", help="tree parameter")
    p.add_argument("--out", default="out/campaign", help="report folder")
    p.add_argument("--twins", action="store_true",
                   help="one fault-free run per seed with the same settings (the same world): a "
                        "detection whose twin journals a matching symptom is not counted as attributed")
    p.add_argument("--same-world", action="store_true",
                   help="keep the cell config's world seed for every run (default: seed = run seed)")
    p.add_argument("--operator", choices=("resume", "abort", "none"), default="abort",
                   help="scripted answer to every operator pause (none: pauses wait for their timeout "
                        "or for `cell operator`)")
    p.add_argument("--operator-delay-s", type=float, default=5.0,
                   help="clock time the scripted operator takes to answer (s)")
    p.set_defaults(func=cmd_campaign)


def validate_inputs(faults: list[str], tree: str, cell: str) -> list[str]:
    """Every problem with the inputs, as printable lines (empty: all good). Nothing runs otherwise."""
    from cell.cellconfig import check_cell_config
    from cell.faults.spec import check_against_cell, check_scenario
    from cell.treeload import load_tree
    msgs = []
    cfg, probs = check_cell_config(cell)
    msgs += [str(p) for p in probs.errors]
    for f in faults:
        if not Path(f).is_file():
            msgs.append(f"{f}: fault file not found")
            continue
        sc, probs = check_scenario(f)
        msgs += [str(p) for p in probs.errors]
        if sc is not None and cfg is not None:
            msgs += [str(p) for p in check_against_cell(sc, cfg.device_kinds).errors]
    if not Path(tree).is_file():
        msgs.append(f"{tree}: tree file not found")
    elif cfg is not None:
        spec = load_tree(tree, {}, device_kinds=cfg.device_kinds, cell_file=cell)
        msgs += [str(p) for p in spec.problems.errors]
    return msgs


def cmd_campaign(args: Any) -> int:
    from cell.runner import parse_params
    try:
        params = parse_params(args.params)
    except ValueError as e:
        print(f"cell campaign: {e}", file=sys.stderr)
        return 2
    if args.runs < 1 or args.jobs < 1 or args.baseline < 0:
        print("cell campaign: --runs and --jobs must be >= 1, --baseline >= 0", file=sys.stderr)
        return 2
    msgs = validate_inputs(args.faults, args.tree, args.cell)
    if msgs:
        print("\n".join(msgs), file=sys.stderr)
        print(f"cell campaign: {len(msgs)} problem(s); nothing was run", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = make_jobs(args.faults, args.tree, args.cell, args.runs, args.seed, out,
                     baseline=args.baseline, twins=args.twins, params=params, cycles=args.cycles,
                     max_sim_s=args.max_sim_s, vary_world=not args.same_world,
                     operator=None if args.operator == "none" else args.operator,
                     operator_delay_s=args.operator_delay_s)
    t0 = time.monotonic()
    results = run_jobs(jobs, args.jobs, args.ray,
                       progress=lambda k, n: print(f"  {k}/{n} runs done", file=sys.stderr, flush=True))
    s = summarize(results)
    s["wall_s"] = time.monotonic() - t0
    s["command"] = " ".join(sys.argv)
    text = format_report(s)
    (out / "report.txt").write_text(text + "\n")
    (out / "report.json").write_text(json.dumps({"summary": s, "runs": results}, indent=1, default=str))
    write_png(s, out / "report.png")
    print(text)
    print(f"\nreport: {out / 'report.txt'}, {out / 'report.json'}, {out / 'report.png'}")
    return 0 if not s["run_errors"] else 1

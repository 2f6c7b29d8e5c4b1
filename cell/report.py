"""`cell report [RUN_ID|latest]`: what a journaled run did.

Per-cycle durations, per-node (behaviour) durations (mean, sd, min, max on the run's clock),
outcome counts, failures with their reasons, faults, event counts; `--json` for machines and
`--plot OUT.png` for a timeline (one lane per leaf, coloured by outcome, cycle boundaries).
"""
from __future__ import annotations

import json
import math
import sqlite3
import sys
from collections import Counter, defaultdict
from typing import Any

from .journal import open_readonly
from .runner import DEFAULT_JOURNAL
from .treeload import CONTROL_TYPES


def _stats(xs: list[float]) -> dict:
    if not xs:
        return {"n": 0, "mean": None, "sd": None, "min": None, "max": None}
    n = len(xs)
    mean = sum(xs) / n
    sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1)) if n > 1 else 0.0
    return {"n": n, "mean": mean, "sd": sd, "min": min(xs), "max": max(xs)}


def resolve_run(db: sqlite3.Connection, which: str | None) -> int | None:
    if which in (None, "latest", "last"):
        row = db.execute("SELECT max(id) FROM runs").fetchone()
        return row[0]
    try:
        rid = int(which)
    except ValueError:
        raise ValueError(f"run id must be a number or 'latest', got {which!r}") from None
    row = db.execute("SELECT id FROM runs WHERE id=?", (rid,)).fetchone()
    return row[0] if row else None


def activations(db: sqlite3.Connection, run: int) -> list[dict]:
    """Every activation of every node: path, type, start, end (clock s), outcome
    (SUCCESS/FAILURE/HALTED/OPEN). A node that finished in the tick it started has duration 0."""
    open_: dict[str, dict] = {}
    out: list[dict] = []
    rows = db.execute("SELECT tick, sim_t, path, type, old, new FROM node_status WHERE run=? "
                      "ORDER BY rowid", (run,))
    for tick, t, path, type_, old, new in rows:
        if old != "RUNNING":  # entry
            if path in open_:  # re-entered without a recorded end (should not happen)
                a = open_.pop(path)
                a.update(end=t, outcome="OPEN")
                out.append(a)
            a = {"path": path, "type": type_, "start": t, "start_tick": tick}
            if new == "RUNNING":
                open_[path] = a
            else:
                a.update(end=t, outcome="HALTED" if new == "INVALID" else new)
                out.append(a)
        else:
            a = open_.pop(path, None)
            if a is None:
                continue
            a.update(end=t, outcome="HALTED" if new == "INVALID" else new)
            out.append(a)
    for a in open_.values():  # still RUNNING when the journal ends (a killed run)
        a.update(end=None, outcome="OPEN")
        out.append(a)
    return out


def build_report(db: sqlite3.Connection, run: int) -> dict:
    r = db.execute("SELECT * FROM runs WHERE id=?", (run,)).fetchone()
    meta = {k: r[k] for k in r.keys() if k not in ("tree_content", "config_content")}
    meta["params"] = json.loads(meta["params"] or "{}")
    meta["finished"] = r["end_wall"] is not None
    cycles = [dict(c) for c in db.execute(
        "SELECT idx, start_sim, end_sim, start_wall, end_wall, outcome FROM cycles WHERE run=? "
        "ORDER BY idx", (run,))]
    for c in cycles:
        c["duration_s"] = c["end_sim"] - c["start_sim"]
    acts = activations(db, run)
    per_node: dict[str, dict] = {}
    by_path: dict[str, list[dict]] = defaultdict(list)
    for a in acts:
        by_path[a["path"]].append(a)
    for path, items in by_path.items():
        durs = [a["end"] - a["start"] for a in items if a["end"] is not None and a["outcome"] != "OPEN"]
        per_node[path] = {"type": items[0]["type"],
                          "leaf": items[0]["type"] not in CONTROL_TYPES,
                          "outcomes": dict(Counter(a["outcome"] for a in items)),
                          "duration_s": _stats(durs)}
    by_type: dict[str, dict] = {}
    for type_ in sorted({a["type"] for a in acts if a["type"] not in CONTROL_TYPES}):
        items = [a for a in acts if a["type"] == type_]
        durs = [a["end"] - a["start"] for a in items if a["end"] is not None and a["outcome"] != "OPEN"]
        by_type[type_] = {"outcomes": dict(Counter(a["outcome"] for a in items)), "duration_s": _stats(durs)}
    failures = [{"sim_t": e["sim_t"], "node": e["node"], **json.loads(e["data"] or "{}")}
                for e in db.execute("SELECT sim_t, node, data FROM events WHERE run=? AND kind='failure' "
                                    "ORDER BY rowid", (run,))]
    faults = [dict(f) for f in db.execute(
        "SELECT sim_t, node, kind, device, message, code FROM faults WHERE run=? ORDER BY rowid", (run,))]
    events = dict(db.execute("SELECT kind, count(*) FROM events WHERE run=? GROUP BY kind ORDER BY kind",
                             (run,)).fetchall())
    return {"run": meta, "cycles": {"count": len(cycles),
                                    "outcomes": dict(Counter(c["outcome"] for c in cycles)),
                                    "duration_s": _stats([c["duration_s"] for c in cycles]),
                                    "items": cycles},
            "nodes": per_node, "behaviours": by_type, "failures": failures, "faults": faults, "events": events,
            "_activations": acts}


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def format_report(rep: dict, all_nodes: bool = False) -> str:
    m = rep["run"]
    code = "" if m["exit_code"] is None else f" (code {m['exit_code']})"
    wall = (m["end_wall"] - m["start_wall"]) if m["end_wall"] else None
    lines = [f"run {m['id']}: {m['tree_file']} on {m['config_file']}  seed {m['seed']}  {m['code_version']}",
             f"  exit: {m['exit_reason'] or 'NOT CLOSED (killed?)'}{code}"
             f"  ticks {m['ticks']}  clock {_fmt(m['sim_end'])} s  wall {_fmt(wall)} s"]
    if m["params"]:
        lines.append("  params: " + ", ".join(f"{k}={v!r}" for k, v in m["params"].items()))
    c = rep["cycles"]
    d = c["duration_s"]
    lines.append(f"cycles: {c['count']}  " + "  ".join(f"{k} {v}" for k, v in sorted(c["outcomes"].items())))
    if d["n"]:
        lines.append(f"  cycle time (s): mean {_fmt(d['mean'])}  sd {_fmt(d['sd'])}  min {_fmt(d['min'])}"
                     f"  max {_fmt(d['max'])}")
    items = c["items"]
    shown = items if len(items) <= 12 else items[:6] + items[-6:]
    for i, cy in enumerate(shown):
        if len(items) > 12 and i == 6:
            lines.append(f"    ... {len(items) - 12} more cycles")
        lines.append(f"    cycle {cy['idx']:>4}: {cy['outcome']:<7} {cy['duration_s']:8.3f} s  "
                     f"(t {cy['start_sim']:.2f} -> {cy['end_sim']:.2f})")
    lines.append("nodes (clock seconds per activation):")
    w = max([len(p) for p in rep["nodes"]] + [4])
    lines.append(f"  {'node':<{w}}  {'type':<16} {'n':>5} {'mean':>8} {'sd':>8} {'min':>8} {'max':>8}  outcomes")
    for path, n in rep["nodes"].items():
        if not (n["leaf"] or all_nodes):
            continue
        s = n["duration_s"]
        oc = " ".join(f"{k}:{v}" for k, v in sorted(n["outcomes"].items()))
        lines.append(f"  {path:<{w}}  {n['type']:<16} {s['n']:>5} {_fmt(s['mean']):>8} {_fmt(s['sd']):>8}"
                     f" {_fmt(s['min']):>8} {_fmt(s['max']):>8}  {oc}")
    lines.append("behaviours (all nodes of a type):")
    for type_, b in rep["behaviours"].items():
        s = b["duration_s"]
        oc = " ".join(f"{k}:{v}" for k, v in sorted(b["outcomes"].items()))
        lines.append(f"  {type_:<{w}}  {'':<16} {s['n']:>5} {_fmt(s['mean']):>8} {_fmt(s['sd']):>8}"
                     f" {_fmt(s['min']):>8} {_fmt(s['max']):>8}  {oc}")
    if rep["failures"]:
        lines.append(f"failures: {len(rep['failures'])}")
        for f in rep["failures"][:20]:
            lines.append(f"  t={f['sim_t']:.2f}  {f['node']}: {f.get('reason', '')}")
        if len(rep["failures"]) > 20:
            lines.append(f"  ... {len(rep['failures']) - 20} more")
    if rep["faults"]:
        lines.append(f"faults: {len(rep['faults'])}")
        for f in rep["faults"][:20]:
            lines.append(f"  t={f['sim_t']:.2f}  {f['node']}: {f['kind']} on {f['device']}: {f['message']}"
                         f"{'' if f['code'] is None else ' (code ' + f['code'] + ')'}")
    if rep["events"]:
        lines.append("events: " + "  ".join(f"{k} {v}" for k, v in rep["events"].items()))
    return "\n".join(lines)


def plot_timeline(rep: dict, out: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    acts = [a for a in rep["_activations"] if a["type"] not in CONTROL_TYPES]
    lanes = list(dict.fromkeys(a["path"] for a in acts))
    end_t = rep["run"]["sim_end"] or max([a["end"] or a["start"] for a in acts] + [1.0])
    colors = {"SUCCESS": "#34a853", "FAILURE": "#ea4335", "HALTED": "#9aa0a6", "OPEN": "#fbbc04"}
    fig, ax = plt.subplots(figsize=(12, max(2.5, 0.35 * len(lanes) + 1.2)))
    min_w = end_t / 800.0  # instantaneous activations stay visible
    segs: dict[tuple[int, str], list[tuple[float, float]]] = defaultdict(list)
    lane_of = {lane: i for i, lane in enumerate(lanes)}
    for a in acts:
        t1 = a["end"] if a["end"] is not None else end_t
        segs[(lane_of[a["path"]], a["outcome"])].append((a["start"], max(t1 - a["start"], min_w)))
    for (i, outcome), xs in segs.items():  # one call per lane and colour: fast for long runs
        ax.broken_barh(xs, (i - 0.3, 0.6), facecolors=colors[outcome], linewidth=0)
    for c in rep["cycles"]["items"]:
        ax.axvline(c["end_sim"], color="#1a73e8", lw=0.6, alpha=0.6)
    ax.set_yticks(range(len(lanes)))
    ax.set_yticklabels(lanes, fontsize=7)
    ax.invert_yaxis()
    ax.set_xlim(0, end_t)
    ax.set_xlabel("clock time (s)")
    m = rep["run"]
    ax.set_title(f"run {m['id']}: {m['tree_file']}  ({rep['cycles']['count']} cycles; "
                 f"green success, red failure, grey halted; blue lines: cycle ends)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def add_subcommand(subparsers: Any) -> None:
    p = subparsers.add_parser("report", help="summarise a journaled run",
                              description="Per-cycle and per-node durations, outcomes, failures, "
                                          "faults and events of a run in the journal.")
    p.add_argument("run", nargs="?", default="latest", help="run id or 'latest' (default)")
    p.add_argument("--journal", default=DEFAULT_JOURNAL, help=f"journal file (default {DEFAULT_JOURNAL})")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--plot", metavar="OUT.png", help="write a timeline picture")
    p.add_argument("--all-nodes", action="store_true", help="include control nodes in the table")
    p.add_argument("--list", action="store_true", help="list the runs in the journal")
    p.set_defaults(func=cmd_report)


def cmd_report(args: Any) -> int:
    try:
        db = open_readonly(args.journal)
    except FileNotFoundError as e:
        print(f"cell report: {e} (use --journal PATH)", file=sys.stderr)
        return 2
    try:
        if args.list:
            for r in db.execute("SELECT id, tree_file, seed, cycles, exit_reason, exit_code FROM runs ORDER BY id"):
                print(f"{r['id']:>5}  {r['tree_file']}  seed {r['seed']}  cycles {r['cycles']}  "
                      f"{r['exit_reason'] or 'NOT CLOSED'}")
            return 0
        try:
            run = resolve_run(db, args.run)
        except ValueError as e:
            print(f"cell report: {e}", file=sys.stderr)
            return 2
        if run is None:
            print(f"cell report: no run {args.run!r} in {args.journal}", file=sys.stderr)
            return 2
        rep = build_report(db, run)
    except sqlite3.DatabaseError as e:
        print(f"cell report: {args.journal} is not a readable journal: {e}", file=sys.stderr)
        return 2
    finally:
        db.close()
    if args.plot:
        plot_timeline(rep, args.plot)
    public = {k: v for k, v in rep.items() if not k.startswith("_")}
    if args.json:
        print(json.dumps(public, indent=2, default=str))
    else:
        print(format_report(rep, args.all_nodes))
        if args.plot:
            print(f"wrote {args.plot}")
    return 0

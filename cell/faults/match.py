"""What a run's journal says about its faults: injected, detected (when, by which node), what the
cell did next, which tree nodes ran. Works on any journal (offline), used by `cell campaign`.

Outcome of one injected fault:
- `undetected`: no event matched it within the window (cell.faults.injector);
- `recovered`: after the detection the node that detected it later succeeded, or a part was
  stowed, or a cycle succeeded (the cell went back to production), without the operator; or,
  failing those and no reject, a part was picked or moved on to the next station after it
  (production resumed before the run's horizon ended);
- `operator`: the same, but only after an operator answered `resume` to a pause (OperatorPause)
  between the detection and the recovery;
- `rejected`: the affected part went to the reject bin;
- `stopped`: the run ended by a stop (StopRun for the operator, safe stop) without recovering;
- `unrecovered`: none of these before the run ended;
- `not_applied`: the injector could not apply it (`fault_not_applied`, e.g. no free patch of the
  image for a phantom part), or a fault that only acts through something the cell does (a stuck-on
  relay acts on a release of a held part) was never journaled `fault_applied`: not counted as
  injected.

`symptoms` lists the texts of every event the detector looks at (failure, fault, lost / dropped
part, safety, localized rejections): on fault-free runs they measure how specific each fault
type's signature is (a signature that matches a fault-free run is not evidence of its fault).
"""
from __future__ import annotations

import json
import sqlite3
from typing import Any


# fault types with no effect until the cell does something they act on: the injector journals
# `fault_applied` when that happens (cell.faults.injector)
NEEDS_APPLIED = {"vacuum_relay_stuck_on"}


def _rows(db: sqlite3.Connection, sql: str, args: tuple) -> list:
    return list(db.execute(sql, args))


def analyse_run(journal: str, run_id: int) -> dict[str, Any]:
    db = sqlite3.connect(journal, timeout=30)
    try:
        run = db.execute("SELECT tree_file, config_file, seed, exit_reason, exit_code, sim_end, "
                         "start_wall, end_wall, code_version FROM runs WHERE id=?", (run_id,)).fetchone()
        events = [(k, t, n, json.loads(d or "{}")) for k, t, n, d in _rows(
            db, "SELECT kind, sim_t, node, data FROM events WHERE run=? ORDER BY rowid", (run_id,))]
        status = _rows(db, "SELECT path, new, sim_t FROM node_status WHERE run=?", (run_id,))
        cycles = _rows(db, "SELECT idx, start_sim, end_sim, outcome FROM cycles WHERE run=? ORDER BY idx",
                       (run_id,))
    finally:
        db.close()
    exit_reason = run[3] if run else ""
    injected = {d["fault"]: {"fault": d["fault"], "type": d["type"], "t": t, "device": d.get("device"),
                             "trigger": d.get("trigger"), "part": d.get("part")}
                for k, t, n, d in events if k == "fault_injected"}
    not_applied = {d["fault"] for k, t, n, d in events if k == "fault_not_applied"}
    applied = {d["fault"] for k, t, n, d in events if k == "fault_applied"}
    not_applied |= {f for f, i in injected.items() if i["type"] in NEEDS_APPLIED and f not in applied}
    for k, t, n, d in events:
        if k == "fault_detected" and d["fault"] in injected:
            injected[d["fault"]].update(detected_at=t, by=n or d.get("by"), latency_s=d.get("latency_s"),
                                        evidence=d.get("evidence"))
    stowed_t = [t for k, t, n, d in events if k == "part_state" and d.get("state") == "stowed"]
    rejected_t = [t for k, t, n, d in events if k == "part_state" and d.get("state") == "rejected"]
    success_t = [e for _, s, e, o in cycles if o == "SUCCESS"]
    resumed_t = [t for k, t, n, d in events if k == "operator_response" and d.get("action") == "resume"]
    advanced_t = [t for k, t, n, d in events if k == "part_state"
                  and d.get("state") in ("in_cup", "on_brush", "in_flipper", "stowed")]
    stopped = bool(exit_reason) and not exit_reason.endswith("cycles completed") and \
        "limit" not in exit_reason
    for f in injected.values():
        if f["fault"] in not_applied and "detected_at" not in f:
            f["outcome"] = "not_applied"
            continue
        if "detected_at" not in f:
            f["outcome"] = "undetected"
            continue
        td = f["detected_at"]
        # the detecting node succeeding in the same tick counts (Localize rejects a phantom, picks a part)
        back = [t for p, new, t in status if p == f["by"] and new == "SUCCESS" and t >= td - 1e-9]
        back += [t for t in stowed_t + success_t if t > td]
        if back:
            t_back = min(back)
            f["recovered_at"] = t_back
            helped = any(td < t <= t_back + 1e-9 for t in resumed_t)
            f["outcome"] = "operator" if helped else "recovered"
        elif any(t > td for t in rejected_t):
            f["outcome"] = "rejected"
        elif any(t > td for t in advanced_t):
            # production resumed within the horizon: a part was picked or moved on after the
            # detection (a run that ends mid-cycle has no stow to show for it)
            t_back = min(t for t in advanced_t if t > td)
            f["recovered_at"] = t_back
            helped = any(td < t <= t_back + 1e-9 for t in resumed_t)
            f["outcome"] = "operator" if helped else "recovered"
        elif stopped:
            f["outcome"] = "stopped"
        else:
            f["outcome"] = "unrecovered"
    tree_nodes = next((d for k, t, n, d in events if k == "tree_nodes"), None)
    visited = sorted({p for p, new, t in status})
    acc = next((d for k, t, n, d in reversed(events) if k == "accounting"), {})
    return {
        "run_id": run_id, "journal": journal, "tree": run[0] if run else None,
        "seed": run[2] if run else None, "exit_reason": exit_reason,
        "exit_code": run[4] if run else None, "sim_s": run[5] if run else None,
        "wall_s": (run[7] - run[6]) if run and run[7] else None,
        "code_version": run[8] if run else None,
        "faults": list(injected.values()),
        "cycles": [{"idx": i, "duration_s": e - s, "outcome": o, "start_s": s, "end_s": e}
                   for i, s, e, o in cycles],
        "tree_name": tree_nodes.get("tree") if tree_nodes else None,
        "nodes": tree_nodes.get("nodes", []) if tree_nodes else [],
        "recovery": tree_nodes.get("recovery", []) if tree_nodes else [],
        "visited": visited,
        "parts_total": acc.get("parts_total"), "parts_lost": len(acc.get("lost") or []),
        "misplaced": len(acc.get("misplaced") or []), "flagged": acc.get("flagged", []),
        "violations": acc.get("violations", []), "stowed": acc.get("stowed", 0),
        "rejected": acc.get("rejected", 0),
        "safety": [d for k, t, n, d in events if k == "safety"],
        "symptoms": symptom_texts(events),
        # when the first part first reached each station: a run too short to finish a part still
        # shows how much a fault delayed the first cycle
        "milestones": {st: min((t for k, t, n, d in events if k == "part_state" and d.get("state") == st),
                               default=None)
                       for st in ("in_cup", "on_brush", "in_flipper", "stowed")},
        "operator": [dict(d, kind=k, t=t) for k, t, n, d in events
                     if k in ("operator_request", "operator_response")],
    }


def symptom_text(kind: str, data: dict) -> str | None:
    """The text a fault signature is matched against (None: the event is no symptom)."""
    if kind == "localized":
        rej = [r for r in data.get("rejected") or [] if r.get("implausible")]
        if not rej:
            return None
        return "localized rejected " + "; ".join(" ".join(r.get("reasons") or []) for r in rej)
    if kind not in ("failure", "fault", "part_state", "safety"):
        return None
    if kind == "part_state" and data.get("state") not in ("lost", "dropped"):
        return None
    return " ".join(str(x) for x in (
        kind, data.get("state", ""), data.get("error_kind", ""),
        f"[{data['device']}]" if data.get("device") else "", data.get("reason", ""),
        data.get("message", ""))).strip()


def symptom_texts(events: list) -> list[list]:
    out = []
    for k, t, n, d in events:
        text = symptom_text(k, d)
        if text is not None:
            out.append([round(t, 3), n, text[:300]])
    return out

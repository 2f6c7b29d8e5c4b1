"""`cell resume RUN_ID`: continue a run that was killed (or stopped) from what its journal knows.

The journal is the only source: the run's tree, cell config, seed and parameters (runs table),
and every `part_state` event of the run and of the runs it resumed (a chain). Parts already
stowed or rejected are not processed again; part tags go on from the highest one used.

In simulation the world is rebuilt from the cell config, so the resumed world is made to match the
journal before the first tick: each stowed (rejected) part whose simulated body is known
(`part_truth` events) is moved into the destination (reject) bin. Parts that were in the cup, on
the brush, in the flipper or lost when the run died are listed for the operator (on a real cell
they must be checked by hand); in simulation they are back in the origin bin and are processed
again under new tags, and the new run's accounting starts from the old states.
"""
from __future__ import annotations

import itertools
import json
import re
import sqlite3
import sys
from pathlib import Path
from typing import Any

import numpy as np

from .accounting import FINAL


def journal_state(journal: str, run_id: int) -> dict:
    """What the journal knows about RUN_ID (and the runs it resumed)."""
    db = sqlite3.connect(journal, timeout=30)
    try:
        row = db.execute("SELECT tree_file, config_file, seed, params, end_wall, exit_reason FROM runs "
                         "WHERE id=?", (run_id,)).fetchone()
        if row is None:
            raise LookupError(f"no run {run_id} in {journal}")
        chain, cur = [], run_id
        while cur is not None and cur not in chain:
            chain.append(cur)
            r = db.execute("SELECT data FROM events WHERE run=? AND kind='resumed_from'", (cur,)).fetchone()
            cur = json.loads(r[0]).get("run") if r else None
        parts: dict[str, dict] = {}
        truth: dict[str, str] = {}
        for rid in reversed(chain):
            for kind, t, node, data in db.execute(
                    "SELECT kind, sim_t, node, data FROM events WHERE run=? AND kind IN "
                    "('part_state','part_truth','resume_state') ORDER BY rowid", (rid,)):
                d = json.loads(data or "{}")
                if kind == "part_truth":
                    truth[d["part"]] = d["sim_part"]
                elif kind == "part_state" and d.get("part"):
                    parts[d["part"]] = {"state": d.get("state"), "place": d.get("place"), "t": t,
                                        "run": rid}
    finally:
        db.close()
    params = json.loads(row[3] or "{}")
    return {"run": run_id, "chain": chain, "tree": row[0], "cell": row[1], "seed": row[2],
            "params": params, "ended": row[4] is not None, "exit_reason": row[5],
            "parts": parts, "truth": truth}


def _tag_number(tag: str) -> int:
    m = re.search(r"(\d+)$", tag)
    return int(m.group(1)) if m else 0


class ResumeWorld:
    """Device wrapper: makes the rebuilt simulated world match the journal (once)."""

    def __init__(self, state: dict):
        self.state = state
        self.done = False
        self.moved: list[tuple[str, str]] = []

    def __call__(self, name: str, device: Any) -> Any:
        w = getattr(device, "world", None)
        if not self.done and w is not None and getattr(w, "scene", None) is not None:
            self.done = True
            self.apply(w)
        return device

    def apply(self, world: Any) -> None:
        import pybullet as p
        scene = world.scene
        k = {"stowed": 0, "rejected": 0}
        for tag, st in self.state["parts"].items():
            if st["state"] not in FINAL:
                continue
            pid = self.state["truth"].get(tag)
            part = scene.parts.get(pid) if pid else None
            station = scene.stations.get("destination_bin" if st["state"] == "stowed" else "reject_bin")
            if part is None or station is None:
                continue
            scene.thaw(part.body)    # a fixed body (pinned in the pile, frozen in a bin): free it
            reg = station.regions["area"]
            i = k[st["state"]]
            k[st["state"]] += 1
            # lay the part flat, its long side along the bin's long side, side by side across
            # the bin (3 per layer, layers 3 cm apart): no wall penetration that would eject it
            ext = np.asarray(reg.hi[:2]) - np.asarray(reg.lo[:2])
            along = 0 if ext[0] >= ext[1] else 1
            dims = np.asarray(getattr(part.model, "dims", (0.1, 0.05, 0.02))[:2], float)
            width = float(min(dims))
            room = max(0.0, (ext[1 - along] - 3 * width) / 4)
            c = (np.asarray(reg.lo[:2]) + np.asarray(reg.hi[:2])) / 2
            offset = ((i % 3) - 1) * (width + room)
            c[1 - along] += offset
            z = reg.lo[2] + 0.03 + 0.03 * (i // 3)
            yaw = (0.0 if dims[0] >= dims[1] else np.pi / 2) + (0.0 if along == 0 else np.pi / 2)
            q = p.getQuaternionFromEuler((0.0, 0.0, yaw))
            p.resetBasePositionAndOrientation(part.body, (float(c[0]), float(c[1]), z), q,
                                              physicsClientId=world.client)
            p.resetBaseVelocity(part.body, (0, 0, 0), (0, 0, 0), physicsClientId=world.client)
            self.moved.append((tag, pid))


def resume(run_id: int, journal: str, *, cycles: int | None = None, max_sim_s: float | None = None,
           log: Any = None, extra_wrappers: list | None = None) -> tuple[Any, dict]:
    from .runner import run_tree
    state = journal_state(journal, run_id)
    done = {t: s for t, s in state["parts"].items() if s["state"] in FINAL}
    open_parts = {t: s for t, s in state["parts"].items() if s["state"] not in FINAL}
    fix = ResumeWorld(state)
    next_tag = max([_tag_number(t) for t in state["parts"]] + [0]) + 1

    def on_run(run: Any) -> None:
        ctx = run.context
        ctx.services["decaking.part_counter"] = itertools.count(next_tag)
        ctx.emit("resumed_from", run=run_id, stowed=sorted(t for t, s in done.items() if s["state"] == "stowed"),
                 rejected=sorted(t for t, s in done.items() if s["state"] == "rejected"),
                 open=open_parts, moved=fix.moved)
        for tag, s in open_parts.items():
            ctx.emit("operator_check", part=tag, message=f"{tag} was {s['state']} at {s['place']} when "
                     f"run {run_id} ended: check it by hand")
        acc = _accounting_of(run)
        if acc is not None:
            acc.preload(done, {t: v for t, v in state["truth"].items() if t in done})

    result = run_tree(state["tree"], state["cell"], seed=state["seed"], cycles=cycles,
                      params=state["params"], params_from_cli=False, journal_path=journal,
                      device_wrappers=[fix, *(extra_wrappers or [])], on_run=on_run,
                      max_sim_s=max_sim_s, handle_signals=True, log=log)
    return result, state


def _accounting_of(run: Any) -> Any:
    """The run's PartAccounting (the runner installs it as an event tap)."""
    return getattr(run.context, "accounting", None)


def add_subcommand(subparsers: Any) -> None:
    p = subparsers.add_parser("resume", help="continue a killed run from its journal",
                              description="Continue RUN_ID: same tree, cell, seed and parameters; "
                                          "parts the journal knows as stowed or rejected are not "
                                          "processed again.")
    p.add_argument("run_id", type=int)
    p.add_argument("--journal", default="runs/journal.db")
    p.add_argument("--cycles", type=int, default=None)
    p.add_argument("--max-sim-s", type=float, default=None)
    p.add_argument("--dry-run", action="store_true", help="print what the journal knows, run nothing")
    p.set_defaults(func=cmd_resume)


def cmd_resume(args: Any) -> int:
    if not Path(args.journal).is_file():
        print(f"cell resume: no journal at {args.journal}", file=sys.stderr)
        return 2
    try:
        state = journal_state(args.journal, args.run_id)
    except (LookupError, sqlite3.Error) as e:
        print(f"cell resume: {e}", file=sys.stderr)
        return 2
    done = sorted(t for t, s in state["parts"].items() if s["state"] in FINAL)
    open_parts = {t: s for t, s in state["parts"].items() if s["state"] not in FINAL}
    print(f"run {args.run_id} ({'ended: ' + str(state['exit_reason']) if state['ended'] else 'killed'}): "
          f"{len(done)} parts done ({', '.join(done) or 'none'}), {len(open_parts)} open")
    for t, s in open_parts.items():
        print(f"  operator: {t} was {s['state']} at {s['place']}: check it by hand")
    if args.dry_run:
        return 0
    result, _ = resume(args.run_id, args.journal, cycles=args.cycles, max_sim_s=args.max_sim_s,
                       log=lambda m: print(m, flush=True))
    print(f"run {result.run_id} (resumes {args.run_id}): {result.exit_reason} (exit {result.exit_code})")
    return result.exit_code

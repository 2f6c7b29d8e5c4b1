"""Operator requests: a running cell asks, a person answers with a command.

    cell operator RUN_ID                      # the run's pending requests (message, answers)
    cell operator RUN_ID resume --note "cup cleaned"
    cell operator RUN_ID abort --note "bin jammed, stopping the shift"

The `OperatorPause` leaf (behaviors/generic.py) journals an `operator_request` event (request id,
message, answers) and stays RUNNING. `cell operator ... resume|abort` writes the answer into the
run's journal database, table `operator_inbox` (a second writer: the journal runs in WAL mode and
both sides wait for the other's short transactions). The leaf polls the inbox, journals
`operator_response` with the run's clock and ends: resume -> SUCCESS, abort -> FAILURE.

The inbox is a mailbox, not the record: what the cell did with an answer is in the events table,
written by the run itself. Unattended runs (fault campaigns) use `AutoOperator`, which answers
every request after a delay on the run's clock with a fixed action, through the same leaf.
"""
from __future__ import annotations

import sqlite3
import sys
import time
from pathlib import Path
from typing import Any

INBOX_SCHEMA = """
CREATE TABLE IF NOT EXISTS operator_inbox (
  run INTEGER, request TEXT, action TEXT, note TEXT, user TEXT, wall REAL)"""
ACTIONS = ("resume", "abort")


class OperatorError(Exception):
    """A command the operator gave cannot be carried out (clear message, no traceback)."""


class JournalInbox:
    """What the running cell reads: answers posted for its run. The database is read at most
    every `min_interval_s` of wall time (a simulated cell ticks much faster than a person types);
    answers are kept per request until the leaf that asked takes its own."""

    def __init__(self, path: str, run_id: int, min_interval_s: float = 0.25):
        self.path, self.run_id = str(path), int(run_id)
        self.min_interval_s = float(min_interval_s)
        self._db: sqlite3.Connection | None = None
        self._last = 0
        self._next_read = 0.0
        self._answers: dict[str, dict] = {}

    def answer(self, request: str) -> dict | None:
        """The answer to `request` (once), or None."""
        if request not in self._answers and time.monotonic() >= self._next_read:
            self._next_read = time.monotonic() + self.min_interval_s
            for a in self._read():
                self._answers.setdefault(a["request"], a)   # the first answer counts
        return self._answers.pop(request, None)

    def _read(self) -> list[dict]:
        try:
            if self._db is None:
                self._db = sqlite3.connect(self.path, timeout=2.0, check_same_thread=False)
            rows = self._db.execute(
                "SELECT rowid, request, action, note, user FROM operator_inbox WHERE run=? AND rowid>? "
                "ORDER BY rowid", (self.run_id, self._last)).fetchall()
        except sqlite3.OperationalError:
            return []   # no answer posted yet (no table), or the database is busy: next poll
        if rows:
            self._last = rows[-1][0]
        return [{"request": r[1], "action": r[2], "note": r[3] or "", "user": r[4] or ""} for r in rows]

    def close(self) -> None:
        if self._db is not None:
            self._db.close()
            self._db = None


class AutoOperator:
    """A scripted operator for unattended runs: answers each request `delay_s` after it was made
    (the run's clock) with `action`. Wire with `on_run=auto.on_run` (it taps the event stream).

    With `hands` (default) and a simulated world, a resume to a request with `clear_station` does
    first what the request asks (sim_drivers/operator_hands.py: the parts on that station and the
    request's part go to the reject bin); the note says what was moved."""

    def __init__(self, action: str = "abort", delay_s: float = 5.0, note: str = "scripted operator",
                 hands: bool = True):
        if action not in ACTIONS:
            raise ValueError(f"operator action must be one of {', '.join(ACTIONS)}, not {action!r}")
        self.action, self.delay_s, self.note, self.hands = action, float(delay_s), note, bool(hands)
        self.context: Any = None
        self._due: list[tuple[float, str]] = []
        self._requests: dict[str, dict] = {}
        self.moved: list[dict] = []     # what the hands moved, over the run

    def describe(self) -> str:
        return f"scripted operator: {self.action} after {self.delay_s:g} s"

    def on_run(self, run: Any) -> None:
        from cell.faults.injector import add_event_tap
        self.context = run.context
        run.context.services["operator_inbox"] = self
        add_event_tap(run.context, self._tap)

    def _tap(self, kind: str, data: dict) -> None:
        if kind == "operator_request":
            request = str(data.get("request"))
            self._due.append((float(data.get("t", 0.0)) + self.delay_s, request))
            self._requests[request] = dict(data)

    def answer(self, request: str) -> dict | None:
        now = self.context.clock.now() if self.context is not None else float("inf")
        for t, r in self._due:
            if r == request and t <= now + 1e-9:
                self._due.remove((t, r))
                note = self.note
                if self.action == "resume":
                    done = self._do(self._requests.pop(r, {}))
                    note = f"{note}: {done}" if done else note
                return {"request": r, "action": self.action, "note": note, "user": "auto"}
        return None

    def _do(self, req: dict) -> str:
        """Carry out a clear_station request in the simulated world; what was done, in words."""
        station = req.get("clear_station")
        if not station or not self.hands:
            return ""
        acc = getattr(self.context, "accounting", None)
        world = getattr(acc, "world", None)
        if world is None:
            for dev in getattr(self.context, "devices", {}).values():
                world = getattr(dev, "world", None) or getattr(getattr(dev, "_inner", None), "world", None)
                if world is not None and getattr(world, "scene", None) is not None:
                    break
            else:
                return ""   # not simulated: nothing this operator can move
        from sim_drivers.operator_hands import clear_station
        truth = getattr(acc, "truth", {}) or {}
        tag = req.get("part")
        also = [truth[tag]] if tag in truth else []
        moved = clear_station(world, station, also)
        self.moved.extend(moved)
        if not moved:
            return f"nothing found on the {station}"
        by_part = {v: k for k, v in truth.items()}
        for m in moved:
            other = by_part.get(m["part"])
            if other and other != tag:
                # a part the journal knows, found on the station too: say where it went (the
                # request's own part is journaled by the OperatorPause that asked)
                self.context.emit("part_state", node="operator", part=other, state="rejected",
                                  place=m["to"], by="operator")
        return "took " + ", ".join(f"{by_part.get(m['part'], m['part'])} ({m['from']})"
                                   for m in moved) + f" to the {moved[0]['to']}"

    def close(self) -> None:
        pass


def inbox_for(context: Any) -> Any:
    """The run's inbox: one set up by a hook (AutoOperator), else the run's journal, else None
    (no journal: nobody can answer, the leaf says so)."""
    if "operator_inbox" in context.services:
        return context.services["operator_inbox"]
    path, run_id = getattr(context, "journal_path", None), getattr(context, "run_id", None)
    if not path or run_id is None:
        return None
    return context.service("operator_inbox", lambda: JournalInbox(path, run_id))


# --- the command side ---------------------------------------------------------------------------

def _open(journal: str) -> sqlite3.Connection:
    if not Path(journal).is_file():
        raise OperatorError(f"no journal at {journal} (give --journal PATH)")
    return sqlite3.connect(journal, timeout=10.0)


def requests(journal: str, run_id: int) -> tuple[dict, list[dict]]:
    """The run (id, ended, exit reason) and its operator requests, each with `answer` (None:
    pending) from the run's own `operator_response` events or, not yet taken, the inbox."""
    import json
    db = _open(journal)
    try:
        run = db.execute("SELECT id, end_wall, exit_reason FROM runs WHERE id=?", (run_id,)).fetchone()
        if run is None:
            last = db.execute("SELECT max(id) FROM runs").fetchone()[0]
            raise OperatorError(f"{journal} has no run {run_id} (last run: {last})")
        events = db.execute("SELECT kind, sim_t, node, data FROM events WHERE run=? AND kind IN "
                            "('operator_request', 'operator_response', 'operator_withdrawn') ORDER BY rowid",
                            (run_id,)).fetchall()
        try:
            posted = db.execute("SELECT request, action, note FROM operator_inbox WHERE run=? ORDER BY rowid",
                                (run_id,)).fetchall()
        except sqlite3.OperationalError:
            posted = []
    finally:
        db.close()
    reqs: dict[str, dict] = {}
    for kind, t, node, data in events:
        d = json.loads(data or "{}")
        rid = str(d.get("request"))
        if kind == "operator_request":
            reqs[rid] = {"request": rid, "t": t, "node": node, "message": d.get("message", ""),
                         "answers": d.get("answers", list(ACTIONS)), "answer": None, "posted": None}
        elif rid in reqs:
            reqs[rid]["answer"] = d.get("action") if kind == "operator_response" else "withdrawn"
    for rid, action, note in posted:
        if rid in reqs and reqs[rid]["posted"] is None:
            reqs[rid]["posted"] = action
    info = {"id": run[0], "ended": run[1] is not None, "exit_reason": run[2]}
    return info, list(reqs.values())


def post(journal: str, run_id: int, action: str, note: str = "", request: str | None = None,
         user: str = "") -> dict:
    """Answer the run's oldest pending request (or `request`). Raises OperatorError when there
    is nothing to answer."""
    if action not in ACTIONS:
        raise OperatorError(f"unknown answer {action!r}: use {' or '.join(ACTIONS)}")
    info, reqs = requests(journal, run_id)
    if info["ended"]:
        raise OperatorError(f"run {run_id} has ended ({info['exit_reason']}); to continue it: "
                            f"cell resume {run_id} --journal {journal}")
    open_ = [r for r in reqs if r["answer"] is None and r["posted"] is None]
    if request is not None:
        match = [r for r in open_ if r["request"] == request]
        if not match:
            raise OperatorError(f"run {run_id} has no pending request {request!r} "
                                f"(pending: {', '.join(r['request'] for r in open_) or 'none'})")
        target = match[0]
    elif not open_:
        raise OperatorError(f"run {run_id} has no pending operator request")
    else:
        target = open_[0]
    if action not in target["answers"]:
        raise OperatorError(f"request {target['request']} takes {', '.join(target['answers'])}, not {action!r}")
    db = _open(journal)
    try:
        db.execute(INBOX_SCHEMA)
        db.execute("INSERT INTO operator_inbox VALUES (?,?,?,?,?,?)",
                   (run_id, target["request"], action, note, user, time.time()))
        db.commit()
    finally:
        db.close()
    return target


def add_subcommand(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "operator", help="show or answer a running cell's operator requests",
        description="Without an answer: list the run's operator requests. With resume|abort: answer "
                    "the oldest pending request (the running cell polls its journal).")
    p.add_argument("run_id", type=int)
    p.add_argument("answer", nargs="?", choices=ACTIONS, default=None)
    p.add_argument("--note", default="", help="what the operator did or why (journaled)")
    p.add_argument("--request", default=None, help="answer this request id instead of the oldest")
    p.add_argument("--journal", default="runs/journal.db")
    p.set_defaults(func=cmd_operator)


def cmd_operator(args: Any) -> int:
    import getpass
    try:
        if args.answer is None:
            info, reqs = requests(args.journal, args.run_id)
            state = f"ended: {info['exit_reason']}" if info["ended"] else "running"
            print(f"run {args.run_id} ({state}): {len(reqs)} operator request(s)")
            for r in reqs:
                status = r["answer"] or (f"answered {r['posted']} (not yet taken)" if r["posted"] else "PENDING")
                print(f"  [{r['request']}] t={r['t']:.1f} s {r['node']}\n      {r['message']}\n"
                      f"      answers: {' | '.join(r['answers'])}; {status}")
            pending = [r for r in reqs if r["answer"] is None and r["posted"] is None]
            if pending and not info["ended"]:
                print(f"answer with: cell operator {args.run_id} resume|abort --note '...'"
                      + (f" --journal {args.journal}" if args.journal != "runs/journal.db" else ""))
            return 0
        try:
            user = getpass.getuser()
        except Exception:  # noqa: BLE001 -- no login name in a container: not important
            user = ""
        target = post(args.journal, args.run_id, args.answer, args.note, args.request, user)
        print(f"run {args.run_id}: {args.answer} sent for request [{target['request']}] "
              f"({target['message']})")
        return 0
    except OperatorError as e:
        print(f"cell operator: {e}", file=sys.stderr)
        return 1
    except sqlite3.Error as e:
        print(f"cell operator: cannot use the journal {args.journal}: {e}", file=sys.stderr)
        return 1

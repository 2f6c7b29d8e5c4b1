"""The run journal: one SQLite file (WAL mode) per cell, many runs.

Writes are buffered in memory and committed in small transactions (at most every `flush_s` of wall
time, at every cycle end, and when the run closes), so the tick never waits on the disk for each
status change, and a process killed with SIGKILL leaves a consistent file holding everything up to
the last commit (SQLite's WAL makes each commit atomic). A run whose `end_wall` is NULL was killed.

Schema (see docs/executive.md):
  runs(id, tree_file, tree_hash, tree_content, config_file, config_hash, config_content, seed,
       params, code_version, start_wall, end_wall, sim_end, ticks, cycles, exit_reason, exit_code)
  node_status(run, tick, sim_t, wall_t, path, type, old, new)
  events(run, tick, sim_t, wall_t, kind, node, data)        -- data is JSON
  faults(run, tick, sim_t, wall_t, node, kind, device, message, code, data)
  cycles(run, idx, start_sim, end_sim, start_wall, end_wall, outcome)
"""
from __future__ import annotations

import json
import sqlite3
import subprocess
import time
from functools import lru_cache
from pathlib import Path
from typing import Any

SCHEMA = """
CREATE TABLE IF NOT EXISTS runs (
  id INTEGER PRIMARY KEY AUTOINCREMENT,
  tree_file TEXT, tree_hash TEXT, tree_content TEXT,
  config_file TEXT, config_hash TEXT, config_content TEXT,
  seed INTEGER, params TEXT, code_version TEXT,
  start_wall REAL, end_wall REAL, sim_end REAL, ticks INTEGER, cycles INTEGER,
  exit_reason TEXT, exit_code INTEGER);
CREATE TABLE IF NOT EXISTS node_status (
  run INTEGER, tick INTEGER, sim_t REAL, wall_t REAL, path TEXT, type TEXT, old TEXT, new TEXT);
CREATE TABLE IF NOT EXISTS events (
  run INTEGER, tick INTEGER, sim_t REAL, wall_t REAL, kind TEXT, node TEXT, data TEXT);
CREATE TABLE IF NOT EXISTS faults (
  run INTEGER, tick INTEGER, sim_t REAL, wall_t REAL, node TEXT, kind TEXT, device TEXT,
  message TEXT, code TEXT, data TEXT);
CREATE TABLE IF NOT EXISTS cycles (
  run INTEGER, idx INTEGER, start_sim REAL, end_sim REAL, start_wall REAL, end_wall REAL,
  outcome TEXT);
CREATE INDEX IF NOT EXISTS node_status_run ON node_status(run, path);
CREATE INDEX IF NOT EXISTS events_run ON events(run, kind);
"""


@lru_cache(maxsize=1)
def code_version() -> str:
    """`git describe --always --dirty` of the source tree, else the package version."""
    root = Path(__file__).resolve().parent.parent
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], cwd=root,
                             capture_output=True, text=True, timeout=3)
        if out.returncode == 0 and out.stdout.strip():
            return "git:" + out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        from importlib.metadata import version
        return "powdercell " + version("powdercell")
    except Exception:  # noqa: BLE001 -- not installed: still journal something
        return "unknown"


def _json_default(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    if hasattr(o, "model_dump"):
        return o.model_dump()
    if hasattr(o, "__dict__"):
        return {k: v for k, v in vars(o).items() if not k.startswith("_")}
    return str(o)


def to_json(data: Any) -> str:
    return json.dumps(data, default=_json_default, separators=(",", ":"))


class Journal:
    """Append-only writer for one run at a time (the runner owns it)."""

    def __init__(self, path: str | Path, flush_s: float = 0.25, max_rows: int = 2000):
        self.path = str(path)
        Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self.db = sqlite3.connect(self.path, timeout=10.0, isolation_level=None,
                                  check_same_thread=False)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=NORMAL")
        self.db.executescript(SCHEMA)
        self.flush_s = flush_s
        self.max_rows = max_rows
        self.run_id: int | None = None
        self._status: list[tuple] = []
        self._events: list[tuple] = []
        self._faults: list[tuple] = []
        self._cycles: list[tuple] = []
        self._last_flush = time.monotonic()
        self.tick = 0  # the runner keeps this current so events carry their tick
        self.sim_now = lambda: 0.0

    def start_run(self, *, tree_file: str, tree_hash: str, tree_content: str, config_file: str,
                  config_hash: str, config_content: str, seed: int, params: dict) -> int:
        cur = self.db.execute(
            "INSERT INTO runs (tree_file, tree_hash, tree_content, config_file, config_hash,"
            " config_content, seed, params, code_version, start_wall) VALUES (?,?,?,?,?,?,?,?,?,?)",
            (tree_file, tree_hash, tree_content, config_file, config_hash, config_content, seed,
             to_json(params), code_version(), time.time()))
        self.run_id = int(cur.lastrowid)
        return self.run_id

    # --- buffered writes (called from the tick) ---------------------------------------------
    def status(self, tick: int, sim_t: float, wall_t: float, path: str, type_: str, old: str,
               new: str) -> None:
        self._status.append((self.run_id, tick, sim_t, wall_t, path, type_, old, new))

    def event(self, kind: str, data: dict) -> None:
        """RunContext's event sink: `data` holds t (sim time), node and the payload."""
        data = dict(data)
        sim_t = data.pop("t", None)
        if sim_t is None:
            sim_t = self.sim_now()
        node = data.pop("node", None)
        wall = time.time()
        payload = to_json(data)
        self._events.append((self.run_id, self.tick, sim_t, wall, kind, node, payload))
        if kind == "fault":
            self._faults.append((self.run_id, self.tick, sim_t, wall, node, data.get("error_kind"),
                                 data.get("device"), data.get("message"),
                                 None if data.get("code") is None else str(data.get("code")), payload))

    def cycle(self, idx: int, start_sim: float, end_sim: float, start_wall: float, end_wall: float,
              outcome: str) -> None:
        self._cycles.append((self.run_id, idx, start_sim, end_sim, start_wall, end_wall, outcome))

    @property
    def pending(self) -> int:
        return len(self._status) + len(self._events) + len(self._cycles)

    def maybe_flush(self) -> None:
        """Commit if the buffer is big or old enough (called every tick: keep it cheap)."""
        if self._status or self._events or self._cycles:
            if (len(self._status) + len(self._events) >= self.max_rows
                    or time.monotonic() >= self._last_flush + self.flush_s):
                self.flush()

    def flush(self) -> None:
        """Commit everything buffered in one transaction. The buffers are swapped out first, so
        events emitted meanwhile (e.g. from an adapter's thread) land in the next batch."""
        status, events, faults, cycles = self._status, self._events, self._faults, self._cycles
        if not (status or events or faults or cycles):
            self._last_flush = time.monotonic()
            return
        self._status, self._events, self._faults, self._cycles = [], [], [], []
        db = self.db
        db.execute("BEGIN")
        try:
            if status:
                db.executemany("INSERT INTO node_status VALUES (?,?,?,?,?,?,?,?)", status)
            if events:
                db.executemany("INSERT INTO events VALUES (?,?,?,?,?,?,?)", events)
            if faults:
                db.executemany("INSERT INTO faults VALUES (?,?,?,?,?,?,?,?,?,?)", faults)
            if cycles:
                db.executemany("INSERT INTO cycles VALUES (?,?,?,?,?,?,?)", cycles)
            db.execute("COMMIT")
        except BaseException:
            db.execute("ROLLBACK")
            # keep the rows for the next attempt (e.g. the database was locked for too long)
            self._status[:0], self._events[:0] = status, events
            self._faults[:0], self._cycles[:0] = faults, cycles
            raise
        self._last_flush = time.monotonic()

    def end_run(self, *, exit_reason: str, exit_code: int, sim_end: float, ticks: int,
                cycles: int) -> None:
        self.flush()
        self.db.execute("UPDATE runs SET end_wall=?, sim_end=?, ticks=?, cycles=?, exit_reason=?,"
                        " exit_code=? WHERE id=?",
                        (time.time(), sim_end, ticks, cycles, exit_reason, exit_code, self.run_id))

    def close(self) -> None:
        try:
            self.flush()
        finally:
            self.db.close()


def open_readonly(path: str | Path) -> sqlite3.Connection:
    """Open a journal for reading (reports); raises FileNotFoundError if it does not exist."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no journal at {p}")
    db = sqlite3.connect(str(p), timeout=10.0)
    db.row_factory = sqlite3.Row
    return db

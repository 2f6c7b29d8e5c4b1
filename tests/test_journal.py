"""The journal under SIGKILL and SIGINT, with real subprocesses."""
from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from cell.report import build_report
from cell.journal import Journal, open_readonly

ROOT = Path(__file__).resolve().parent.parent
PY = sys.executable


def _wait_rows(db_path: Path, table: str, proc: subprocess.Popen, timeout: float = 20.0) -> int:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            raise AssertionError(f"run exited early: {proc.communicate()}")
        if db_path.exists():
            try:
                db = sqlite3.connect(str(db_path), timeout=1.0)
                n = db.execute(f"select count(*) from {table}").fetchone()[0]
                db.close()
                if n > 0:
                    return n
            except sqlite3.OperationalError:
                pass
        time.sleep(0.1)
    raise AssertionError("no journal rows appeared")


def test_sigkill_leaves_consistent_journal(tmp_path):
    tree = tmp_path / "loop.yaml"
    tree.write_text(textwrap.dedent("""
        root:
          sequence:
            children:
              - Wait: {seconds: 0.1}
              - EmitEvent: {kind: tick_event}
    """))
    j = tmp_path / "j.db"
    proc = subprocess.Popen([PY, "-m", "cell.cli", "run", str(tree), "--cell",
                             "trees/examples/sim_nodevices.yaml", "--journal", str(j), "--realtime"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_rows(j, "cycles", proc)
        time.sleep(0.3)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    db = open_readonly(j)
    assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    run = db.execute("select * from runs").fetchone()
    assert run["end_wall"] is None and run["exit_reason"] is None  # killed: never closed
    rep = build_report(db, run["id"])
    assert rep["cycles"]["count"] >= 1
    # every committed cycle has its status rows and events: commits are whole transactions
    n_ev = db.execute("select count(*) from events where kind='tick_event'").fetchone()[0]
    assert n_ev >= rep["cycles"]["count"]
    assert rep["nodes"]["sequence/Wait"]["duration_s"]["min"] == pytest.approx(0.1)


FAKE_RUN = """
import sys, json
sys.path.insert(0, "tests")
import executive_fakes as fk
fk.install_adapter()
from cell.runner import run_tree
res = run_tree(sys.argv[1], sys.argv[2], journal_path=sys.argv[3], realtime=True, handle_signals=True)
dev = fk.FakeMover.instances[0]
print(json.dumps({"code": res.exit_code, "reason": res.exit_reason, "stops": dev.stops,
                  "cancels": [j.cancel_count for j in dev.jobs], "closes": dev.closes,
                  "halts": fk._Tracker.halts}))
sys.exit(res.exit_code)
"""


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_signal_halts_tree_and_closes_journal(tmp_path, sig, code):
    import json
    cell = tmp_path / "cell.yaml"
    cell.write_text("name: t\ntick_hz: 20\nclock: sim\ndevices:\n  mover: {driver: fake.mover}\n")
    tree = tmp_path / "t.yaml"
    tree.write_text(textwrap.dedent("""
        root:
          parallel:
            children:
              - FakeMove: {name: move, seconds: 1000}
              - Hold: {name: hold}
    """))
    j = tmp_path / "j.db"
    script = tmp_path / "run.py"
    script.write_text(FAKE_RUN)
    proc = subprocess.Popen([PY, str(script), str(tree), str(cell), str(j)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_rows(j, "node_status", proc)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    info = json.loads(out.strip().splitlines()[-1])
    assert info["stops"] == 1 and info["cancels"] == [1] and info["closes"] == 1
    assert info["halts"] == {"hold": 1}
    db = open_readonly(j)
    run = db.execute("select * from runs").fetchone()
    assert run["exit_code"] == code and "interrupted" in run["exit_reason"]
    halted = db.execute("select path from node_status where old='RUNNING' and new='INVALID' order by path").fetchall()
    assert [h[0] for h in halted] == ["parallel", "parallel/hold", "parallel/move"]
    assert db.execute("select count(*) from events where kind='halt'").fetchone()[0] == 1


def test_journal_batches_and_flushes(tmp_path):
    j = Journal(tmp_path / "j.db", flush_s=3600, max_rows=10)
    j.start_run(tree_file="t", tree_hash="h", tree_content="", config_file="c", config_hash="h",
                config_content="", seed=1, params={})
    for i in range(9):
        j.status(i, i * 0.1, 0.0, "a", "Wait", "INVALID", "RUNNING")
    j.maybe_flush()
    other = sqlite3.connect(str(tmp_path / "j.db"))
    assert other.execute("select count(*) from node_status").fetchone()[0] == 0  # still buffered
    j.status(9, 0.9, 0.0, "a", "Wait", "RUNNING", "SUCCESS")
    j.maybe_flush()
    assert other.execute("select count(*) from node_status").fetchone()[0] == 10
    j.event("fault", {"t": 1.0, "node": "a", "error_kind": "timeout", "device": "arm",
                      "message": "no answer", "code": None})
    j.end_run(exit_reason="x", exit_code=0, sim_end=1.0, ticks=10, cycles=0)
    j.close()
    assert other.execute("select kind, device from faults").fetchone() == ("timeout", "arm")
    assert other.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_cli_ctrl_c_exit_code_and_message(tmp_path):
    tree = tmp_path / "long.yaml"
    tree.write_text("root: {Wait: {name: long_wait, seconds: 600}}\n")
    j = tmp_path / "j.db"
    proc = subprocess.Popen([PY, "-m", "cell.cli", "run", str(tree), "--cell",
                             "trees/examples/sim_nodevices.yaml", "--journal", str(j), "--realtime"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_rows(j, "node_status", proc)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130
    assert "interrupted (SIGINT) (exit 130)" in err and "Traceback" not in err
    db = open_readonly(j)
    assert db.execute("select new from node_status where path='long_wait' order by rowid").fetchall()[-1][0] == "INVALID"

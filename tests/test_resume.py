"""Crash safety: after SIGKILL the journal is intact and `cell resume` continues from it."""
from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cell.resume import ResumeWorld, journal_state, resume

ROOT = Path(__file__).resolve().parent.parent
TREE = """\
tree: parts_demo
root:
  sequence:
    name: main
    children:
      - EmitEvent: {name: pick_1, kind: part_state, data: {part: part-1, state: in_cup, place: cup}}
      - EmitEvent: {name: stow_1, kind: part_state, data: {part: part-1, state: stowed, place: destination_bin}}
      - EmitEvent: {name: pick_2, kind: part_state, data: {part: part-2, state: in_cup, place: cup}}
      - Wait: {name: long_brush, seconds: 1000}
"""


def _events(db: str, run: int, kind: str) -> list:
    con = sqlite3.connect(db)
    try:
        return list(con.execute("SELECT data FROM events WHERE run=? AND kind=?", (run, kind)))
    finally:
        con.close()


def test_sigkill_leaves_an_intact_journal_and_resume_knows_the_stowed_part(tmp_path):
    tree = tmp_path / "t.yaml"
    tree.write_text(TREE)
    db = str(tmp_path / "j.db")
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "run", str(tree), "--cell",
                             str(ROOT / "trees" / "examples" / "sim_nodevices.yaml"), "--realtime",
                             "--journal", db, "--quiet"], cwd=ROOT, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            time.sleep(0.3)
            if Path(db).exists():
                try:
                    if len(_events(db, 1, "part_state")) >= 3:
                        break
                except sqlite3.Error:
                    pass
        else:
            pytest.fail("the run never journaled its part events")
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert con.execute("SELECT end_wall FROM runs WHERE id=1").fetchone()[0] is None   # killed
    con.close()
    st = journal_state(db, 1)
    assert not st["ended"]
    assert st["parts"]["part-1"]["state"] == "stowed"
    assert st["parts"]["part-2"]["state"] == "in_cup"
    result, _ = resume(1, db, max_sim_s=0.2)
    assert result.run_id == 2
    import json
    resumed = json.loads(_events(db, 2, "resumed_from")[0][0])
    assert resumed["run"] == 1 and resumed["stowed"] == ["part-1"] and "part-2" in resumed["open"]
    checks = [json.loads(d) for (d,) in _events(db, 2, "operator_check")]
    assert checks and checks[0]["part"] == "part-2"
    # the resumed run starts from the journal: this generic tree "picks" part-1 again, which the
    # accounting refuses (a stowed part is final)
    viol = [json.loads(d)["message"] for (d,) in _events(db, 2, "accounting_violation")]
    assert any("part-1 cannot go from stowed" in v for v in viol)
    # a resume of the resume follows the chain back to run 1
    assert journal_state(db, 2)["chain"] == [2, 1]


def test_resume_world_moves_stowed_parts_into_the_destination_bin():
    from cell.clock import SimClock
    from sim_drivers.world import SimWorld
    world = SimWorld({"scene": {"layout": "decaking", "parts": {"insole": 2}, "powder": {"enabled": False},
                                "spawn": {"settle_s": 0.5}}}, SimClock(), seed=3)
    try:
        scene = world.scene
        pid = sorted(scene.parts)[0]
        assert scene.locate(pid) == "origin_bin"
        fix = ResumeWorld({"parts": {"part-1": {"state": "stowed", "place": "destination_bin"},
                                     "part-2": {"state": "in_cup", "place": "cup"}},
                           "truth": {"part-1": pid}})
        fix.apply(world)
        for _ in range(250):                                 # 1 s: it settles in the bin
            world.substep()
        assert scene.locate(pid) == "destination_bin"
        assert fix.moved == [("part-1", pid)]
        other = sorted(scene.parts)[1]
        assert scene.locate(other) == "origin_bin"       # not done: processed again
    finally:
        world.close()


def test_resume_cli_errors(tmp_path, capsys):
    from cell.cli import main
    assert main(["resume", "3", "--journal", str(tmp_path / "none.db")]) == 2
    assert "no journal" in capsys.readouterr().err

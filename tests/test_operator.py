"""Operator pause: a running cell asks, `cell operator RUN_ID resume|abort` answers it."""
from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cell.cli import main as cli
from cell.operator import AutoOperator, OperatorError, post, requests
from cell.runner import run_tree

ROOT = Path(__file__).resolve().parent.parent

TREE = """\
tree: pause_demo
root:
  sequence:
    name: main
    children:
      - Log: {name: before, message: "working"}
      - OperatorPause: {name: ask, message: "cup worn: replace it, then resume"}
      - Log: {name: after, message: "resumed"}
"""
CELL_SIM = "name: io-only\ntick_hz: 50\nclock: sim\nseed: 1\ndevices:\n  io: {driver: sim.io}\n"


def events(journal, kind):
    db = sqlite3.connect(journal)
    try:
        return [(t, n, json.loads(d)) for t, n, d in
                db.execute("SELECT sim_t, node, data FROM events WHERE kind=? ORDER BY rowid", (kind,))]
    finally:
        db.close()


@pytest.fixture()
def files(tmp_path):
    (tmp_path / "t.yaml").write_text(TREE)
    (tmp_path / "sim.yaml").write_text(CELL_SIM)
    return tmp_path


@pytest.mark.parametrize("action", ["resume", "abort"])
def test_scripted_operator_answers_through_the_leaf(files, action):
    auto = AutoOperator(action, delay_s=2.0, note="checked")
    j = str(files / f"{action}.db")
    res = run_tree(files / "t.yaml", files / "sim.yaml", cycles=1, journal_path=j, on_run=auto.on_run,
                   max_sim_s=30.0, handle_signals=False)
    req, = events(j, "operator_request")
    resp, = events(j, "operator_response")
    assert req[2]["message"] == "cup worn: replace it, then resume" and req[1].endswith("main/ask")
    assert resp[2]["action"] == action and resp[2]["note"] == "checked"
    assert resp[0] - req[0] == pytest.approx(2.0, abs=0.05)          # waited on the run's clock
    logs = [d["message"] for _, _, d in events(j, "log")]
    if action == "resume":
        assert res.exit_code == 0 and logs == ["working", "resumed"]
    else:
        assert res.exit_reason == "operator aborted: checked" and logs == ["working"]


def test_no_answer_times_out_with_the_configured_answer(files):
    (files / "t2.yaml").write_text(TREE.replace('then resume"}', 'then resume", timeout_s: 1.5}'))
    j = str(files / "to.db")
    res = run_tree(files / "t2.yaml", files / "sim.yaml", cycles=1, journal_path=j, max_sim_s=10.0,
                   handle_signals=False)
    resp, = events(j, "operator_response")
    assert resp[2]["action"] == "abort" and resp[2]["user"] == "timeout"
    assert res.exit_reason.startswith("operator aborted")


def test_commands_refuse_what_cannot_be_answered(files, capsys):
    j = str(files / "done.db")
    run_tree(files / "t.yaml", files / "sim.yaml", cycles=1, journal_path=j,
             on_run=AutoOperator("resume", 0.1).on_run, max_sim_s=5.0, handle_signals=False)
    with pytest.raises(OperatorError, match="has ended"):
        post(j, 1, "resume")
    with pytest.raises(OperatorError, match="no run 7"):
        requests(j, 7)
    assert cli(["operator", "1", "resume", "--journal", str(files / "missing.db")]) == 1
    assert "no journal at" in capsys.readouterr().err
    assert cli(["operator", "1", "--journal", j]) == 0
    out = capsys.readouterr().out
    assert "cup worn" in out and "resume" in out


def test_subprocess_run_pauses_and_a_command_resumes_it(files):
    j = str(files / "live.db")
    proc = subprocess.Popen([sys.executable, "-m", "cell.cli", "run", str(files / "t.yaml"), "--cell",
                             str(files / "sim.yaml"), "--realtime", "--cycles", "1", "--journal", j,
                             "--max-sim-s", "60"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 40
        pending = []
        while time.monotonic() < deadline and not pending and proc.poll() is None:
            time.sleep(0.3)
            try:
                _, reqs = requests(j, 1)
            except (OperatorError, sqlite3.Error):
                continue
            pending = [r for r in reqs if r["answer"] is None]
        if not pending:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail(f"the run never asked the operator: {proc.communicate()[0][-2000:]}")
        time.sleep(1.0)
        assert proc.poll() is None                       # paused: still running, waiting
        assert cli(["operator", "1", "--journal", j]) == 0
        assert cli(["operator", "1", "resume", "--note", "cup replaced", "--journal", j]) == 0
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    assert proc.returncode == 0, out
    assert "OPERATOR [ask#1]: cup worn" in out and f"cell operator 1 resume|abort --journal {j}" in out
    resp, = events(j, "operator_response")
    assert resp[2]["action"] == "resume" and resp[2]["note"] == "cup replaced" and resp[2]["waited_s"] > 1.0
    assert [d["message"] for _, _, d in events(j, "log")] == ["working", "resumed"]
    with pytest.raises(OperatorError, match="has ended"):
        post(j, 1, "abort")


class FakeArm:
    kind = "arm"

    def __init__(self):
        self.stopped = True
        self.resets = 0

    def state(self):
        from drivers.types import ArmState, Pose
        return ArmState(Pose((0.3, 0, 0.3), (1, 0, 0, 0)), (0.0,) * 6, (0.0,) * 6, 0.0, self.stopped)

    def reset_protective_stop(self):
        self.resets += 1
        self.stopped = False

    def stop(self):
        pass


def test_reset_protective_stop_refused_while_the_estop_is_pressed():
    import py_trees

    from behaviors.operator import ResetProtectiveStop
    from cell.clock import SimClock
    from cell.context import RunContext
    from drivers.safety import SafetySupervisor
    sup = SafetySupervisor({})
    arm = FakeArm()
    ctx = RunContext({"arm": sup.wrap("arm", arm)}, SimClock())
    sup.attach(ctx)
    node = ResetProtectiveStop("reset_arm", ResetProtectiveStop.Params(), ctx)
    sup.estop_pressed, sup.halted = True, "emergency stop"
    node.tick_once()
    assert node.status == py_trees.common.Status.FAILURE and arm.resets == 0
    assert any(k == "fault" and "still pressed" in d.get("message", "") for k, d in ctx.events)
    sup.estop_pressed = False
    node.tick_once()
    assert node.status == py_trees.common.Status.SUCCESS and arm.resets == 1 and sup.halted is None
    assert [d["was_stopped"] for k, d in ctx.events if k == "protective_stop_reset"] == [True]

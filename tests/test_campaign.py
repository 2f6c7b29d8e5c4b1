"""`cell campaign`: parallel processes, the summary, the report files; Ray when it starts in time."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from cell.campaign import format_report, make_jobs, run_jobs, summarize, validate_inputs, write_png
from cell.cli import main as cli

ROOT = Path(__file__).resolve().parent.parent

TREE = """\
tree: estop_demo
root:
  selector:
    name: main
    children:
      - sequence:
          name: work
          children:
            - Wait: {name: step, seconds: 1.0}
      - Log: {name: recover, message: "the work failed"}
"""
CELL = """\
name: io-only
tick_hz: 50
clock: sim
seed: 1
safety: {estop_input: estop}
devices:
  io: {driver: sim.io}
"""
ESTOP = "scenario: estop_early\nfaults:\n  - type: estop\n    when: {at_s: 0.3}\n    duration_s: 0.2\n"
UNPLUG = ("scenario: io_unplugged\nfaults:\n  - type: device_disconnect\n    device: io\n"
          "    when: {at_s: 0.2}\n")


@pytest.fixture()
def files(tmp_path):
    (tmp_path / "t.yaml").write_text(TREE)
    (tmp_path / "c.yaml").write_text(CELL)
    (tmp_path / "estop.yaml").write_text(ESTOP)
    (tmp_path / "unplug.yaml").write_text(UNPLUG)
    return tmp_path


def test_two_processes_detect_and_report(files, tmp_path):
    jobs = make_jobs([str(files / "estop.yaml"), str(files / "unplug.yaml")], str(files / "t.yaml"),
                     str(files / "c.yaml"), 1, 5, tmp_path / "out", baseline=1, cycles=1, max_sim_s=3.0)
    results = run_jobs(jobs, n_jobs=2)
    assert not [r for r in results if "error" in r], results
    s = summarize(results)
    assert s["faults_injected"] == 2 and s["faults_detected"] == 2
    by = s["by_type"]
    assert by["estop"]["detected"] == 1 and by["device_disconnect"]["detected"] == 1
    # the unplugged e-stop input safe-stops the cell: the run ends by a stop
    assert by["device_disconnect"]["stopped"] == 1
    cov = s["coverage"]["estop_demo"]
    assert "main/recover" in cov["recovery_never_exercised"]
    assert 0 < s["node_coverage_pct"] <= 100
    assert s["cycle_time_s"]["baseline_n"] == 1
    text = format_report(s)
    assert "estop" in text and "recovery branches never exercised" in text
    write_png(s, tmp_path / "r.png")
    assert (tmp_path / "r.png").stat().st_size > 1000


def test_bad_inputs_run_nothing(files, capsys):
    (files / "bad.yaml").write_text("scenario: x\nfaults:\n  - type: vacum_seal_loss\n    when: {at_s: 1}\n")
    msgs = validate_inputs([str(files / "bad.yaml"), str(files / "missing.yaml")], str(files / "t.yaml"),
                           str(files / "c.yaml"))
    assert any("vacuum_seal_loss" in m for m in msgs) and any("not found" in m for m in msgs)
    rc = cli(["campaign", str(files / "bad.yaml"), "--tree", str(files / "t.yaml"),
              "--cell", str(files / "c.yaml"), "--out", str(files / "o")])
    assert rc == 2 and not (files / "o").exists()
    assert "nothing was run" in capsys.readouterr().err


def test_ray_local_instance(files, tmp_path):
    """Through Ray's own scheduler (a local instance). Skipped if Ray does not start in time."""
    pytest.importorskip("ray")
    script = (
        "import json,sys; from cell.campaign import make_jobs, run_jobs, summarize\n"
        f"jobs = make_jobs([{str(files / 'estop.yaml')!r}], {str(files / 't.yaml')!r}, "
        f"{str(files / 'c.yaml')!r}, 2, 1, __import__('pathlib').Path({str(tmp_path / 'ray')!r}), "
        "cycles=1, max_sim_s=3.0)\n"
        "s = summarize(run_jobs(jobs, 1, 'local'))\n"
        "print('RESULT', json.dumps({k: s[k] for k in ('faults_injected', 'faults_detected', 'runs')}))\n")
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True,
                            env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0"})
    try:
        out, _ = proc.communicate(timeout=150)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.skip("Ray did not start and finish within 150 s on this machine")
    line = [ln for ln in out.splitlines() if ln.startswith("RESULT")]
    assert line, out[-2000:]
    got = json.loads(line[0][len("RESULT"):])
    assert got == {"faults_injected": 2, "faults_detected": 2, "runs": 2}


def _result(label, seed, faults=(), symptoms=()):
    return {"job": {"label": label, "seed": seed}, "cycles": [], "faults": list(faults),
            "symptoms": list(symptoms), "milestones": {}, "parts_total": 3, "parts_lost": 0}


def test_fault_free_twin_separates_attributed_detections():
    """A detection counts as attributed only when the fault-free twin (same seed, same world)
    journals no symptom of that type between the injection and 2 s after the detection."""
    slip = {"fault": "s#0", "type": "part_slip", "t": 5.0, "detected_at": 5.4, "latency_s": 0.4,
            "outcome": "recovered", "by": "brush", "evidence": "part_state lost"}
    seal = {"fault": "v#0", "type": "vacuum_seal_loss", "t": 3.0, "detected_at": 3.5, "latency_s": 0.5,
            "outcome": "recovered", "by": "pick", "evidence": "failure no vacuum seal on the part"}
    results = [
        _result("part_slip", 7, [slip]),
        _result("seal", 8, [seal]),
        # twin of seed 7: the same part is lost on the brush without a fault, 1 s after the
        # detection -> not attributed; twin of seed 8: a lost part only 9 s later -> attributed
        _result("twin", 7, symptoms=[[6.4, "brush", "part_state lost"]]),
        _result("twin", 8, symptoms=[[12.5, "brush", "failure part lost from the cup on the way"]]),
    ]
    s = summarize(results)
    assert s["faults_detected"] == 2 and s["faults_detected_with_twin"] == 2
    assert s["faults_detected_attributed"] == 1
    assert s["by_type"]["part_slip"]["detected_also_in_twin"] == 1
    assert s["by_type"]["vacuum_seal_loss"]["detected_also_in_twin"] == 0
    assert s["signature_false_alarms"]["baseline_runs"] == 2   # twins are fault-free evidence
    assert "1 of 2 detections have no matching symptom" in format_report(s)
    # twins are not campaign runs: no faults, no cycle statistics of their own
    assert s["faults_injected"] == 2


def test_twins_are_made_per_seed():
    jobs = make_jobs(["a.yaml"], "t.yaml", "c.yaml", 3, 10, Path("/tmp/x"), twins=True)
    twins = [j for j in jobs if j["label"] == "twin"]
    assert [j["seed"] for j in twins] == [10, 11, 12] and all(not j["scenarios"] for j in twins)

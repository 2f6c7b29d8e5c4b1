"""`cell` CLI: subcommands, exit codes, and no tracebacks on bad input."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from cell.cli import SUBCOMMANDS, main

ROOT = Path(__file__).resolve().parent.parent
CELL = "trees/examples/sim_nodevices.yaml"
HELLO = "trees/examples/hello.yaml"


def test_help_does_not_import_heavy_packages():
    code = ("import sys; from cell.cli import main; main(['--help']); "
            "print(sorted(m for m in ('torch', 'pybullet', 'open3d', 'rerun') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert out.stdout.strip().splitlines()[-1] == "[]"
    assert "demo" in out.stdout and "validate" in out.stdout
    assert SUBCOMMANDS["demo"][0] == "cell.demo:add_subcommand"


def test_unknown_command_and_usage_errors(capsys):
    assert main(["rnu"]) == 2
    assert "did you mean 'run'" in capsys.readouterr().err
    assert main(["run", HELLO]) == 2  # --cell missing: argparse usage error
    assert main(["run", HELLO, "--cell", CELL, "-p", "parts"]) == 2
    assert "NAME=VALUE" in capsys.readouterr().err
    assert main(["run", "nothere.yaml", "--cell", CELL]) == 2
    assert "tree file not found" in capsys.readouterr().err
    assert main(["run", HELLO, "--cell", CELL, "--cycles", "-1"]) == 2
    assert main(["run", HELLO, "--cell", CELL, "--journal", "/proc/no/such/dir/j.db"]) == 2
    assert "cannot open the journal" in capsys.readouterr().err


def test_validate_prints_all_and_exit_code(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("root:\n  sequence:\n    children:\n      - Wiat: {}\n      - Wait: {seconds: -1}\n")
    assert main(["validate", HELLO, CELL]) == 0
    out = capsys.readouterr().out
    assert f"{HELLO}: ok" in out and f"{CELL}: ok" in out
    assert main(["validate", HELLO, str(bad)]) == 1
    cap = capsys.readouterr()
    assert "bad.yaml:4:9: error: unknown node type or behaviour 'Wiat'" in cap.out
    assert "bad.yaml:5:25: error: Wait.seconds" in cap.out
    assert "2 errors in 1 file" in cap.err and "Traceback" not in cap.out + cap.err
    assert main(["validate", "--json", str(bad)]) == 1
    data = json.loads(capsys.readouterr().out)
    assert [p["line"] for p in data[str(bad)]] == [4, 5]


def test_run_report_show_behaviors(tmp_path, capsys):
    j = str(tmp_path / "j.db")
    assert main(["run", HELLO, "--cell", CELL, "--journal", j, "-p", "parts=2", "-p", "pause_s=0.2"]) == 0
    out = capsys.readouterr().out
    assert "cycle 2: SUCCESS" in out and "all 2 parts done (exit 0)" in out
    assert main(["run", HELLO, "--cell", CELL, "--journal", j, "-p", "parts=x"]) == 2
    assert "parameter 'parts' is int" in capsys.readouterr().err
    png = tmp_path / "tl.png"
    assert main(["report", "--journal", j, "1", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "cycles: 2  SUCCESS 2" in out and "main/work/pause" in out and png.stat().st_size > 5000
    assert main(["report", "--journal", j, "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["nodes"]["main/work/pause"]["duration_s"]["mean"] == pytest.approx(0.2)
    assert main(["report", "--journal", j, "7"]) == 2
    assert main(["report", "--journal", str(tmp_path / "none.db")]) == 2
    (tmp_path / "junk.db").write_text("not a database at all" * 100)
    assert main(["report", "--journal", str(tmp_path / "junk.db")]) == 2
    assert "not a readable journal" in capsys.readouterr().err
    dot = tmp_path / "t.dot"
    assert main(["show", "trees/examples/decake_like.yaml", "--dot", str(dot)]) == 0
    out = capsys.readouterr().out
    assert "retry x2" in out and "22 nodes" in out
    assert dot.read_text().startswith('digraph "decake_like"') and len(re.findall(r"n\d+ -> n\d+;", dot.read_text())) == 21
    assert main(["behaviors", "--json"]) == 0
    pal = {b["name"]: b for b in json.loads(capsys.readouterr().out)}
    wait = {p["name"]: p for p in pal["Wait"]["params"]}["seconds"]
    assert wait["unit"] == "s" and wait["checks"] == {"ge": 0.0, "le": 86400.0}
    assert main(["behaviors", "Wiat"]) == 1


def test_rerun_recording_written(tmp_path, capsys):
    pytest.importorskip("rerun")
    rrd = tmp_path / "run.rrd"
    assert main(["run", HELLO, "--cell", CELL, "--journal", str(tmp_path / "j.db"), "--rerun", str(rrd),
                 "-p", "parts=1", "--quiet"]) == 0
    assert rrd.exists() and rrd.stat().st_size > 1000
    exe = Path(sys.executable).parent / "rerun"
    if exe.exists():  # the viewer's CLI can check and dump the recording without a display
        ver = subprocess.run([str(exe), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
        assert ver.returncode == 0, ver.stderr
        dump = subprocess.run([str(exe), "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=60)
        assert "/tree/main/work/pause" in dump.stdout and "/log/Log" in dump.stdout


def test_validate_with_cell_checks_device_names(tmp_path, capsys, monkeypatch):
    import executive_fakes as fk
    fk.install_adapter(monkeypatch)
    cell = tmp_path / "cell.yaml"
    cell.write_text("name: t\nclock: sim\ndevices:\n  mover: {driver: fake.mover}\n")
    tree = tmp_path / "t.yaml"
    tree.write_text("root:\n  sequence:\n    children:\n      - FakeMove: {}\n      - FakeMove: {devices: {mover: movr}}\n")
    assert main(["validate", "--cell", str(cell), str(tree)]) == 1
    out = capsys.readouterr().out
    assert "t.yaml:5:9: error: FakeMove needs device 'movr' (role 'mover')" in out and "(did you mean: mover?)" in out
    assert f"{cell}: ok" in out


def test_schema_accepts_examples_rejects_typos(tmp_path, capsys):
    jsonschema = pytest.importorskip("jsonschema")
    import yaml
    out = tmp_path / "s.json"
    assert main(["schema", "--out", str(out)]) == 0
    schema = json.loads(out.read_text())
    jsonschema.Draft7Validator.check_schema(schema)
    v = jsonschema.Draft7Validator(schema)
    for f in ("hello.yaml", "decake_like.yaml", "recovery.yaml"):
        assert not list(v.iter_errors(yaml.safe_load(open(f"trees/examples/{f}")))), f
    assert list(v.iter_errors(yaml.safe_load("root: {sequence: {children: [{Wiat: {}}]}}")))
    assert list(v.iter_errors(yaml.safe_load("root: {Wait: {secs: 1}}")))
    assert not list(v.iter_errors(yaml.safe_load("root: {Wait: {seconds: '${t}'}}")))

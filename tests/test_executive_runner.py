"""run_tree: cycles, StopRun, limits, exit codes, hooks, device wrappers, --watch swap, journal."""
from __future__ import annotations

import sqlite3
import textwrap

import pytest

import executive_fakes as fk
from cell import runner
from cell.runner import run_tree

CELL = """
name: test
tick_hz: 10
clock: sim
seed: 4
devices:
  mover: {driver: fake.mover, options: {speed: 2.0}}
"""


@pytest.fixture
def cell(tmp_path, monkeypatch):
    fk.install_adapter(monkeypatch)
    fk.reset()
    return fk.tree_file(tmp_path, CELL, "cell.yaml")


def test_cycles_and_journal(tmp_path, cell):
    tree = fk.tree_file(tmp_path, """
        params: {move_s: {type: float, default: 0.3}}
        root:
          sequence:
            children:
              - FakeMove: {name: move, seconds: "${move_s}"}
              - EmitEvent: {kind: part_state, data: {state: done}}
    """)
    j = str(tmp_path / "j.db")
    res = run_tree(tree, cell, cycles=3, journal_path=j, params={"move_s": "0.5"})
    assert res.exit_code == runner.EXIT_OK, res.exit_reason
    assert res.outcomes == ["SUCCESS"] * 3
    dev = fk.FakeMover.instances[0]
    assert dev.closes == 1 and dev.connected is False and len(dev.jobs) == 3
    db = sqlite3.connect(j)
    run = db.execute("select seed, exit_code, exit_reason, cycles, params, end_wall from runs").fetchone()
    assert run[0] == 4 and run[1] == 0 and run[3] == 3 and '"move_s":0.5' in run[4] and run[5]
    ends = db.execute("select sim_t from node_status where path='sequence/move' and new='SUCCESS'"
                      " order by tick").fetchall()
    starts = db.execute("select sim_t from node_status where path='sequence/move' and new='RUNNING'"
                        " order by tick").fetchall()
    assert len(starts) == 3 and len(ends) == 3
    assert [round(e[0] - s[0], 6) for s, e in zip(starts, ends)] == [0.5, 0.5, 0.5]
    assert db.execute("select count(*) from events where kind='part_state'").fetchone()[0] == 3
    assert db.execute("select count(*) from cycles where outcome='SUCCESS'").fetchone()[0] == 3


def test_stoprun_ends_run_with_reason(tmp_path, cell):
    res = run_tree("trees/examples/hello.yaml", cell, journal_path=None, params={"parts": "2"})
    assert res.exit_code == 0 and res.exit_reason == "all 2 parts done"
    assert res.outcomes == ["SUCCESS", "SUCCESS"]


def test_failed_cycle_exit_code_and_fault_journaled(tmp_path, cell):
    tree = fk.tree_file(tmp_path, """
        root: {FakeMove: {name: m, seconds: 1}}
    """)
    j = str(tmp_path / "j.db")

    def fault_at_tick_3(run):
        if run.tick_count == 3:
            run.context.devices["mover"].faulted = True

    res = run_tree(tree, cell, cycles=1, journal_path=j, tick_hooks=[fault_at_tick_3])
    assert res.exit_code == runner.EXIT_CYCLE_FAILED and res.outcomes == ["FAILURE"]
    db = sqlite3.connect(j)
    row = db.execute("select node, kind, device, message, code from faults").fetchone()
    assert row == ("m", "device_fault", "mover", "drive fault", "7")


def test_device_wrappers_see_every_device_before_connect(tmp_path, cell):
    seen = []

    def wrap(name, dev):
        seen.append((name, dev.connected))
        return dev

    tree = fk.tree_file(tmp_path, "root: {Succeed: {}}\n")
    res = run_tree(tree, cell, cycles=1, journal_path=None, device_wrappers=[wrap])
    assert res.ok and seen == [("mover", False)]


def test_limits_and_stop_event(tmp_path, cell):
    tree = fk.tree_file(tmp_path, "root: {FakeMove: {seconds: 100}}\n")
    res = run_tree(tree, cell, journal_path=None, max_ticks=7)
    assert res.exit_code == runner.EXIT_LIMIT and res.ticks == 7
    dev = fk.FakeMover.instances[-1]
    assert dev.stops == 1  # the run's end halted the RUNNING move
    res = run_tree(tree, cell, journal_path=None, max_sim_s=1.0)
    assert res.exit_code == runner.EXIT_LIMIT and abs(res.sim_time - 1.0) < 1e-9


def test_invalid_inputs_never_start(tmp_path, cell):
    tree = fk.tree_file(tmp_path, "root: {Wiat: {}}\n")
    res = run_tree(tree, cell, journal_path=str(tmp_path / "j.db"))
    assert res.exit_code == runner.EXIT_INVALID and "Wait" in res.problems.format()
    assert not fk.FakeMover.instances  # nothing constructed
    bad_cell = fk.tree_file(tmp_path, "name: x\ntick_hz: -1\ndevices: {m: {driver: fake.movr}}\n", "c.yaml")
    res = run_tree("trees/examples/hello.yaml", bad_cell, journal_path=None)
    text = res.problems.format()
    assert res.exit_code == 2 and "c.yaml:2:10" in text and "fake.mover" in text
    res = run_tree("trees/examples/hello.yaml", cell, journal_path=None, params={"parts": "many"})
    assert res.exit_code == 2 and "parameter 'parts' is int" in res.problems.format()


def test_tree_device_names_checked_against_cell(tmp_path, cell):
    tree = fk.tree_file(tmp_path, "root: {FakeMove: {devices: {mover: arm}}}\n")
    res = run_tree(tree, cell, journal_path=None)
    assert res.exit_code == 2
    assert "needs device 'arm' (role 'mover')" in res.problems.format()


def test_device_connect_failure_exit_code(tmp_path, monkeypatch):
    fk.install_adapter(monkeypatch)
    c = fk.tree_file(tmp_path, CELL.replace("speed: 2.0", "fail_connect: true"), "cell.yaml")
    res = run_tree("trees/examples/hello.yaml", c, journal_path=str(tmp_path / "j.db"))
    assert res.exit_code == runner.EXIT_DEVICE and "no answer" in res.exit_reason
    assert fk.FakeMover.instances[-1].closes == 1


def test_behaviour_bug_is_exit_4_and_tree_halted(tmp_path, cell):
    tree = fk.tree_file(tmp_path, """
        root:
          parallel:
            children:
              - FakeMove: {seconds: 10}
              - Hold: {name: h}
    """)

    def boom(run):
        if run.tick_count == 2:
            raise RuntimeError("bug in a hook")

    j = str(tmp_path / "j.db")
    res = run_tree(tree, cell, journal_path=j, tick_hooks=[boom])
    assert res.exit_code == runner.EXIT_INTERNAL and "bug in a hook" in res.exit_reason
    assert fk.FakeMover.instances[-1].stops == 1 and fk._Tracker.halts == {"h": 1}
    db = sqlite3.connect(j)
    assert db.execute("select count(*) from events where kind='error'").fetchone()[0] == 1
    assert db.execute("select exit_code from runs").fetchone()[0] == 4


def test_watch_swaps_at_cycle_boundary_and_rejects_bad_edit(tmp_path, cell):
    tree = fk.tree_file(tmp_path, """
        root:
          sequence:
            children:
              - FakeMove: {seconds: 0.5}
              - EmitEvent: {kind: v1}
    """)
    new_good = textwrap.dedent("""
        root:
          sequence:
            children:
              - FakeMove: {seconds: 0.5}
              - EmitEvent: {kind: v2}
    """)
    swap_ticks = []

    def edit(run):
        import os
        if run.tick_count == 2:  # mid-cycle: an invalid edit
            with open(tree, "w") as f:
                f.write("root: {Wiat: {}}\n")
            os.utime(tree, ns=(1, 1_000_000_000))
        if run.tick_count == 9:  # mid-cycle 2: a good edit
            with open(tree, "w") as f:
                f.write(new_good)
            os.utime(tree, ns=(2, 2_000_000_000))
        if run.swaps and not swap_ticks:
            swap_ticks.append(run.tick_count)

    lines = []
    j = str(tmp_path / "j.db")
    res = run_tree(tree, cell, cycles=4, journal_path=j, watch=True, tick_hooks=[edit], log=lines.append)
    assert res.ok and res.swaps == 1
    db = sqlite3.connect(j)
    kinds = [r[0] for r in db.execute("select kind from events where kind in ('v1','v2','tree_swap','tree_rejected') order by rowid")]
    assert kinds == ["v1", "tree_rejected", "v1", "tree_swap", "v2", "v2"]
    assert any("rejected" in m and "Wiat" in m for m in lines)


def test_wall_clock_run(tmp_path, monkeypatch):
    fk.install_adapter(monkeypatch)
    c = fk.tree_file(tmp_path, CELL.replace("clock: sim", "clock: wall").replace("tick_hz: 10", "tick_hz: 100"),
                     "cell.yaml")
    tree = fk.tree_file(tmp_path, "root: {FakeMove: {seconds: 0.1}}\n")
    import time
    t0 = time.monotonic()
    res = run_tree(tree, c, cycles=2, journal_path=None)
    wall = time.monotonic() - t0
    assert res.ok and res.outcomes == ["SUCCESS", "SUCCESS"]
    assert res.sim_time >= 0.2 and wall >= 0.2  # wall clock: the moves really took their time


def test_same_seed_same_journal(tmp_path, cell):
    rows = []
    for i in range(2):
        j = str(tmp_path / f"j{i}.db")
        res = run_tree("trees/examples/recovery.yaml", cell, cycles=2, seed=7, journal_path=j)
        assert res.ok
        db = sqlite3.connect(j)
        rows.append(db.execute("select tick, sim_t, path, old, new from node_status order by rowid").fetchall())
    assert rows[0] == rows[1] and len(rows[0]) > 30


def test_exception_mid_tick_still_halts_what_started(tmp_path, cell):
    """The move starts in the same tick as the bug: the root's status is stale, the move must
    still be halted (job cancelled, device stopped) and journaled."""
    tree = fk.tree_file(tmp_path, """
        root:
          parallel:
            children:
              - FakeMove: {name: move, seconds: 10}
              - Boom: {}
    """)
    j = str(tmp_path / "j.db")
    res = run_tree(tree, cell, journal_path=j)
    assert res.exit_code == runner.EXIT_INTERNAL and "bug in a behaviour" in res.exit_reason
    dev = fk.FakeMover.instances[-1]
    assert dev.stops == 1 and dev.jobs[0].cancel_count == 1
    db = sqlite3.connect(j)
    rows = db.execute("select old, new from node_status where path='parallel/move' order by rowid").fetchall()
    assert rows == [("INVALID", "RUNNING"), ("RUNNING", "INVALID")]

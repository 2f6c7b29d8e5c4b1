"""The decaking report from a journal: a cycle's row is the part it last moved, and a part dropped
back into the pile and found again under a new tag is one part, not two."""
from pathlib import Path

from cell.demo import decaking_report, format_decaking
from cell.journal import Journal


def _journal(path: Path) -> int:
    j = Journal(path)
    run = j.start_run(tree_file="t.yaml", tree_hash="h", tree_content="", config_file="c.yaml",
                      config_hash="h", config_content="", seed=1, params={})
    ev = lambda t, kind, **d: j.event(kind, {"t": t, "node": "cycle/x", **d})  # noqa: E731
    # cycle 1: part-1 dropped while lifting, then part-2 picked and stowed in the same cycle
    ev(1.0, "part_truth", part="part-1", sim_part="insole_3")
    ev(1.0, "part_state", part="part-1", state="in_cup", place="cup")
    ev(1.5, "part_state", part="part-1", state="dropped", place="below [0.4, -0.2, 0.05]")
    ev(1.5, "failure", reason="part dropped while lifting")
    ev(1.6, "failure", reason="condition (/lost is true) does not hold")   # a check, not a retry
    ev(3.0, "part_truth", part="part-2", sim_part="insole_5")
    ev(3.0, "part_state", part="part-2", state="in_cup", place="cup")
    ev(50.0, "part_state", part="part-2", state="stowed", place="destination_bin")
    j.cycle(1, 0.0, 51.0, 0.0, 1.0, "SUCCESS")
    # cycle 2: the dropped insole found again as part-3 and stowed
    ev(55.0, "part_truth", part="part-3", sim_part="insole_3")
    ev(55.0, "part_state", part="part-3", state="in_cup", place="cup")
    ev(100.0, "part_state", part="part-3", state="stowed", place="destination_bin")
    j.cycle(2, 51.0, 101.0, 1.0, 2.0, "SUCCESS")
    # cycle 3: nothing picked
    j.cycle(3, 101.0, 108.0, 2.0, 3.0, "FAILURE")
    j.end_run(exit_reason="origin bin empty", exit_code=0, sim_end=108.0, ticks=10, cycles=3)
    j.close()
    return run


def test_rows_follow_the_part_each_cycle_finished_and_refound_parts_count_once(tmp_path: Path):
    db = tmp_path / "j.sqlite"
    run = _journal(db)
    rep = decaking_report(db, run, {}, 1.0, {})
    rows = [(p["part"], p["state"]) for p in rep["per_part"]]
    assert rows == [("part-2", "stowed"), ("part-3", "stowed"), (None, None)]
    assert rep["per_part"][0]["other_parts"] == [{"part": "part-1", "state": "dropped",
                                                  "found_again_as": "part-3"}]
    assert rep["found_again"] == {"part-1": "part-3"}
    assert rep["final_states"] == {"stowed": 2}  # part-1 is part-3: not a lost part
    assert rep["parts_stowed"] == 2
    assert [p["retries"] for p in rep["per_part"]] == [1, 0, 0]
    text = format_decaking(rep)
    assert "part-1 (in the cycle of part-2): dropped, found again as part-3" in text
    assert "(none)" in text


def test_the_report_says_which_segmenter_ran_where(tmp_path: Path):
    from cell.demo import segmenters_used
    db = tmp_path / "j.sqlite"
    rep = decaking_report(db, _journal(db), {}, 1.0, {})
    rep["segmenters"] = segmenters_used(None)
    assert rep["segmenters"] == {"origin_bin_and_brush": "maskrcnn", "flipper_exit": "classical"}
    assert "segmenters: origin_bin_and_brush maskrcnn, flipper_exit classical" in format_decaking(rep)
    assert segmenters_used("classical")["origin_bin_and_brush"] == "classical"

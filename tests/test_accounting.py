"""Part accounting: the invariant on every event, the end-of-run flags."""
from __future__ import annotations

from cell.accounting import PartAccounting
from cell.clock import SimClock
from cell.context import RunContext


def setup():
    ctx = RunContext({}, SimClock())
    acc = PartAccounting()
    acc.attach(ctx)
    return acc, ctx


def violations(ctx):
    return [d["message"] for k, d in ctx.events if k == "accounting_violation"]


def test_a_full_decaking_path_is_clean():
    acc, ctx = setup()
    for state, place in [("in_cup", "cup"), ("on_brush", "brush"), ("in_flipper", "flipper_entrance"),
                         ("in_cup", "cup"), ("on_brush", "brush"), ("stowed", "destination_bin")]:
        ctx.emit("part_state", node="n", part="part-1", state=state, place=place)
    ctx.emit("part_state", node="n", part="part-2", state="in_cup", place="cup")
    ctx.emit("part_state", node="n", part="part-2", state="lost", place="brush")
    ctx.emit("part_state", node="n", part="part-2", state="in_cup", place="cup")
    ctx.emit("part_state", node="n", part="part-2", state="rejected", place="reject_bin")
    assert violations(ctx) == []
    out = acc.finish()
    assert out["stowed"] == 1 and out["rejected"] == 1 and out["flagged"] == []


def test_illegal_moves_are_caught_on_the_event():
    acc, ctx = setup()
    ctx.emit("part_state", node="n", part="part-1", state="in_cup", place="cup")
    ctx.emit("part_state", node="n", part="part-1", state="in_flipper", place="flipper_entrance")
    ctx.emit("part_state", node="n", part="part-1", state="rejected", place="reject_bin")
    assert any("cannot go from in_flipper" in v for v in violations(ctx))
    # the operator may take a part out of the flipper (or a lost one) to the reject bin
    n = len(violations(ctx))
    ctx.emit("part_state", node="n", part="part-6", state="in_cup", place="cup")
    ctx.emit("part_state", node="n", part="part-6", state="in_flipper", place="flipper_entrance")
    ctx.emit("part_state", node="n", part="part-6", state="rejected", place="reject_bin", by="operator")
    ctx.emit("part_state", node="n", part="part-7", state="in_cup", place="cup")
    ctx.emit("part_state", node="n", part="part-7", state="lost", place="brush")
    ctx.emit("part_state", node="n", part="part-7", state="rejected", place="reject_bin", by="operator")
    assert len(violations(ctx)) == n, violations(ctx)[n:]
    ctx.emit("part_state", node="n", part="part-2", state="in_cup", place="cup")
    ctx.emit("part_state", node="n", part="part-3", state="in_cup", place="cup")
    assert any("cup holds part-2 already" in v for v in violations(ctx))
    ctx.emit("part_state", node="n", part="part-4", state="teleported", place="moon")
    ctx.emit("part_state", node="n", part="part-5", state="in_cup")
    msgs = violations(ctx)
    assert any("unknown state" in v for v in msgs) and any("no place" in v for v in msgs)
    ctx.emit("part_state", node="n", part="part-1", state="in_cup", place="cup")
    assert any("cannot go from rejected" in v for v in violations(ctx))   # final is final


def test_unfinished_parts_are_flagged_with_their_place():
    acc, ctx = setup()
    ctx.emit("part_state", node="n", part="part-1", state="in_cup", place="cup")
    ctx.emit("part_state", node="n", part="part-1", state="lost", place="brush")
    out = acc.finish()
    assert out["flagged"] == [{"part": "part-1", "state": "lost", "place": "brush"}]
    assert [d for k, d in ctx.events if k == "part_flagged"][0]["place"] == "brush"


def test_preload_continues_an_earlier_run():
    acc, ctx = setup()
    acc.preload({"part-1": {"state": "stowed", "place": "destination_bin", "t": 3.0}})
    ctx.emit("part_state", node="n", part="part-1", state="in_cup", place="cup")
    assert any("cannot go from stowed" in v for v in violations(ctx))


def test_dropped_while_lifting_then_repicked():
    acc, ctx = setup()
    ctx.emit("part_state", node="n", part="part-1", state="in_cup", place="cup")
    ctx.emit("part_state", node="n", part="part-1", state="dropped", place="below [0.4, -0.2, 0.1]")
    ctx.emit("part_state", node="n", part="part-2", state="in_cup", place="cup")   # cup is free again
    assert violations(ctx) == []
    out = acc.finish()
    assert {"part": "part-1", "state": "dropped", "place": "below [0.4, -0.2, 0.1]"} in out["flagged"]


def test_vacuum_lost_with_a_part_in_the_cup_journals_it_lost():
    acc, ctx = setup()
    ctx.emit("part_state", node="n", part="part-1", state="in_cup", place="cup")
    ctx.emit("safety", node="safety/stop", message="vacuum lost on vacuum (policy stop)")
    lost = [d for k, d in ctx.events if k == "part_state" and d["state"] == "lost"]
    assert len(lost) == 1 and lost[0]["part"] == "part-1" and lost[0]["node"] == "accounting"
    ctx.emit("part_state", node="n", part="part-2", state="in_cup", place="cup")
    assert violations(ctx) == []                     # the cup was empty: no "holds part-1 already"
    ctx.emit("safety", node="safety/stop", message="F/T reads 400 N above the contact force limit")
    assert len([d for k, d in ctx.events if k == "part_state" and d["state"] == "lost"]) == 1


def test_truth_is_taken_when_the_cup_attaches_a_step_after_the_seal_check():
    """The simulated cup attaches its body when the vacuum has built up: a load put straight back
    (more than one part came up) still gets the simulator's truth, so the same insole picked
    again under a new tag is the same part."""
    from types import SimpleNamespace
    acc, ctx = setup()
    part = SimpleNamespace(id="insole_5", body=7)
    scene = SimpleNamespace(part_by_body=lambda b: part if b == 7 else None)
    acc.world = SimpleNamespace(scene=scene, attached={})
    ctx.emit("part_state", node="n", part="part-5", state="in_cup", place="cup")
    assert "part-5" not in acc.truth                # not attached yet
    acc.world.attached[7] = 1
    ctx.emit("more_than_one_part", node="n", part="part-5", load_g=88.5)
    assert acc.truth["part-5"] == "insole_5"
    truths = [d for k, d in ctx.events if k == "part_truth"]
    assert [(d["part"], d["sim_part"]) for d in truths] == [("part-5", "insole_5")]
    acc.world.attached.clear()
    ctx.emit("part_state", node="n", part="part-5", state="in_bin", place="origin_bin")
    ctx.emit("part_state", node="n", part="part-6", state="in_cup", place="cup")
    assert "part-6" not in acc.truth and violations(ctx) == []

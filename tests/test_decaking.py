"""The decaking job end to end on the simulated cell (slow: about a minute each on 2 cores)."""
from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pybullet as p
import pytest

from cell.demo import TREE, derived_cell, run_demo
from cell.runner import run_tree


def _events(journal: Path, kind: str) -> list[dict]:
    db = sqlite3.connect(journal)
    return [dict(json.loads(d), node=n, t=t) for t, n, d in db.execute(
        "SELECT sim_t, node, data FROM events WHERE kind=? ORDER BY rowid", (kind,))]


def _leaf_runs(journal: Path) -> set[str]:
    db = sqlite3.connect(journal)
    return {p.rsplit("/", 1)[-1] for (p,) in db.execute(
        "SELECT DISTINCT path FROM node_status WHERE new='SUCCESS'")}


@pytest.mark.slow
def test_two_parts_end_stowed(tmp_path: Path) -> None:
    rep = run_demo(parts=2, brush_time_s=2.0, out_dir=tmp_path, rerun=False, quiet=True)
    assert rep["parts_stowed"] == 2, rep["per_part"]
    done = _leaf_runs(Path(rep["journal"]))
    for step in ("localize", "pick", "brush", "flip", "relocalize", "pick_2", "stow"):
        assert step in done, f"{step} never succeeded"
    events = _events(Path(rep["journal"]), "part_state")
    states = [e["state"] for e in events]
    assert states.count("stowed") == 2, states
    # a part lost on the way was found and picked again (the tree's recovery), never given up
    for i, e in enumerate(events):
        if e["state"] in ("lost", "dropped"):
            assert any(x["part"] == e["part"] and x["state"] == "in_cup" for x in events[i + 1:]), events
    # the tray is picked only where two captures in a row saw the part lying still: its centroid
    # within 5 mm (still_within), or the tray's grey image unchanged (a still part that the
    # segmenter cuts differently each time, session 11); the last capture says which
    seen = [e for e in _events(Path(rep["journal"]), "localized")
            if e["node"].endswith("/relocalize") and e["pickable"]]
    picks = [e for e in _events(Path(rep["journal"]), "planned") if e["node"].endswith("/pick_2")]
    assert picks and len(seen) >= 2 * len(picks), (len(seen), len(picks))
    for pk in picks:
        a, b = [e for e in seen if e["t"] <= pk["t"]][-2:]
        assert b["still"] in ("centroid", "grey image"), b
        if b["still"] == "centroid":
            assert np.linalg.norm(np.subtract(a["best"]["centroid"], b["best"]["centroid"])) <= 0.005


class _HaltDuringBrush:
    """Tick hook: once the Brush leaf has run for `after` s, ask the run to stop (as Ctrl-C does)."""

    def __init__(self, after: float = 1.0):
        self.after, self.started, self.stop_at = after, None, None

    def __call__(self, run) -> None:
        brushing = any(n.name == "brush" and n.status.name == "RUNNING" for n in run.root.iterate())
        now = run.clock.now()
        if brushing and self.started is None:
            self.started = now
        if self.started is not None and now - self.started >= self.after and self.stop_at is None:
            self.stop_at = now
            run.stop_signal = 2  # SIGINT: halt the tree, close the journal


class _ArmProbe:
    """Device wrapper that records, when the cell closes, whether the arm still had a motion."""

    record: dict = {}

    def __call__(self, name, dev):
        if getattr(dev, "kind", "") == "arm":
            inner_close = dev.close
            probe = self

            def close() -> None:
                arm = getattr(dev, "_inner", dev)
                motion = getattr(arm, "motion", None)
                probe.record["motion"] = type(motion).__name__ if motion is not None else None
                probe.record["tcp_speed"] = arm.state().tcp_speed
                inner_close()
            dev.close = close
        return dev


@pytest.mark.slow
def test_halt_during_brush_stops_the_arm(tmp_path: Path) -> None:
    cell = derived_cell(1, tmp_path)
    hook, probe = _HaltDuringBrush(1.0), _ArmProbe()
    res = run_tree(TREE, cell, params={"brush_time_s": 10.0}, journal_path=tmp_path / "j.sqlite",
                   tick_hooks=[hook], device_wrappers=[probe], params_from_cli=False, max_sim_s=120)
    assert hook.stop_at is not None, "the brush never started"
    assert res.exit_code == 130, res.exit_reason
    db = sqlite3.connect(tmp_path / "j.sqlite")
    halted = [p for (p,) in db.execute("SELECT path FROM node_status WHERE new='INVALID' AND old='RUNNING'")]
    assert any(p.endswith("/brush") for p in halted), halted
    # the force-path job was cancelled: no motion but a brake is left, and the TCP is (nearly) still
    assert probe.record["motion"] in (None, "BrakeMotion"), probe.record
    assert probe.record["tcp_speed"] < 0.05, probe.record


class _WhileBrushing:
    """Tick hook: `after` s into the first brushing contact (the arm on a force path, not in
    transit), `fire(world)` once; `clear(world)` `hold` s later when given."""

    after, hold = 1.0, None

    def __init__(self):
        self.started = self.fired = None

    def fire(self, world) -> None:
        raise NotImplementedError

    def clear(self, world) -> None:
        pass

    def __call__(self, run) -> None:
        vac = run.context.devices["vacuum"]
        world = getattr(getattr(vac, "_inner", vac), "world")
        arm = run.context.devices["arm"]
        motion = getattr(getattr(arm, "_inner", arm), "motion", None)
        now = run.clock.now()
        if type(motion).__name__ == "ForcePathMotion" and self.started is None:
            self.started = now
        if self.started is not None and self.fired is None and now - self.started > self.after:
            self.fired = now
            self.fire(world)
        if self.hold is not None and self.fired is not None and now - self.fired > self.hold:
            self.clear(world)


class _DropDuringBrush(_WhileBrushing):
    """1 s into the first brushing contact, the seal leaks for 0.3 s (the part falls)."""

    after, hold = 1.0, 0.3

    def fire(self, world) -> None:
        world.faults["seal_loss"] = True

    def clear(self, world) -> None:
        world.faults.pop("seal_loss", None)


@pytest.mark.slow
def test_part_lost_while_brushing_is_found_and_picked_again(tmp_path: Path) -> None:
    cell = derived_cell(1, tmp_path)
    hook = _DropDuringBrush()
    res = run_tree(TREE, cell, cycles=1, params={"brush_time_s": 3.0}, journal_path=tmp_path / "j.sqlite",
                   tick_hooks=[hook], params_from_cli=False, max_sim_s=150)
    assert hook.fired is not None
    j = tmp_path / "j.sqlite"
    states = [e["state"] for e in _events(j, "part_state")]
    assert "lost" in states, states
    lost_at = states.index("lost")
    # after the loss: found on the brush and picked again (in_cup), not brushed in the air
    assert "in_cup" in states[lost_at:], states
    reasons = [e["reason"] for e in _events(j, "failure")]
    assert any("lost from the cup during brushing" in r for r in reasons)
    assert "repick" in _leaf_runs(j)


class _DropWhileBrushing:
    """The seal leaks for 0.3 s, 0.6 s into each of the first `times` brushing contacts: the part
    falls on the bristles and is picked again that often (brush_side's attempts, 3 by default,
    are spent after 3)."""

    def __init__(self, times: int = 3):
        self.times = times
        self.drops, self.started, self.fired = 0, None, None

    def __call__(self, run) -> None:
        vac = run.context.devices["vacuum"]
        world = getattr(getattr(vac, "_inner", vac), "world")
        arm = run.context.devices["arm"]
        brushing = type(getattr(getattr(arm, "_inner", arm), "motion", None)).__name__ == "ForcePathMotion"
        now = run.clock.now()
        if self.fired is not None:
            if now - self.fired > 0.3:
                world.faults.pop("seal_loss", None)
                self.fired, self.started = None, None
            return
        if not brushing:
            self.started = None
            return
        if self.started is None:
            self.started = now
        if self.drops < self.times and now - self.started > 0.6:
            self.drops += 1
            self.fired = now
            world.faults["seal_loss"] = True


@pytest.mark.slow
def test_part_picked_off_the_brush_on_the_last_attempt_is_rejected_without_asking(tmp_path: Path) -> None:
    """Lost on the brush and picked again on each of the side's 3 attempts: they are spent, so the
    part goes to the reject bin from the cup; the brush is empty, so nobody is asked to clear it."""
    cell = derived_cell(1, tmp_path)
    hook = _DropWhileBrushing(3)
    run_tree(TREE, cell, cycles=1, params={"brush_time_s": 3.0, "operator_timeout_s": 2.0},
             journal_path=tmp_path / "j.sqlite", tick_hooks=[hook], params_from_cli=False,
             max_sim_s=150)
    j = tmp_path / "j.sqlite"
    states = [(e["part"], e["state"], e.get("by")) for e in _events(j, "part_state")]
    assert hook.drops == 3 and [s_ for _, s_, _ in states].count("lost") == 3, states
    assert states[-1][1] == "rejected" and states[-1][2] is None, states       # by the tree
    assert not [e for e in _events(j, "operator_request") if e.get("clear_station") == "brush"]


def _two_cycles_with(hook, parts: int, tmp_path: Path) -> Path:
    """Two cycles of the decaking tree (2 s of brushing a side) on a `parts`-insole pile with a
    fault-making tick hook; asserts the hook fired; returns the journal."""
    run_tree(TREE, derived_cell(parts, tmp_path), cycles=2, params={"brush_time_s": 2.0},
             journal_path=tmp_path / "j.sqlite", tick_hooks=[hook], params_from_cli=False,
             max_sim_s=240)
    assert hook.fired is not None
    return tmp_path / "j.sqlite"


class _DropOnTheWayToTheBrush:
    """0.1 s into Brush's first planned move (lifting the part out of the pile), the seal leaks
    for 0.3 s: the part falls back into the origin bin."""

    def __init__(self):
        self.started = self.fired = None

    def __call__(self, run) -> None:
        vac = run.context.devices["vacuum"]
        world = getattr(getattr(vac, "_inner", vac), "world")
        arm = run.context.devices["arm"]
        motion = type(getattr(getattr(arm, "_inner", arm), "motion", None)).__name__
        in_brush = any(getattr(n, "cell_type", "") == "Brush" for n in run._running)
        now = run.clock.now()
        if self.fired is not None:
            if now - self.fired > 0.3:
                world.faults.pop("seal_loss", None)
            return
        if in_brush and motion == "TrajectoryMotion":
            self.started = self.started if self.started is not None else now
            if now - self.started > 0.1:
                self.fired = now
                world.faults["seal_loss"] = True


@pytest.mark.slow
def test_part_dropped_on_the_way_to_the_brush_is_reported_there_and_picked_again(tmp_path: Path) -> None:
    """The safety layer stops the arm on the vacuum loss before Brush's next tick: the move ends
    'cancelled', yet the journal says where the part was lost (on the way to the brush, below the
    cup), nothing is held, no reject is tried with an empty cup, and the next cycle finds the part
    again in the bin and stows it."""
    j = _two_cycles_with(_DropOnTheWayToTheBrush(), 1, tmp_path)
    reasons = [e["reason"] for e in _events(j, "failure")]
    assert any("part lost from the cup on the way to the brush" in r for r in reasons), reasons
    assert not any("on the way to reject_bin" in r for r in reasons), reasons
    states = [(e["state"], e.get("place", "")) for e in _events(j, "part_state")]
    lost = [pl for s_, pl in states if s_ == "lost"]
    assert lost and lost[0].startswith("below"), states
    assert states[-1][0] == "stowed", states


class _DropWithASecondPart(_DropDuringBrush):
    """As _DropDuringBrush, and at the same moment the other insole of the pile lands on the brush
    beside it (a second part carried out of the pile with the first)."""

    def fire(self, world) -> None:
        super().fire(world)
        sc = world.scene
        held = world.suction_cup.held
        other = next(pt for pt in sc.parts.values() if pt.body != held)
        self.other = other.id
        pos, orn = p.getBasePositionAndOrientation(held, physicsClientId=world.client)
        sc.thaw(other.body)          # pinned in the pile (`rest.hold_in`): a free body first
        p.resetBasePositionAndOrientation(other.body, self.where(sc, pos), orn,
                                          physicsClientId=world.client)
        other.wake()

    def where(self, scene, held_at) -> tuple[float, float, float]:
        """Where the other insole goes: on the brush beside the held one, 3 cm higher."""
        x, y, _ = scene.stations["brush"].pose.position
        return (x, y - 0.045, held_at[2] + 0.03)


@pytest.mark.slow
def test_a_second_part_on_the_brush_goes_back_to_the_bin_and_both_are_finished(tmp_path: Path) -> None:
    """After a part came off the cup, the brush holds two parts: the one picked again is put back
    into the origin bin (journaled in_bin), the other is picked off the brush as a new part and
    brushed (nothing is brushed on top of a part), and the next cycle finds the first in the bin:
    both end stowed, and the journal agrees with the simulator."""
    j = _two_cycles_with(_DropWithASecondPart(), 2, tmp_path)
    states = [(e["part"], e["state"], e.get("place")) for e in _events(j, "part_state")]
    back = [s_ for s_ in states if s_[1] == "in_bin"]
    assert len(back) == 1 and back[0][2] == "origin_bin", states
    assert "back_to_origin_bin" in _leaf_runs(j)
    acc = _events(j, "accounting")[-1]
    assert acc["stowed"] == 2 and not acc["violations"] and not acc["misplaced"] and not acc["lost"], acc
    assert set(acc["truth"].values()) == {"destination_bin"}, acc



class _DropOnASecondPart(_DropWithASecondPart):
    """As _DropDuringBrush, and at the same moment the other insole of the pile lands on the
    brush right under the held one, which falls onto it: the first look at the brush sees one
    pickable part (the other lies under it)."""

    def where(self, scene, held_at) -> tuple[float, float, float]:
        return (held_at[0] + 0.02, held_at[1] + 0.01, held_at[2] - 0.012)


@pytest.mark.slow
def test_a_second_part_under_the_first_on_the_brush_is_seen_after_the_repick(tmp_path: Path) -> None:
    """The part dropped on the brush lies on another insole: it is picked again, and the look at
    the brush from the park pose that follows sees the other one, so nothing is brushed over a
    part: the part in the cup goes back into the origin bin and the other is taken off the brush."""
    j = _two_cycles_with(_DropOnASecondPart(), 2, tmp_path)
    leaves = _leaf_runs(j)
    # the look itself may see the two parts as none pickable (one lies on the other): it ran,
    # and what follows must take them both off the brush
    db = sqlite3.connect(j)
    assert db.execute("SELECT COUNT(*) FROM node_status WHERE path LIKE '%/look_at_brush_again'"
                      " AND new='RUNNING'").fetchone()[0] >= 1
    states = [(e["part"], e["state"], e.get("place")) for e in _events(j, "part_state")]
    assert any(s_[1] == "in_bin" and s_[2] == "origin_bin" for s_ in states), states
    assert "pick_the_other" in leaves
    acc = _events(j, "accounting")[-1]
    assert acc["stowed"] == 2 and not acc["violations"] and not acc["misplaced"] and not acc["lost"], acc


class _DropAndNoSealAfter(_DropDuringBrush):
    """The part falls onto the bristles 1 s into the first brushing contact and the cup seals on
    nothing after that (the leak stays): the re-picks from the brush fail."""

    hold = None


@pytest.mark.slow
def test_part_left_on_the_brush_is_not_brushed_over_the_operator_is_asked(tmp_path: Path) -> None:
    cell = derived_cell(2, tmp_path)
    hook = _DropAndNoSealAfter()
    res = run_tree(TREE, cell, params={"brush_time_s": 3.0, "operator_timeout_s": 2.0},
                   journal_path=tmp_path / "j.sqlite", tick_hooks=[hook], params_from_cli=False,
                   max_sim_s=150)
    assert hook.fired is not None
    j = tmp_path / "j.sqlite"
    lost = [e for e in _events(j, "part_state") if e["state"] == "lost"]
    assert lost and lost[0]["place"] == "brush", lost
    assert "repick" in {p.rsplit("/", 1)[-1] for (p,) in sqlite3.connect(j).execute(
        "SELECT DISTINCT path FROM node_status")}        # it tried to pick the part off the brush
    asked = [e for e in _events(j, "operator_request") if "off the brush" in e["message"]]
    assert len(asked) == 1, _events(j, "operator_request")
    # nobody answered: the run ended there instead of bringing the next part to the brush
    assert "operator" in str(res.exit_reason).lower(), res.exit_reason
    on_brush = [e for e in _events(j, "part_state") if e["state"] == "on_brush" and e["t"] > lost[0]["t"]]
    assert not on_brush, on_brush


class _DropUntilOperatorAsked(_DropDuringBrush):
    """The part falls onto the bristles 1 s into the first brushing contact and the cup leaks
    until the cell asks the operator (the re-picks from the brush fail); then it seals again."""

    hold = None

    def __call__(self, run) -> None:
        super().__call__(run)
        if self.fired is not None and run.context.event_counts.get("operator_request", 0):
            vac = run.context.devices["vacuum"]
            getattr(getattr(vac, "_inner", vac), "world").faults.pop("seal_loss", None)


@pytest.mark.slow
def test_scripted_operator_takes_the_part_off_the_brush_and_the_cell_goes_on(tmp_path: Path) -> None:
    """An unattended run: the scripted operator answers the brush request with the simulator's
    hands (the part lying on the bristles goes to the reject bin), the journal says the part was
    rejected by the operator, the accounting agrees with the simulator, and the cell goes on with
    the next part to the end: it ends in a bin (stowed; in some piles rejected by the tree from
    the flipper's tray, a weakness of the tray picks, #4), nothing is left in the cell."""
    from cell.operator import AutoOperator

    cell = derived_cell(2, tmp_path)
    hook, auto = _DropUntilOperatorAsked(), AutoOperator("resume", 2.0)
    res = run_tree(TREE, cell, params={"brush_time_s": 3.0, "operator_timeout_s": 20.0},
                   journal_path=tmp_path / "j.sqlite", tick_hooks=[hook], on_run=auto.on_run,
                   params_from_cli=False, max_sim_s=250)
    assert hook.fired is not None
    j = tmp_path / "j.sqlite"
    lost = [e for e in _events(j, "part_state") if e["state"] == "lost"]
    assert lost and lost[0]["place"] == "brush", lost
    asked = [e for e in _events(j, "operator_request") if e.get("clear_station") == "brush"]
    assert len(asked) == 1 and asked[0]["part"] == lost[0]["part"], asked
    answer = _events(j, "operator_response")[0]
    assert answer["action"] == "resume" and "took" in answer["note"] and "brush" in answer["note"], answer
    assert [m["from"] for m in auto.moved] == ["brush"], auto.moved
    final = {}
    for e in _events(j, "part_state"):
        final[e["part"]] = e
    assert final[lost[0]["part"]]["state"] == "rejected" and final[lost[0]["part"]]["by"] == "operator"
    others = [e for p_, e in final.items() if p_ != lost[0]["part"]]
    assert others and any(e["state"] in ("stowed", "rejected") for e in others), final
    assert not _events(j, "accounting_violation")
    truth = _events(j, "accounting")[-1]["truth"]
    assert len(truth) == 2 and set(truth.values()) <= {"destination_bin", "reject_bin"}, truth
    assert "empty" in str(res.exit_reason).lower() or res.exit_code == 0, res.exit_reason


class _TrayPicksLeak:
    """From the moment the journal has a part in the flipper until the cell asks the operator, the
    cup seals on nothing: the part cannot be picked out of the exit tray."""

    def __init__(self):
        self.fired = None
        self.cleared = False

    def __call__(self, run) -> None:
        vac = run.context.devices["vacuum"]
        world = getattr(getattr(vac, "_inner", vac), "world")
        acc = getattr(run.context, "accounting", None)
        if self.fired is None and acc is not None and \
                any(r.get("state") == "in_flipper" for r in acc.parts.values()):
            self.fired = run.clock.now()
            world.faults["seal_loss"] = True
        if self.fired is not None and not self.cleared and \
                run.context.event_counts.get("operator_request", 0):
            world.faults.pop("seal_loss", None)
            self.cleared = True


@pytest.mark.slow
def test_part_left_in_the_flipper_is_cleared_before_the_next_part_goes_in(tmp_path: Path) -> None:
    """The tray picks fail: the cell tries once more to take the part to the reject bin, then asks
    the operator to clear the flipper (the scripted operator's hands take it out) before the next
    part is dropped in; the next part is stowed and the journal agrees with the simulator."""
    from cell.operator import AutoOperator

    cell = derived_cell(2, tmp_path)
    hook, auto = _TrayPicksLeak(), AutoOperator("resume", 2.0)
    res = run_tree(TREE, cell, params={"brush_time_s": 3.0, "operator_timeout_s": 20.0},
                   journal_path=tmp_path / "j.sqlite", tick_hooks=[hook], on_run=auto.on_run,
                   params_from_cli=False, max_sim_s=250)
    assert hook.fired is not None and hook.cleared
    j = tmp_path / "j.sqlite"
    asked = [e for e in _events(j, "operator_request") if e.get("clear_station") == "flipper_exit"]
    assert len(asked) == 1, _events(j, "operator_request")
    tag = asked[0]["part"]
    assert tag and [m["from"] for m in auto.moved] == ["flipper"], auto.moved
    # it tried once more itself first
    assert any(str(e["node"]).endswith("/pick_left_part") for e in _events(j, "failure"))
    final = {}
    for e in _events(j, "part_state"):
        final[e["part"]] = e
    assert final[tag]["state"] == "rejected" and final[tag].get("by") == "operator", final[tag]
    assert sorted(e["state"] for e in final.values()) == ["rejected", "stowed"], final
    # the next part went into the flipper only after the first was out of it
    into = [e["t"] for e in _events(j, "part_state") if e["state"] == "in_flipper" and e["part"] != tag]
    assert into and into[0] > asked[0]["t"], (into, asked[0]["t"])
    assert not _events(j, "accounting_violation")
    truth = _events(j, "accounting")[-1]["truth"]
    assert sorted(truth.values()) == ["destination_bin", "reject_bin"], truth
    assert res.exit_code == 0, res.exit_reason


@pytest.mark.slow
def test_a_part_held_far_from_its_centre_is_put_down_and_picked_nearer_it(tmp_path: Path) -> None:
    """Brushing a part held far from its centre of mass would peel it off the cup at the first
    touch: Brush puts it down on the bristles instead (centre of mass over the brush), the
    lost-part branch picks it again at its seen centre, and the side is brushed; once per part.
    The limit is lowered to 40 mm so that an ordinary pick of the classical segmenter (30-90 mm
    off centre: its pick patches come from fragments of the part) exceeds it; the network's
    whole-part masks put the cup ~15 mm from this pile's lone insole's centre."""
    cell = derived_cell(1, tmp_path)
    run_tree(TREE, cell, cycles=1, params={"brush_time_s": 2.0, "max_held_offset_m": 0.04,
                                           "segmenter": "classical"},
             journal_path=tmp_path / "j.sqlite", params_from_cli=False, max_sim_s=120)
    j = tmp_path / "j.sqlite"
    regrips = _events(j, "part_regrip")
    weighed = _events(j, "part_weighed")
    assert len(regrips) == 1, regrips                       # once per part, not after every pick
    assert regrips[0]["offset_mm"] > 40.0
    assert abs(np.hypot(*weighed[0]["com_offset_mm"]) - regrips[0]["offset_mm"]) < 1.0, weighed
    states = [(e["state"], e["t"]) for e in _events(j, "part_state")]
    after = [s for s, t in states if t >= regrips[0]["t"]]
    # put down, picked again, and the side brushed from the new grip
    assert after[:4] == ["lost", "in_cup", "on_brush", "in_cup"], after
    # the rest of the job ran to a bin (stowed; in some runs the flipper's tray pick drops it and
    # the tree takes it to the reject bin: 1 of 55 tray picks on the benches)
    assert "repick" in _leaf_runs(j) and states[-1][0] in ("stowed", "rejected"), states


class _SlipDuringBrush(_WhileBrushing):
    """0.5 s into the first brushing contact the part slides 80 mm across the cup (the fault
    campaign's part_slip): the bellows seals on it again, so the seal reading stays good."""

    after = 0.5

    def fire(self, world) -> None:
        from cell.faults.injector import _slip_vector

        world.faults["part_slip"] = _slip_vector(world, 0.08)


@pytest.mark.slow
def test_part_shifted_in_the_cup_is_weighed_and_put_back_on_the_brush(tmp_path: Path) -> None:
    """A part that slid across the cup while brushing, still sealed, is found by weighing it
    again after the lift (its centre of mass moved) and released on the brush where its centre
    of mass was, not carried to the flipper off centre (it fell beside the flipper)."""
    cell = derived_cell(1, tmp_path)
    hook = _SlipDuringBrush()
    run_tree(TREE, cell, cycles=1, params={"brush_time_s": 2.0}, journal_path=tmp_path / "j.sqlite",
             tick_hooks=[hook], params_from_cli=False, max_sim_s=60)
    assert hook.fired is not None
    j = tmp_path / "j.sqlite"
    shifted = [e for e in _events(j, "fault") if e.get("error_kind") == "part_shifted"]
    assert len(shifted) == 1, _events(j, "fault")
    weighed = [e for e in _events(j, "part_reweighed") if e["t"] == shifted[0]["t"]]
    assert 50 < np.hypot(*weighed[0]["shift_mm"]) < 110, weighed
    lost = [e for e in _events(j, "part_state") if e["state"] == "lost"]
    assert lost and lost[0]["place"] == "brush" and lost[0]["t"] >= shifted[0]["t"]
    assert "in_flipper" not in [e["state"] for e in _events(j, "part_state") if e["t"] < lost[0]["t"]]
    assert "find_lost_part" in {p.rsplit("/", 1)[-1] for (p,) in sqlite3.connect(j).execute(
        "SELECT DISTINCT path FROM node_status")}
    truth = _events(j, "accounting")[-1]["truth"]
    assert not [k for k, v in truth.items() if v in ("table", "floor", "elsewhere")], truth



class _HeavyFirstLift:
    """While the first Pick holds its part, the part weighs three parts (as if two insoles lay
    on it and came up with it); its own mass again once the cup lets go."""

    def __init__(self):
        self.fired = self.body = self.mass = None

    def __call__(self, run) -> None:
        vac = run.context.devices["vacuum"]
        cup = getattr(getattr(vac, "_inner", vac), "cup")
        world = getattr(getattr(vac, "_inner", vac), "world")
        in_pick = any(getattr(n, "cell_type", "") == "Pick" for n in run._running)
        if self.body is not None:
            if cup.held != self.body:
                p.changeDynamics(self.body, -1, mass=self.mass, physicsClientId=world.client)
                self.body = None
            return
        if self.fired is None and in_pick and cup.held is not None:
            self.fired, self.body = run.clock.now(), cup.held
            self.mass = p.getDynamicsInfo(self.body, -1, physicsClientId=world.client)[0]
            p.changeDynamics(self.body, -1, mass=3 * self.mass, physicsClientId=world.client)


@pytest.mark.slow
def test_a_load_heavier_than_one_part_is_put_back_and_picked_again(tmp_path: Path) -> None:
    """Pick weighs what came up with the cup (the F/T tared standing still above the part): three
    parts' weight is put back where it was lifted from, the pick fails and is retried, and the
    part is then stowed; nothing ends on the table."""
    hook = _HeavyFirstLift()
    run_tree(TREE, derived_cell(1, tmp_path), cycles=1, params={"brush_time_s": 2.0},
             journal_path=tmp_path / "j.sqlite", tick_hooks=[hook], params_from_cli=False,
             max_sim_s=120)
    assert hook.fired is not None
    j = tmp_path / "j.sqlite"
    heavy = _events(j, "more_than_one_part")
    assert len(heavy) == 1 and 120 < heavy[0]["load_g"] < 170, heavy
    states = [(e["part"], e["state"]) for e in _events(j, "part_state")]
    assert states[:2] == [("part-1", "in_cup"), ("part-1", "in_bin")], states
    assert states[-1][1] == "stowed", states
    weighed = _events(j, "part_weighed")
    assert weighed and 35 < weighed[0]["load_g"] < 60, weighed      # the part alone
    truth = _events(j, "accounting")[-1]["truth"]
    assert list(truth.values()) == ["destination_bin"], truth


_RUN_ONE = """
import sys, sqlite3, json
from pathlib import Path
from cell.demo import TREE, derived_cell
from cell.runner import run_tree
out = Path(sys.argv[1])
cell = derived_cell(1, out)
run_tree(TREE, cell, cycles=1, params={"brush_time_s": 2.0}, journal_path=out / "j.sqlite",
         params_from_cli=False, max_sim_s=120)
db = sqlite3.connect(out / "j.sqlite")
status = list(db.execute("SELECT tick, sim_t, path, old, new FROM node_status ORDER BY rowid"))
events = [(t, k, n, {a: b for a, b in json.loads(d).items() if a not in ("compute_s", "plan_ms")})
          for t, k, n, d in db.execute("SELECT sim_t, kind, node, data FROM events ORDER BY rowid")]
print(json.dumps({"status": status, "events": events}))
"""


@pytest.mark.slow
def test_same_seed_same_journal(tmp_path: Path) -> None:
    """Two runs in fresh processes (planning included): identical journals apart from wall time
    and measured compute times."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[1]
    outs = []
    for k in ("a", "b"):
        d = tmp_path / k
        d.mkdir()
        res = subprocess.run([sys.executable, "-c", _RUN_ONE, str(d)], cwd=root, capture_output=True,
                             text=True, timeout=600)
        assert res.returncode == 0, res.stderr[-2000:]
        outs.append(json.loads(res.stdout.strip().splitlines()[-1]))
    assert len(outs[0]["status"]) > 50
    assert outs[0]["status"] == outs[1]["status"]
    assert outs[0]["events"] == outs[1]["events"]


@pytest.mark.slow
def test_brush_approach_too_near_the_bristles_is_made_higher(tmp_path: Path, monkeypatch) -> None:
    """The planner finds the held part's approach to the brush inside its clearance margin (a part
    held low): Brush approaches 30 mm higher once, descends further, and brushes the side."""
    from behaviors import decaking
    from behaviors.motion import MovesMixin
    from planning.errors import GoalInCollision

    targets = []
    real = MovesMixin.transit_to

    def transit_to(self, arm, target, approach=0.0, watch=None):
        if isinstance(self, decaking.Brush):
            targets.append(np.asarray(target.position, float))
            if len(targets) == 1:
                raise GoalInCollision("brush vs held part part-1", 0.0025, 0.01,
                                      where="approach line at the brush")
        return (yield from real(self, arm, target, approach, watch))

    monkeypatch.setattr(MovesMixin, "transit_to", transit_to)
    cell = derived_cell(1, tmp_path)
    run_tree(TREE, cell, cycles=1, params={"brush_time_s": 2.0}, journal_path=tmp_path / "j.sqlite",
             params_from_cli=False, max_sim_s=120)
    j = tmp_path / "j.sqlite"
    raised = _events(j, "brush_approach_raised")
    assert len(raised) == 1 and raised[0]["by_m"] == pytest.approx(decaking.BRUSH_HOVER_RAISE_M)
    assert len(targets) >= 2
    assert targets[1][2] - targets[0][2] == pytest.approx(decaking.BRUSH_HOVER_RAISE_M, abs=1e-9)
    assert np.allclose(targets[1][:2], targets[0][:2])
    states = [e["state"] for e in _events(j, "part_state")]
    assert states[:3] == ["in_cup", "on_brush", "in_cup"], states      # the side was brushed


class _WorldProbe:
    """Device wrapper (arm): while brushing, where the tool's X axis points (Pick takes a part
    along it); when the cell closes, which parts lie in the destination bin and whether they are
    fixed bodies."""

    def __init__(self):
        self.brush_x: list[tuple[float, float]] = []
        self.stowed: dict[str, bool] = {}

    def __call__(self, name, dev):
        if getattr(dev, "kind", "") != "arm":
            return dev
        arm = getattr(dev, "_inner", dev)
        inner_close, probe = dev.close, self

        def close() -> None:
            scene = arm.world.scene
            probe.stowed = {pid: pt.frozen for pid, pt in scene.parts.items()
                            if scene.locate(pt) == "destination_bin"}
            inner_close()
        dev.close = close
        self.arm = arm
        return dev

    def tick(self, run) -> None:
        arm = getattr(self, "arm", None)
        if arm is not None and type(getattr(arm, "motion", None)).__name__ == "ForcePathMotion":
            x = arm.kin.fk(arm.q_cmd)[:3, 0]
            self.brush_x.append((float(x[0]), float(x[1])))


@pytest.mark.slow
def test_parts_brushed_along_the_brush_and_fixed_once_stowed(tmp_path: Path) -> None:
    """Brush (`along_brush`) lays the held part along the brush's 300 mm side (world X here), and
    the stowed parts that came to rest are fixed bodies (rest.freeze_in) when the run ends."""
    cell = derived_cell(2, tmp_path)
    probe = _WorldProbe()
    res = run_tree(TREE, cell, params={"brush_time_s": 2.0}, journal_path=tmp_path / "j.sqlite",
                   tick_hooks=[probe.tick], device_wrappers=[probe], params_from_cli=False,
                   max_sim_s=300)
    assert "empty" in str(res.exit_reason), res.exit_reason
    assert probe.brush_x
    # tool X within the levelling tilt (<= 12 deg) of the brush's long side, either way round
    angles = [abs(np.degrees(np.arctan2(y, x))) for x, y in probe.brush_x]
    assert max(min(a, 180.0 - a) for a in angles) < 15.0, max(angles)
    assert len(probe.stowed) == 2 and all(probe.stowed.values()), probe.stowed

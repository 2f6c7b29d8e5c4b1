"""Part accounting: where every part is, from the `part_state` events the behaviours emit.

States (behaviors/decaking.py): in_bin (before its first pick, or put back into the origin bin), in_cup, on_brush, lost (with the
place it was lost at), dropped (fell from the cup while lifting), in_flipper, stowed, rejected. The invariant "every part is somewhere known"
is checked on every event: the event names a part, a known state and a place; the move is one a
part can make (a part in the flipper or on the floor cannot be stowed without being picked
again; stowed and rejected are final; only the operator, `by: operator`, takes a lost, dropped
or flipper-bound part to the reject bin without the cup); the cup holds at most one part. A violation is journaled
as `accounting_violation` at once (the run goes on: the journal must say what happened).

At the end of a run (`finish()`) every part is stowed, rejected, or flagged with its last known
place (`part_flagged`: left in the cup, lost on the brush, in the flipper...). In simulation the
accounting also records which simulated body each part tag is (`part_truth`, read from the
suction cup when the part is first in the cup) and, at the end, checks the claims against the
simulator's ground truth: a part that is not where the journal says is `misplaced`, one that has
left every station (floor, elsewhere) is `lost`.
"""
from __future__ import annotations

from typing import Any

STATES = ("in_bin", "in_cup", "on_brush", "lost", "dropped", "in_flipper", "stowed", "rejected")
FINAL = ("stowed", "rejected")
HELD = ("in_cup", "on_brush")
# state -> states it may go to
MOVES: dict[str, set[str]] = {
    "in_bin": {"in_cup"},
    # in_bin from the cup: put back into the origin bin (a second part found on the brush)
    "in_cup": {"in_cup", "on_brush", "lost", "dropped", "in_flipper", "stowed", "rejected", "in_bin"},
    "on_brush": {"on_brush", "in_cup", "lost", "dropped", "in_flipper", "stowed", "rejected", "in_bin"},
    "lost": {"in_cup", "lost", "dropped"},
    "dropped": {"in_cup", "lost", "dropped"},   # fell from the cup (Pick lift): place = below where
    "in_flipper": {"in_cup", "lost"},
    "stowed": set(),
    "rejected": set(),
}
# what the operator may do besides (`by: operator`, OperatorPause clear_station): take a part
# that the cell lost, dropped or left in the flipper (or still has in the cup) to the reject bin
OPERATOR_MOVES: dict[str, set[str]] = {s: {"rejected"} for s in ("lost", "dropped", "in_flipper")}
# where a final or flagged state must be in the simulator (scene.locate names)
TRUTH_PLACES = {"stowed": {"destination_bin"}, "rejected": {"reject_bin"}, "in_cup": {"held"},
                "in_bin": {"origin_bin"},
                "on_brush": {"held", "brush"},
                "in_flipper": {"flipper", "flipper_exit", "flipper:entrance", "flipper:chute"}}


class PartAccounting:
    def __init__(self) -> None:
        self.parts: dict[str, dict] = {}     # tag -> {state, place, t, history}
        self.violations: list[dict] = []
        self.truth: dict[str, str] = {}      # tag -> simulated part id
        self.context: Any = None
        self.world: Any = None
        self._emit: Any = None

    # --- wiring (cell.runner) ---
    def device_wrapper(self, name: str, device: Any) -> Any:
        if self.world is None:
            w = getattr(device, "world", None) or getattr(getattr(device, "_inner", None), "world", None)
            if w is not None and getattr(w, "scene", None) is not None:
                self.world = w
        return device

    def attach(self, context: Any) -> None:
        from .faults.injector import add_event_tap
        self.context = context
        self._emit = context.emit
        context.accounting = self   # cell resume preloads it
        add_event_tap(context, self.observe)

    def preload(self, states: dict[str, dict], truth: dict[str, str] | None = None) -> None:
        """Start from what an earlier run's journal knows (cell resume)."""
        for tag, st in states.items():
            self.parts[tag] = {"state": st["state"], "place": st.get("place"), "t": st.get("t"),
                               "history": [(st.get("t"), st["state"], st.get("place"))]}
        self.truth.update(truth or {})

    # --- the invariant, on every event ---
    def observe(self, kind: str, data: dict) -> None:
        if kind != "part_truth" and self.world is not None:
            # the simulated cup attaches its body when the vacuum has built up, which can be a
            # step after the seal check journaled "in_cup": ask again at every later event while
            # the part is held (a load put straight back had no truth, and the same insole picked
            # again under a new tag counted as a part left in the bin)
            for tag, rec in self.parts.items():
                if rec.get("state") in HELD and tag not in self.truth:
                    self._record_truth(tag)
        if kind == "safety":
            self._vacuum_lost(data)
            return
        if kind != "part_state":
            return
        tag, state, place, t = data.get("part"), data.get("state"), data.get("place"), data.get("t")
        problems = []
        if not tag:
            problems.append("part_state without a part tag")
        if state not in STATES:
            problems.append(f"unknown state {state!r}")
        if not place:
            problems.append("no place given")
        prev = self.parts.get(tag, {"state": "in_bin", "place": "origin_bin"}) if tag else None
        allowed = MOVES[prev["state"]] if prev is not None else set()
        if prev is not None and data.get("by") == "operator":
            allowed = allowed | OPERATOR_MOVES.get(prev["state"], set())
        if prev is not None and state in STATES and state not in allowed:
            problems.append(f"{tag} cannot go from {prev['state']} ({prev.get('place')}) to {state}")
        if state in HELD:
            others = [p for p, s in self.parts.items() if p != tag and s["state"] in HELD]
            if others:
                problems.append(f"cup holds {', '.join(others)} already, now {tag}")
        for msg in problems:
            self._violation(msg, tag, state, place, t, data.get("node"))
        if tag and state in STATES:
            rec = self.parts.setdefault(tag, {"history": []})
            rec.update(state=state, place=place, t=t, node=data.get("node"))
            rec["history"].append((t, state, place))
            if state in HELD and tag not in self.truth:
                self._record_truth(tag)

    def _vacuum_lost(self, data: dict) -> None:
        """The supervisor saw the cup's vacuum drop (vacuum-loss policy) while the journal has a part
        in the cup, and no behaviour was watching the seal (the arm stopped between moves, e.g.
        after a protective stop): the part fell below the cup. Journal it lost there, or the
        journal keeps a part in a cup that is empty."""
        if "vacuum lost" not in str(data.get("message", "")) or self._emit is None:
            return
        for tag in [t for t, rec in self.parts.items() if rec["state"] in HELD]:
            place = "below the cup"
            for dev in getattr(self.context, "devices", {}).values():
                if getattr(dev, "kind", None) == "arm":
                    try:
                        pos = dev.state().tcp_pose.position
                        place = f"below [{pos[0]:.3f}, {pos[1]:.3f}, {pos[2]:.3f}]"
                    except Exception:  # noqa: BLE001 -- the place is a best effort, the loss is not
                        pass
                    break
            # through the run's (tapped) emit: this accounting and the fault matcher see it too
            self.context.emit("part_state", node="accounting", part=tag, state="lost", place=place,
                              reason=f"vacuum lost while the journal had {tag} in the cup")

    def _violation(self, msg: str, tag: Any, state: Any, place: Any, t: Any, node: Any) -> None:
        v = {"message": msg, "part": tag, "state": state, "place": place, "t": t, "node": node}
        self.violations.append(v)
        if self._emit is not None:
            self._emit("accounting_violation", **{k: v for k, v in v.items() if k != "t"})

    def _record_truth(self, tag: str) -> None:
        w = self.world
        if w is None:
            return
        scene = w.scene
        for body in list(getattr(w, "attached", {})):
            part = scene.part_by_body(body)
            if part is not None:
                self.truth[tag] = part.id
                if self._emit is not None:
                    self._emit("part_truth", part=tag, sim_part=part.id)
                return

    # --- end of run ---
    def finish(self) -> dict:
        """Flag every part that is not stowed or rejected, check against ground truth."""
        flagged = []
        for tag, rec in self.parts.items():
            if rec["state"] not in FINAL:
                f = {"part": tag, "state": rec["state"], "place": rec.get("place")}
                flagged.append(f)
                if self._emit is not None:
                    self._emit("part_flagged", **f)
        truth = self.check_truth()
        out = {"parts": {t: {"state": r["state"], "place": r.get("place")} for t, r in self.parts.items()},
               "stowed": sum(r["state"] == "stowed" for r in self.parts.values()),
               "rejected": sum(r["state"] == "rejected" for r in self.parts.values()),
               "flagged": flagged, "violations": list(self.violations), **truth}
        if self._emit is not None:
            self._emit("accounting", **{k: v for k, v in out.items() if k != "parts"})
        return out

    @staticmethod
    def _in_station_part(scene: Any, pid: str) -> str | None:
        """`scene.locate` knows each station's main area only; a part resting in another named
        region of a station (the flipper's entrance, or anywhere in its chute) is still inside that
        station."""
        import pybullet as p
        pos = p.getBasePositionAndOrientation(scene.parts[pid].body, physicsClientId=scene.client)[0]
        for name, info in scene.stations.items():
            for rname, reg in getattr(info, "regions", {}).items():
                if rname != "area" and reg.contains(pos, margin=0.03):
                    return f"{name}:{rname}"
        return None

    def check_truth(self) -> dict:
        w = self.world
        if w is None or getattr(w, "scene", None) is None:
            return {"truth": None}
        scene = w.scene
        where = scene.locations()
        by_sim = {v: k for k, v in self.truth.items()}
        lost, misplaced = [], []
        for pid, loc in where.items():
            tag = by_sim.get(pid)
            if loc == "elsewhere":
                loc = where[pid] = self._in_station_part(scene, pid) or loc
            if loc in ("floor", "elsewhere"):
                lost.append({"sim_part": pid, "part": tag, "truth": loc})
                continue
            if tag is None:
                if loc not in ("origin_bin",):
                    # never picked per the journal, yet not in the origin bin
                    misplaced.append({"sim_part": pid, "part": None, "truth": loc, "journal": "in_bin"})
                continue
            st = self.parts.get(tag, {}).get("state")
            ok = TRUTH_PLACES.get(st)
            if st in ("lost", "dropped"):
                ok = {self.parts[tag].get("place"), "table", "origin_bin", "brush"}
            if ok is not None and loc not in ok:
                misplaced.append({"sim_part": pid, "part": tag, "truth": loc, "journal": st})
        return {"truth": where, "parts_total": len(where), "lost": lost, "misplaced": misplaced}

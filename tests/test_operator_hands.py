"""The simulated operator's hands (sim_drivers/operator_hands.py): what lies on a station, and the
part a request names wherever it is, ends in the reject bin, at rest, one part above the other; a
part on the cup is taken off it only when the request names it."""
from __future__ import annotations

import pybullet as p

from sim_drivers.operator_hands import clear_station, parts_on
from sim_drivers.scene import build_scene
from test_stations_fakeworld import FakeWorld

STATIONS = {"flipper": None, "destination_bin": None}


def _scene(parts: int = 2):
    w = FakeWorld(seed=2)
    sc = w.scene = build_scene(w, {"parts": {"insole": parts}, "stations": STATIONS})
    return w, sc


def _put_on_brush(w, sc, pid: str) -> None:
    reg = sc.stations["brush"].regions["area"]
    x, y = (reg.lo[0] + reg.hi[0]) / 2, (reg.lo[1] + reg.hi[1]) / 2
    body = sc.parts[pid].body
    p.resetBasePositionAndOrientation(body, [x, y, reg.hi[2] + 0.03], [0, 0, 0, 1],
                                      physicsClientId=w.client)
    p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=w.client)
    w.run(1.0)


class _Cup:
    """Stands in for the SuctionCup: holds one body by a fixed constraint."""

    def __init__(self, w, body):
        self.w, self.held = w, body
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=w.client)
        self.c = p.createConstraint(body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos,
                                    childFrameOrientation=orn, physicsClientId=w.client)
        w.attached[body] = self.c

    def release(self):
        p.removeConstraint(self.c, physicsClientId=self.w.client)
        self.w.attached.pop(self.held, None)
        self.held = None


def test_a_part_on_the_brush_goes_to_the_reject_bin_and_settles_there():
    w, sc = _scene(1)
    pid = next(iter(sc.parts))
    _put_on_brush(w, sc, pid)
    assert parts_on(w, "brush") == [pid]
    moved = clear_station(w, "brush")
    assert moved == [{"part": pid, "from": "brush", "to": "reject_bin"}]
    w.run(2.0)
    assert sc.locate(pid) == "reject_bin"
    lin, ang = p.getBaseVelocity(sc.parts[pid].body, physicsClientId=w.client)
    assert max(map(abs, lin)) < 0.01 and max(map(abs, ang)) < 0.1      # at rest in it
    assert clear_station(w, "brush") == []                              # nothing left there
    w.close()


def test_the_named_part_is_taken_off_the_cup_others_on_it_stay_and_parts_stack():
    w, sc = _scene(2)
    a, b = list(sc.parts)
    _put_on_brush(w, sc, a)
    clear_station(w, "brush")
    w.run(1.5)
    top_of_a = p.getAABB(sc.parts[a].body, physicsClientId=w.client)[1][2]
    cup = w.suction_cup = _Cup(w, sc.parts[b].body)
    assert clear_station(w, "flipper_exit") == []      # on the cup, not named: it stays
    assert cup.held == sc.parts[b].body
    moved = clear_station(w, "flipper_exit", also=[b])
    assert moved == [{"part": b, "from": "the cup", "to": "reject_bin"}]
    assert cup.held is None and not w.attached
    # laid above what is already in the bin, not into it
    assert p.getAABB(sc.parts[b].body, physicsClientId=w.client)[0][2] > top_of_a
    w.run(2.0)
    assert sc.locate(a) == sc.locate(b) == "reject_bin"
    w.close()

"""What a person does in the simulated cell when the cell asks them to clear a station.

An `OperatorPause` with `clear_station: brush` asks the operator to take the parts lying on that
station (and the part the request names, wherever it ended up) to the reject bin. On hardware a
person does it; in simulation the scripted operator of unattended runs (`cell.operator.
AutoOperator`) calls `clear_station` before it answers "resume", so the run goes on in the state a
real operator would have left (without it a part lost on the brush stays there and the next part
is brushed on top of it).

The hands are the simulator's: parts are lifted out of the world's physics and laid in the reject
bin, flat, along its diagonal (an insole is longer than the bin), each above what is already in
it, then left to settle by physics. Where they were and where they went is returned for the
operator's note (journaled with the answer).
"""
from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np
import pybullet as p

REJECT_BIN = "reject_bin"
# a cell-config station that is one place of a larger station: clearing it clears all of it
# (the flipper's exit tray and entrance are the flipping station: chute, tray, entrance)
_FLIPPER = ("flipper", "flipper_exit", "flipper:entrance", "flipper:chute")
STATION_PLACES = {"flipper_exit": _FLIPPER, "flipper_entrance": _FLIPPER, "flipper": _FLIPPER}


def parts_on(world: Any, station: str) -> list[str]:
    """Ids of the simulated parts whose centre of mass is in `station` (scene.locate; for a place
    of the flipping station, anywhere in it)."""
    scene = getattr(world, "scene", None)
    if scene is None or not hasattr(scene, "locate"):
        return []
    places = STATION_PLACES.get(station, (station,))
    return [pid for pid in scene.parts if scene.locate(pid) in places]


def clear_station(world: Any, station: str, also: Iterable[str] = (),
                  to: str = REJECT_BIN) -> list[dict]:
    """Take every part lying on `station`, and the parts `also` (simulated part ids) wherever they
    are, to the bin `to`. A part in `also` that the cup holds (wedged in the flipper's tray when a
    lift stopped the arm) is taken off the cup first; any other held part stays. Returns one entry
    per part moved: {part, from, to}. Nothing to move, or no such bin: []."""
    scene = getattr(world, "scene", None)
    if scene is None or to not in getattr(scene, "stations", {}):
        return []
    also = list(also)
    wanted = list(dict.fromkeys([*parts_on(world, station), *also]))
    moved = []
    for pid in wanted:
        if pid not in scene.parts:
            continue
        where = scene.locate(pid)
        if where == to:
            continue
        if where == "held":
            if pid not in also or not take_off_tool(world, scene.parts[pid].body):
                continue
            where = "the cup"
        lay_in_bin(world, pid, to)
        moved.append({"part": pid, "from": where, "to": to})
    return moved


def take_off_tool(world: Any, body: int) -> bool:
    """Pull a part off the suction cup by hand (its constraint goes; the cup, still on, seals on
    nothing once the part is away). False when the cup does not hold `body`."""
    cup = getattr(world, "suction_cup", None)
    if cup is None or cup.held != body:
        return False
    cup.release()
    return True


def lay_in_bin(world: Any, pid: str, bin_name: str = REJECT_BIN, clearance: float = 0.01) -> None:
    """Put part `pid` into bin `bin_name`: flat, centred, its long side along the bin's diagonal,
    `clearance` above the highest thing in the bin (the bin's floor or the parts in it), at rest."""
    scene = world.scene
    cid = world.client
    part = scene.parts[pid]
    scene.thaw(part.body)        # a fixed body (pinned in the pile, frozen in a bin): free it
    reg = scene.stations[bin_name].regions["area"]
    lo, hi = np.asarray(reg.lo, float), np.asarray(reg.hi, float)
    top = float(lo[2])
    for other_id, other in scene.parts.items():
        if other_id != pid and scene.locate(other_id) == bin_name:
            top = max(top, p.getAABB(other.body, physicsClientId=cid)[1][2])
    yaw = math.atan2(hi[1] - lo[1], hi[0] - lo[0])
    q = p.getQuaternionFromEuler((0.0, 0.0, yaw))
    # turned first, to measure how far its lowest point is below its centre of mass (the pose
    # pybullet sets and reports is the COM frame's)
    pos0, _ = p.getBasePositionAndOrientation(part.body, physicsClientId=cid)
    p.resetBasePositionAndOrientation(part.body, pos0, q, physicsClientId=cid)
    below = float(pos0[2] - p.getAABB(part.body, physicsClientId=cid)[0][2])
    centre = (lo[:2] + hi[:2]) / 2
    com_world = [float(centre[0]), float(centre[1]), top + clearance + below]
    p.resetBasePositionAndOrientation(part.body, com_world, q, physicsClientId=cid)
    p.resetBaseVelocity(part.body, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], physicsClientId=cid)
    p.changeDynamics(part.body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=cid)

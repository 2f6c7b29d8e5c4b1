"""The simulator hooks the fault types need: part slip from the cup, flipper jam."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from cell.clock import SimClock


@pytest.fixture(scope="module")
def world():
    from sim_drivers.world import SimWorld
    w = SimWorld({"scene": {"layout": "decaking", "parts": {"insole": 1}, "powder": {"enabled": False},
                            "spawn": {"settle_s": 0.3}}}, SimClock(), seed=2)
    yield w
    w.close()


def test_part_slip_releases_the_held_part_sideways(world):
    from sim_drivers.devices.vacuum import suction_cup
    cup = suction_cup(world)
    part = next(iter(world.scene.parts.values()))
    cup.relay = True
    cup._attach(part.body)
    before = np.array(p.getBasePositionAndOrientation(part.body, physicsClientId=world.client)[0])
    world.faults["part_slip"] = (0.045, 0.0, 0.01)
    world.substep()
    after = np.array(p.getBasePositionAndOrientation(part.body, physicsClientId=world.client)[0])
    assert cup.held is None and part.body not in world.attached
    assert "part_slip" not in world.faults               # consumed once
    assert after[0] - before[0] == pytest.approx(0.045, abs=0.01)
    cup.relay = False


def test_flipper_jam_holds_a_part_in_the_entrance(world):
    part = next(iter(world.scene.parts.values()))
    reg = world.scene.stations["flipper"].regions["entrance"]
    centre = (np.asarray(reg.lo) + np.asarray(reg.hi)) / 2
    p.resetBasePositionAndOrientation(part.body, centre.tolist(), (0, 0, 0, 1), physicsClientId=world.client)
    p.resetBaseVelocity(part.body, (0, 0, 0), (0, 0, 0), physicsClientId=world.client)
    p.changeDynamics(part.body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, physicsClientId=world.client)
    world.faults["flipper_jam"] = True
    for _ in range(125):                                   # 0.5 s at 250 Hz
        world.substep()
    assert part.body in world.scene._jams
    held = np.array(p.getBasePositionAndOrientation(part.body, physicsClientId=world.client)[0])
    assert np.linalg.norm(held - centre) < 0.01            # jammed where it entered
    world.faults.pop("flipper_jam")
    for _ in range(250):
        world.substep()
    freed = np.array(p.getBasePositionAndOrientation(part.body, physicsClientId=world.client)[0])
    assert np.linalg.norm(freed - held) > 0.02             # released: it goes on into the chute

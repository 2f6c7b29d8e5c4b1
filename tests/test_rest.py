"""The rest detector (sim_drivers/rest.py): parts that stay put go to sleep, moving parts never do,
contact wakes them again; the scene config validates its section."""
from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
from pydantic import ValidationError

from sim_drivers.rest import RestCfg, RestDetector
from sim_drivers.scene import SceneConfig, build_scene
from test_stations_fakeworld import FakeWorld

ONLY_BIN = {"brush": None, "flipper": None, "destination_bin": None, "reject_bin": None,
            "table": None}


def _awake(client: int, body: int) -> bool:
    lin, ang = p.getBaseVelocity(body, physicsClientId=client)
    return any(lin) or any(ang)


def _disturbed_pile(rest: dict) -> tuple[FakeWorld, list[int], list]:
    """Three insoles settled in the origin bin, then woken as the cup wakes them."""
    w = FakeWorld(seed=3)
    sc = build_scene(w, {"parts": {"insole": 3}, "stations": ONLY_BIN, "rest": rest})
    bodies = [pt.body for pt in sc.parts.values()]
    before = [p.getBasePositionAndOrientation(b, physicsClientId=w.client)[0] for b in bodies]
    for pt in sc.parts.values():
        pt.wake()
    return w, bodies, before


def test_a_disturbed_pile_goes_back_to_sleep_where_it_lay():
    w, bodies, before = _disturbed_pile({})
    try:
        w.run(0.5)
        assert any(_awake(w.client, b) for b in bodies)
        w.run(4.0)
        assert not any(_awake(w.client, b) for b in bodies)
        after = [p.getBasePositionAndOrientation(b, physicsClientId=w.client)[0] for b in bodies]
        assert np.max(np.linalg.norm(np.subtract(after, before), axis=1)) < 0.01
    finally:
        w.close()


def test_the_detector_is_what_puts_the_pile_to_sleep():
    """Without it, bullet's own velocity test keeps a jittering pile awake (why it exists)."""
    w, bodies, _ = _disturbed_pile({"enabled": False})
    try:
        w.run(4.5)
        assert any(_awake(w.client, b) for b in bodies)
    finally:
        w.close()


def _box_on_a_constraint(w: FakeWorld, held) -> tuple[int, int, RestDetector]:
    """A 50 g box hanging at z 0.5 on a world constraint, watched by a detector (`held()`: what
    the tool holds). Bullet's own velocity test is off (a tiny threshold): only the detector can
    put it to sleep."""
    box = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.03, 0.03, 0.01], physicsClientId=w.client)
    body = p.createMultiBody(0.05, box, basePosition=[0, 0, 0.5], physicsClientId=w.client)
    p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING,
                     sleepThreshold=1e-12, physicsClientId=w.client)
    det = RestDetector(w.client, RestCfg(), 1 / w.dt_phys, lambda: [body], held)
    w.add_monitor(det)
    cons = p.createConstraint(body, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], [0, 0, 0.5],
                              physicsClientId=w.client)
    return body, cons, det


def test_a_slowly_moving_part_is_never_put_to_sleep_and_sleeps_once_it_stops():
    w = FakeWorld(seed=0)
    try:
        body, cons, det = _box_on_a_constraint(w, dict)
        speed = 0.008                      # 8 mm/s: 8 mm per window of 1 s (the limit is 6)
        for i in range(int(3.0 / w.dt_phys)):
            p.changeConstraint(cons, [speed * i * w.dt_phys, 0, 0.5], maxForce=50,
                               physicsClientId=w.client)
            w.substep()
        assert det.slept == 0 and _awake(w.client, body)
        w.run(1.6)                        # held still by the constraint: at rest
        assert det.slept >= 1 and not _awake(w.client, body)
    finally:
        w.close()


def test_a_held_part_is_never_put_to_sleep():
    w = FakeWorld(seed=0)
    try:
        body, _, det = _box_on_a_constraint(w, lambda: {body: 1})
        w.run(3.0)
        assert det.slept == 0
    finally:
        w.close()


def test_rest_section_is_validated():
    assert SceneConfig.model_validate({"rest": {"window_s": 0.5}}).rest.window_s == 0.5
    with pytest.raises(ValidationError, match="max_move"):
        SceneConfig.model_validate({"rest": {"max_move": 1.0}})
    with pytest.raises(ValidationError, match="window_s"):
        SceneConfig.model_validate({"rest": {"window_s": 0}})


def _woken_by_a_neighbour(cid: int, substep) -> bool:
    """A sleeping box on its own floor 1 m from the arm, a box on a constraint swinging 20-40 mm
    beside it: whether the sleeping one wakes (their bounding boxes join one island)."""
    box = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.05, 0.05, 0.01], physicsClientId=cid)
    ground = p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid),
                               basePosition=[1, 1, 1.0], physicsClientId=cid)
    for state in (p.ACTIVATION_STATE_ENABLE_SLEEPING, p.ACTIVATION_STATE_DISABLE_WAKEUP,
                  p.ACTIVATION_STATE_SLEEP):
        p.changeDynamics(ground, -1, activationState=state, physicsClientId=cid)
    a = p.createMultiBody(0.05, box, basePosition=[1, 1, 1.01], physicsClientId=cid)
    p.changeDynamics(a, -1, activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING, physicsClientId=cid)
    b = p.createMultiBody(0.05, box, basePosition=[1.13, 1, 1.05], physicsClientId=cid)
    cons = p.createConstraint(b, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], [1.13, 1, 1.05],
                              physicsClientId=cid)
    for _ in range(125):
        substep()
    p.changeDynamics(a, -1, activationState=p.ACTIVATION_STATE_SLEEP, physicsClientId=cid)
    substep()                        # the island goes to sleep in the next step (or not)
    woke = False
    for i in range(400):
        p.changeConstraint(cons, [1.13 + 0.02 * np.sin(i * 0.02), 1, 1.05], maxForce=50,
                           physicsClientId=cid)
        substep()
        woke = woke or _awake(cid, a)
    return woke


@pytest.mark.parametrize("threshold, stays_asleep", [(None, False), (0.005, True)])
def test_contact_breaking_threshold_decides_how_near_a_moving_body_wakes_a_sleeping_one(
        threshold, stays_asleep):
    """world: contact_breaking_threshold_m reaches pybullet: bounding boxes grow by it, so with
    pybullet's 0.02 m a box moving 30 mm away wakes a sleeping one (one island), with 5 mm not."""
    from cell.clock import SimClock
    from sim_drivers.world import SimWorld

    cfg = {"physics_hz": 250, "scene": None}
    if threshold is not None:
        cfg["contact_breaking_threshold_m"] = threshold
    w = SimWorld(cfg, SimClock(), seed=0)
    try:
        assert _woken_by_a_neighbour(w.client, w.substep) is not stays_asleep
    finally:
        w.close()


def test_a_closed_world_puts_the_process_wide_threshold_back():
    """Bullet keeps the threshold in a global: a world that changed it restores pybullet's
    default on close, or every later client in the process (tests, planning) would inherit it."""
    from cell.clock import SimClock
    from sim_drivers.world import SimWorld

    SimWorld({"physics_hz": 250, "scene": None, "contact_breaking_threshold_m": 0.005},
             SimClock(), seed=0).close()
    w = FakeWorld(seed=0, physics_hz=250)
    try:
        assert _woken_by_a_neighbour(w.client, w.substep)
    finally:
        w.close()


def test_parts_at_rest_in_an_output_bin_become_fixed_and_a_part_put_on_them_lands_on_top():
    """`freeze_in`: stowed parts that came to rest are fixed bodies where they lay; a part put
    down on the pile rests on it (not through it) without moving it; thawing (the cup sealing on
    one) gives a free body again at the same place, with its mass."""
    w = FakeWorld(seed=3)   # the origin bin stands in for an output bin here
    sc = build_scene(w, {"parts": {"insole": 3}, "stations": ONLY_BIN,
                         "rest": {"freeze_in": ["origin_bin"]}})
    try:
        parts = list(sc.parts.values())
        for pt in parts:
            pt.wake()
        w.run(0.3)
        assert not any(pt.frozen for pt in parts)          # one second of rest first
        w.run(2.0)
        assert all(pt.frozen for pt in parts) and sc.rest.frozen == 3
        assert all(p.getDynamicsInfo(pt.body, -1, physicsClientId=w.client)[0] == 0.0 for pt in parts)
        assert set(w.bodies[pt.id] for pt in parts) == set(pt.body for pt in parts)
        frozen_at = [pt.pose().position for pt in parts]
        top = max(p.getAABB(pt.body, physicsClientId=w.client)[1][2] for pt in parts)
        reg = sc.stations["origin_bin"].regions["area"]
        cx, cy = (reg.lo[0] + reg.hi[0]) / 2, (reg.lo[1] + reg.hi[1]) / 2
        box = p.createMultiBody(0.2, p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.04, 0.04, 0.01],
                                                            physicsClientId=w.client),
                                basePosition=[cx, cy, top + 0.05], physicsClientId=w.client)
        w.run(1.0)
        z = p.getBasePositionAndOrientation(box, physicsClientId=w.client)[0][2]
        assert z > top - 0.02                                # on the pile, not in it
        assert np.allclose([pt.pose().position for pt in parts], frozen_at, atol=1e-9)
        # thaw: a free body again, where it was, with the part's mass and powder
        pt = parts[0]
        old = pt.body
        new = sc.thaw(old)
        assert not pt.frozen and pt.body == new and w.bodies[pt.id] == new
        assert p.getDynamicsInfo(new, -1, physicsClientId=w.client)[0] == pytest.approx(pt.mass())
        assert np.allclose(pt.pose().position, frozen_at[0], atol=1e-6)
        assert sc.thaw(new) == new                           # not frozen: nothing to do
    finally:
        w.close()


def test_parts_at_rest_outside_the_output_bins_only_sleep():
    w = FakeWorld(seed=3)   # neither an output bin nor a `hold_in` station: they only sleep
    sc = build_scene(w, {"parts": {"insole": 3}, "stations": ONLY_BIN, "rest": {"hold_in": []}})
    try:
        for pt in sc.parts.values():
            pt.wake()
        w.run(3.0)
        assert sc.rest.frozen == 0 and sc.rest.slept >= 3
        assert not any(pt.frozen for pt in sc.parts.values())
        assert not any(_awake(w.client, pt.body) for pt in sc.parts.values())
    finally:
        w.close()


def _pinned_pile(seed: int = 3, n: int = 3):
    """Insoles settled in the origin bin (the decaking default `hold_in: [origin_bin]`), given a
    second and a half to be pinned."""
    w = FakeWorld(seed=seed)
    sc = build_scene(w, {"parts": {"insole": n}, "stations": ONLY_BIN})
    for pt in sc.parts.values():
        pt.wake()
    w.run(1.5)
    for _ in range(20):         # a part still settling is pinned once it has rested a second
        if all(pt.frozen for pt in sc.parts.values()):
            break
        w.run(0.2)
    return w, sc


def _box(w: FakeWorld, at, half=(0.03, 0.03, 0.01), mass=0.2) -> int:
    shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(half), physicsClientId=w.client)
    return p.createMultiBody(mass, shape, basePosition=list(at), physicsClientId=w.client)


def test_parts_at_rest_in_the_origin_bin_are_pinned_until_something_held_comes_near():
    """`hold_in`: the pile's parts become fixed bodies once they rest; a held body (what the tool
    holds counts as the tool) far from a part leaves it fixed, one within the wake margin frees
    it, where it lay, with its mass, and it is not pinned again while the tool stays near."""
    w, sc = _pinned_pile()
    try:
        parts = list(sc.parts.values())
        assert all(pt.frozen for pt in parts) and sc.rest.pinned == 3 and sc.woken == 0
        assert w.time < 2.0                      # at rest within a second of being woken
        assert all(p.getDynamicsInfo(pt.body, -1, physicsClientId=w.client)[0] == 0.0 for pt in parts)
        reg = sc.stations["origin_bin"].regions["area"]
        far = _box(w, (reg.hi[0] + 0.5, reg.hi[1] + 0.5, 0.5), mass=0.0)
        w.attached[far] = -1
        w.run(0.5)
        assert all(pt.frozen for pt in parts) and sc.woken == 0
        del w.attached[far]
        # above the highest part, within the margin of its bounding box
        top = max(parts, key=lambda pt: p.getAABB(pt.body, physicsClientId=w.client)[1][2])
        lo, hi = p.getAABB(top.body, physicsClientId=w.client)
        at = top.pose().position
        x, y, z = (lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] + 0.03
        over = _box(w, (x, y, z), mass=0.0)
        while not p.getClosestPoints(over, top.body, 0.008, physicsClientId=w.client):
            z -= 0.002          # down to 8 mm above the part (the margin is 15 mm)
            p.resetBasePositionAndOrientation(over, (x, y, z), (0, 0, 0, 1), physicsClientId=w.client)
        w.run(0.1)
        assert top.frozen                        # not held: a body passing by wakes nothing
        w.attached[over] = -1
        w.run(0.1)
        assert not top.frozen and sc.woken >= 1
        assert p.getDynamicsInfo(top.body, -1, physicsClientId=w.client)[0] == pytest.approx(top.mass())
        w.run(2.0)   # resting under the held body: it sleeps, it is not pinned again
        assert not top.frozen
        assert np.linalg.norm(np.subtract(top.pose().position, at)) < 0.01
        del w.attached[over]
        w.run(1.5)   # the tool gone: pinned again
        assert top.frozen
    finally:
        w.close()


def test_waking_a_pinned_part_frees_the_parts_lying_on_it_and_they_fall_when_it_goes():
    """The pile's bottom part woken (as when the cup seals on it): every part resting on it is
    free too, so that taking it away lets them fall instead of floating where they were."""
    w, sc = _pinned_pile(seed=3, n=4)
    try:
        parts = list(sc.parts.values())
        assert all(pt.frozen for pt in parts)
        z = {pt.id: pt.pose().position[2] for pt in parts}
        # the lowest part that has another part resting on it
        def on(top, below):
            pts = p.getClosestPoints(top.body, below.body, 0.003, physicsClientId=w.client)
            return any(c[7][2] > 0.3 for c in pts)
        carriers = [b for b in sorted(parts, key=lambda pt: z[pt.id])
                    if any(on(t, b) for t in parts if t is not b)]
        assert carriers, "this pile has no part lying on another"
        below = carriers[0]
        riders = [t for t in parts if t is not below and on(t, below)]
        sc._wake_pinned(below)
        assert not below.frozen and all(not t.frozen for t in riders)
        # take the carrier away: what lay on it comes down
        p.resetBasePositionAndOrientation(below.body, [0, 0, -5], [0, 0, 0, 1],
                                          physicsClientId=w.client)
        p.changeDynamics(below.body, -1, mass=0, physicsClientId=w.client)
        w.run(0.4)
        assert any(t.pose().position[2] < z[t.id] - 0.002 for t in riders)
    finally:
        w.close()


def test_hold_in_is_validated():
    with pytest.raises(ValidationError):
        SceneConfig.model_validate({"rest": {"wake_margin_mm": -1}})
    with pytest.raises(ValidationError):
        SceneConfig.model_validate({"rest": {"hold_in": "origin_bin", "wake_check_hz": 0}})

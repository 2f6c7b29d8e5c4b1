"""sim.vacuum (suction physics), sim.ft, sim.gripper and sim.io against their interface contracts."""
from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from cell.clock import SimClock
from drivers.errors import DeviceTimeout, InvalidCommand
from drivers.registry import CellResources, create_device
from drivers.types import JobState, Pose

DOWN = (1.0, 0.0, 0.0, 0.0)
SAFETY = {"max_tcp_speed": 1.0, "max_contact_force": 150.0}


def make_cell(world: dict | None = None, seed: int = 5, devices=("vacuum", "ft")):
    cfg = {"tick_hz": 50, "seed": seed, "world": {"physics_hz": 250, "scene": None, **(world or {})},
           "safety": SAFETY}
    clock = SimClock()
    res = CellResources(clock, cfg, seed)
    arm = create_device("arm", "sim.arm", {}, res)
    devs = {d: create_device(d, f"sim.{d}", {}, res) for d in devices}
    return clock, res, arm, res.get("sim_world"), devs


def run(clock, job, t_max=10.0):
    t0 = clock.now()
    while job.poll() is JobState.RUNNING and clock.now() - t0 < t_max:
        clock.wait_tick(0.02)
    return job


def ticks(clock, n):
    for _ in range(n):
        clock.wait_tick(0.02)


def body(world, shape, mass, pos, rpy=(0, 0, 0), **kw):
    col = p.createCollisionShape(shape, physicsClientId=world.client, **kw)
    return p.createMultiBody(mass, col, basePosition=pos,
                             baseOrientation=p.getQuaternionFromEuler(rpy), physicsClientId=world.client)


def part_z(world, b):
    return p.getBasePositionAndOrientation(b, physicsClientId=world.client)[0][2]


@pytest.fixture
def suction():
    clock, res, arm, world, devs = make_cell()
    body(world, p.GEOM_BOX, 0, [0.35, 0.05, -0.01], halfExtents=[0.2, 0.2, 0.01])  # table, top z=0
    ticks(clock, 2)
    yield clock, arm, world, devs["vacuum"], devs["ft"]
    res.close()


def press_on(clock, arm, x, y, z_above=0.10, threshold=6.0):
    run(clock, arm.move_joints(arm.inverse_kinematics(Pose((x, y, z_above), DOWN)), 2.0, 5.0))
    job = run(clock, arm.guarded_move([0, 0, -1], 0.02, z_above + 0.02, threshold))
    assert job.state is JobState.SUCCEEDED, job.error
    return job.result


def test_suction_seals_holds_and_lifts_a_flat_box(suction):
    clock, arm, world, vac, ft = suction
    box = body(world, p.GEOM_BOX, 0.05, [0.35, 0.05, 0.005], halfExtents=[0.04, 0.03, 0.005])
    p.changeDynamics(box, -1, rollingFriction=0.0005, spinningFriction=0.001,
                     physicsClientId=world.client)       # as the scene's parts have
    ticks(clock, 5)
    assert press_on(clock, arm, 0.35, 0.05).contact
    assert vac.state().vacuum_level < 1.0 and not vac.state().seal_ok
    vac.set_vacuum(True)
    levels = []
    for _ in range(30):
        clock.wait_tick(0.02)
        levels.append(vac.state().vacuum_level)
    assert levels[0] < levels[5] < levels[-1]  # rises with a time constant, not a step
    s = vac.state()
    assert s.on and s.seal_ok and s.vacuum_level > 15.0
    run(clock, arm.move_linear(Pose((0.35, 0.05, 0.15), DOWN), 0.2, 1.0))
    ticks(clock, 10)
    assert part_z(world, box) > 0.12  # came up with the cup
    assert vac.state().seal_ok
    # held: no rolling/spinning friction on its contacts; released: its own again
    def roll_spin():
        return p.getDynamicsInfo(box, -1, physicsClientId=world.client)[6:8]
    assert roll_spin() == (0.0, 0.0)
    vac.set_vacuum(False)
    ticks(clock, 25)
    assert part_z(world, box) < 0.02  # released, fell back on the table
    assert vac.state().vacuum_level < 2.0 and not vac.state().seal_ok
    assert roll_spin() == pytest.approx((0.0005, 0.001))


@pytest.mark.parametrize("case", ["tilted", "curved", "small"])
def test_suction_refuses_surfaces_that_cannot_seal(suction, case):
    clock, arm, world, vac, ft = suction
    if case == "tilted":  # 30 deg slope, well above the 15 deg tolerance
        b = body(world, p.GEOM_BOX, 0, [0.35, 0.05, 0.02], rpy=(math.radians(30), 0, 0),
                 halfExtents=[0.05, 0.05, 0.01])
    elif case == "curved":  # lying cylinder, radius 12 mm: the cup footprint spans 40 mm
        b = body(world, p.GEOM_CYLINDER, 0.05, [0.35, 0.05, 0.012], rpy=(0, math.pi / 2, 0),
                 radius=0.012, height=0.08)
    else:  # 15 x 15 mm top, smaller than the 40 mm cup
        b = body(world, p.GEOM_BOX, 0.02, [0.35, 0.05, 0.0075], halfExtents=[0.0075, 0.0075, 0.0075])
    ticks(clock, 10)
    press_on(clock, arm, 0.35, 0.05, threshold=4.0)
    vac.set_vacuum(True)
    ticks(clock, 30)
    s = vac.state()
    assert not s.seal_ok and s.vacuum_level < 5.0
    assert vac.cup.held is None
    z0 = part_z(world, b)
    run(clock, arm.move_linear(Pose((0.35, 0.05, 0.15), DOWN), 0.2, 1.0))
    assert part_z(world, b) < z0 + 0.01


def test_suction_drops_an_overloaded_part(suction):
    clock, arm, world, vac, ft = suction
    box = body(world, p.GEOM_BOX, 0.05, [0.35, 0.05, 0.005], halfExtents=[0.04, 0.03, 0.005])
    ticks(clock, 5)
    press_on(clock, arm, 0.35, 0.05)
    vac.set_vacuum(True)
    ticks(clock, 30)
    run(clock, arm.move_linear(Pose((0.35, 0.05, 0.15), DOWN), 0.2, 1.0))
    F = vac.cup.holding_force()
    assert 15.0 < F < 25.0  # 20 kPa * 1257 mm^2 * 0.8
    assert vac.cup.held == box
    # the part takes on powder/weight: 1.5 kg (14.7 N) still holds, 2.5 kg (24.5 N) does not
    p.changeDynamics(box, -1, mass=1.5, physicsClientId=world.client)
    ticks(clock, 20)
    assert vac.cup.held == box and part_z(world, box) > 0.12
    p.changeDynamics(box, -1, mass=2.5, physicsClientId=world.client)
    ticks(clock, 20)
    assert vac.cup.held is None
    ticks(clock, 30)
    assert part_z(world, box) < 0.05  # fell by physics
    assert not vac.state().seal_ok


def test_seal_loss_fault(suction):
    clock, arm, world, vac, ft = suction
    box = body(world, p.GEOM_BOX, 0.05, [0.35, 0.05, 0.005], halfExtents=[0.04, 0.03, 0.005])
    ticks(clock, 5)
    press_on(clock, arm, 0.35, 0.05)
    vac.set_vacuum(True)
    ticks(clock, 30)
    run(clock, arm.move_linear(Pose((0.35, 0.05, 0.15), DOWN), 0.2, 1.0))
    world.faults["seal_loss"] = True
    ticks(clock, 30)
    assert vac.cup.held is None and not vac.state().seal_ok
    assert part_z(world, box) < 0.05


def test_ft_tare_noise_and_payload(suction):
    clock, arm, world, vac, ft = suction
    run(clock, arm.move_joints(arm.inverse_kinematics(Pose((0.35, 0.05, 0.2), DOWN)), 2.0, 5.0))
    ticks(clock, 10)
    raw = ft.wrench()
    tool_weight = raw.force[2]  # hanging tool loads the sensor along tool +z (down)
    assert 3.0 < tool_weight < 6.0  # sensor-side tool + cup ~ 0.43 kg
    ft.tare()
    t0 = clock.now()
    ticks(clock, 50)  # 1 s at 250 Hz
    f = np.array([w.as_array() for w in ft.samples_since(t0)])
    assert len(f) == 250
    assert np.all(np.diff([w.stamp for w in ft.samples_since(t0)]) > 0)
    assert np.all(np.abs(f[:, :3].mean(axis=0)) < 0.1)
    sigma = f[:, :3].std(axis=0)
    # white noise 0.06 N through nothing but the drift: between 0.04 and 0.1 N per axis
    assert np.all((sigma > 0.04) & (sigma < 0.1))


def test_ft_reads_contact_force(suction):
    clock, arm, world, vac, ft = suction
    run(clock, arm.move_joints(arm.inverse_kinematics(Pose((0.35, 0.05, 0.05), DOWN)), 2.0, 5.0))
    ticks(clock, 5)
    ft.tare()
    run(clock, arm.guarded_move([0, 0, -1], 0.02, 0.07, 10.0))
    ticks(clock, 10)
    fz = np.mean([w.force[2] for w in ft.samples_since(clock.now() - 0.1)])
    assert fz == pytest.approx(-world.contact_force(), abs=1.0)  # pressing -> negative Fz


def test_ft_dropout_times_out(suction):
    clock, arm, world, vac, ft = suction
    ticks(clock, 2)
    ft.wrench()
    world.faults["ft_dropout"] = True
    ticks(clock, 5)
    with pytest.raises(DeviceTimeout):
        ft.wrench()


@pytest.fixture
def gripper_cell():
    clock, res, arm, world, devs = make_cell(
        world={"arm": {"model": "ur5e", "tool": {"type": "gripper"}}}, devices=("gripper", "io"))
    yield clock, arm, world, devs["gripper"], devs["io"]
    res.close()


def test_gripper_widths_speed_and_limits(gripper_cell):
    clock, arm, world, g, io = gripper_cell
    for width in (0.05, 0.02, 0.035, 0.0):
        job = run(clock, g.move_to(width, speed=0.1, force=50))
        assert job.state is JobState.SUCCEEDED, job.error
        assert g.state().width == pytest.approx(width, abs=1e-3)
        assert not g.state().object_detected
    t0 = clock.now()
    run(clock, g.move_to(0.05, speed=0.5, force=50))  # speed clamps to 150 mm/s
    assert clock.now() - t0 >= 0.05 / 0.15 - 0.02
    bad = g.move_to(0.08)
    assert bad.state is JobState.FAILED and isinstance(bad.error, InvalidCommand)


def test_gripper_detects_an_object(gripper_cell):
    clock, arm, world, g, io = gripper_cell
    run(clock, g.move_to(0.05, 0.15, 50))
    tcp = arm.state().tcp_pose.position
    half = 0.0151  # the 30.2 mm cube
    body(world, p.GEOM_BOX, 0, [tcp[0], tcp[1], tcp[2] - half - 0.0101], halfExtents=[0.1, 0.1, 0.01])
    cube = body(world, p.GEOM_BOX, 0.05, [tcp[0], tcp[1], tcp[2]], halfExtents=[half] * 3)
    ticks(clock, 5)
    job = run(clock, g.move_to(0.0, 0.05, 100))
    assert job.state is JobState.SUCCEEDED
    s = job.result
    assert s.object_detected and s.width == pytest.approx(0.0302, abs=1.5e-3)
    q = arm.state().tcp_pose
    run(clock, arm.move_linear(q.translated(dz=0.1), 0.2, 1.0))
    assert part_z(world, cube) > tcp[2] + 0.08  # friction holds it
    assert not arm.state().protective_stop  # the squeeze is not a collision


def _cube_on_pedestal(world, tcp, mass, offset=(0.0, 0.0)):
    """A 30.2 mm cube of `mass` centred at the TCP height (offset along world x, y), on a pedestal."""
    half = 0.0151
    body(world, p.GEOM_BOX, 0, [tcp[0], tcp[1], tcp[2] - half - 0.0101], halfExtents=[0.03, 0.03, 0.01])
    return body(world, p.GEOM_BOX, mass, [tcp[0] + offset[0], tcp[1] + offset[1], tcp[2]],
                halfExtents=[half] * 3)


def _in_tool(world, cube):
    pos = p.getBasePositionAndOrientation(cube, physicsClientId=world.client)[0]
    return (np.linalg.inv(world.tcp_pose()) @ np.r_[pos, 1.0])[:3]


def test_gripper_fingers_are_synchronised_and_centre_the_part(gripper_cell):
    """Rack and pinion: a cube 3 mm off the gripper centre along the closing axis is pushed to the
    centre, the fingers stay symmetric, and a fast transit does not make the held cube sway."""
    clock, arm, world, g, io = gripper_cell
    run(clock, g.move_to(0.045, 0.15, 60))
    st = arm.state().tcp_pose
    closing = world.tcp_pose()[:3, 1]          # tool y in the world
    cube = _cube_on_pedestal(world, st.position, 0.028, offset=tuple(0.003 * closing[:2]))
    ticks(clock, 5)
    job = run(clock, g.move_to(0.0, 0.05, 60))
    assert job.state is JobState.SUCCEEDED and job.result.object_detected
    q_left, q_right = (s[0] for s in p.getJointStates(world.arm_body, g.fingers,
                                                      physicsClientId=world.client))
    assert abs(q_left - q_right) < 2e-4
    assert abs(_in_tool(world, cube)[1]) < 2e-4          # centred between the pads
    assert 0.0285 < job.result.width < 0.0302            # the pads give a little, no push-through
    ys = []
    for target in (st.translated(dz=0.1), st.translated(dx=0.25, dz=0.1), st.translated(dz=0.1)):
        j = arm.move_linear(target, 1.0, 3.0)
        while j.poll() is JobState.RUNNING:
            clock.wait_tick(0.02)
            ys.append(_in_tool(world, cube))
    ys = np.array(ys)
    assert np.ptp(ys[:, 1]) < 1e-4 and np.ptp(ys[:, 0]) < 1e-4 and np.ptp(ys[:, 2]) < 1e-4
    assert g.state().object_detected and cube in world.attached
    run(clock, g.move_to(0.045, 0.15, 20))               # opening lets it go
    assert cube not in world.attached and not g.state().object_detected


def test_gripper_grip_force_is_limited_and_a_heavy_part_slips(gripper_cell):
    """The motor is force-limited: the squeeze is the commanded force; a 2 kg part held at 20 N
    (friction capacity 2 x 0.5 x 20 N, about its weight) slips out when lifted, and the gripper
    then reports no object (the fingers run on to the target)."""
    clock, arm, world, g, io = gripper_cell
    run(clock, g.move_to(0.045, 0.15, 60))
    st = arm.state().tcp_pose
    cube = _cube_on_pedestal(world, st.position, 2.0)
    ticks(clock, 5)
    job = run(clock, g.move_to(0.0, 0.05, 20))
    assert job.result.object_detected
    ticks(clock, 10)
    # stalled on the part at its current limit: the squeeze (what friction can carry) is the
    # commanded force, 2 x mu (1.0 x 0.5) x 20 N
    assert cube in world.attached and g.friction_capacity(cube) == pytest.approx(20.0)
    run(clock, arm.move_linear(st.translated(dz=0.1), 0.5, 3.0))
    ticks(clock, 25)
    assert part_z(world, cube) < st.position[2]           # it fell out
    assert g.slips >= 1 and not g.state().object_detected
    assert g.state().width < 0.005


def test_io_read_write_and_names(gripper_cell):
    clock, arm, world, g, io = gripper_cell
    assert io.read("door_closed") and not io.read("estop")
    io.write("light_green", True)
    assert io.read("light_green") and world.io_outputs["light_green"]
    with pytest.raises(InvalidCommand):
        io.write("light_gren", True)
    with pytest.raises(InvalidCommand):
        io.read("nope")
    io.simulate_input("part_present", True)
    assert not io.read("part_present")  # the input filter delays it
    clock.wait_tick(0.02)
    assert io.read("part_present")


@pytest.mark.parametrize("steep, seals", [(2, True), (10, False)])
def test_suction_steep_facets_leak_where_they_are(suction, monkeypatch, steep, seals):
    """Pressed on a flat box, with the surface normal under `steep` of the outer-ring rays turned
    60 deg off the cup axis (a faceted hull's edge or a rolled rim under the lip, the hit points
    still on the plane): two such points leak there and the rest of the lip seals, a little
    weaker; ten (two thirds of the ring, 20 % of the footprint) leave too little to seal. The
    centre ray, which starts inside the cup's own shape, counts: the flat box is fully covered."""
    clock, arm, world, vac, ft = suction
    body(world, p.GEOM_BOX, 0, [0.35, 0.05, 0.01], halfExtents=[0.05, 0.05, 0.01])
    ticks(clock, 5)
    press_on(clock, arm, 0.35, 0.05, threshold=4.0)
    cup = vac.cup
    _, q_flat, flat = cup.check_seal()
    assert flat["coverage"] == pytest.approx(1.0) and flat["aligned_coverage"] == pytest.approx(1.0)
    outer = [i for i, (x, y, _) in enumerate(cup._rays) if math.hypot(x, y) > 0.9 * cup.radius]
    tilted = (0.0, math.sin(math.radians(60)), math.cos(math.radians(60)))
    ray_batch = p.rayTestBatch

    def faceted(*a, **k):
        hits = list(ray_batch(*a, **k))
        if len(hits) != len(cup._rays) or k.get("reportHitNumber", -1) >= 0:
            return hits          # the re-casts of the centre ray
        for i in outer[:steep]:
            h = hits[i]
            hits[i] = (h[0], h[1], h[2], h[3], tilted)
        return hits
    monkeypatch.setattr(p, "rayTestBatch", faceted)
    body_id, quality, diag = cup.check_seal()
    assert diag["min_alignment_deg"] == pytest.approx(60.0, abs=1.0)
    assert diag["aligned_coverage"] < diag["coverage"] == pytest.approx(1.0)
    assert (body_id is not None) is seals, diag
    if seals:
        assert 0 < quality < q_flat


def test_suction_seals_on_a_plane_tilted_within_its_tolerance(suction):
    """A bellows lip that touches a plane 8 deg off the cup face (the test cell's tolerance is 15)
    turns onto it and seals: its far side starts 5.6 mm off on the 40 mm cup, beyond the 2.5 mm
    attach distance, which the lip meets only where the plane is nearest. (The seal test used
    the farthest hit: such a pick in the decaking cell, full coverage and 0.3 mm flat, leaked.)"""
    clock, arm, world, vac, ft = suction
    body(world, p.GEOM_BOX, 0, [0.35, 0.05, 0.02], rpy=(math.radians(8), 0, 0),
         halfExtents=[0.05, 0.05, 0.01])
    ticks(clock, 5)
    press_on(clock, arm, 0.35, 0.05, threshold=4.0)
    vac.set_vacuum(True)
    ticks(clock, 30)
    _, _, diag = vac.cup.check_seal()
    assert diag["tilt_deg"] == pytest.approx(8.0, abs=1.0) and diag["coverage"] == pytest.approx(1.0)
    assert vac.state().seal_ok, diag

"""sim.gripper: the support a held part rested on when it stuck (issue 7, the stairs' imprint).

The stuck part is put back at its pose in the hand after every physics step unless it is pressed
into something other than its support (a jam). The support used to be only the bodies with a
contact point at the step the part stuck, dropped on the first step without one: a part lifted a
fraction of a millimetre and touching the table again was no longer snapped, and pybullet's
penetration recovery of the pads walked it ~0.5 mm towards one pad (the stairs' flat face then
left the gel's 1 mm viewing depth). Now the support is the bodies beneath the part within 0.5 mm
when it sticks, kept while the part is within 1 mm of them."""
from __future__ import annotations

import numpy as np
import pybullet as p

from test_sim_devices import _in_tool, body, make_cell, run, ticks


def test_grasped_part_back_on_the_table_does_not_drift_towards_a_pad():
    clock, res, arm, world, devs = make_cell(
        world={"arm": {"model": "ur5e", "tool": {"type": "gripper"}}}, devices=("gripper",))
    try:
        g = devs["gripper"]
        run(clock, g.move_to(0.045, 0.15, 60))
        st = arm.state().tcp_pose
        tcp = st.position
        half = 0.0151  # 30.2 mm, 28 g cube on a table
        table = body(world, p.GEOM_BOX, 0, [tcp[0], tcp[1], tcp[2] - half - 0.0101],
                     halfExtents=[0.1, 0.1, 0.01])
        cube = body(world, p.GEOM_BOX, 0.028, [tcp[0], tcp[1], tcp[2]], halfExtents=[half] * 3)
        # a static block 0.2 mm beside the cube (along the pads, not between them): near, but
        # not beneath it, so not a support
        x_tool = world.tcp_pose()[:3, 0]
        side = body(world, p.GEOM_BOX, 0, (np.asarray(tcp) + (half + 0.0102) * x_tool).tolist(),
                    halfExtents=[0.01] * 3)
        ticks(clock, 5)
        job = run(clock, g.move_to(0.0, 0.05, 60))
        assert job.result.object_detected and cube in world.attached
        assert table in g.support and side not in g.support
        y0 = _in_tool(world, cube)[1]
        # lift 0.5 mm (off the table: no contact point) and set it back down on the table
        run(clock, arm.move_linear(st.translated(dz=0.0005), 0.01, 0.5))
        ticks(clock, 5)
        assert not p.getContactPoints(bodyA=cube, bodyB=table, physicsClientId=world.client)
        kept = table in g.support          # still within 1 mm of it
        run(clock, arm.move_linear(st.translated(dz=-0.0004), 0.01, 0.5))
        drift = []
        for _ in range(50):
            clock.wait_tick(0.02)
            drift.append(_in_tool(world, cube)[1] - y0)
        assert p.getContactPoints(bodyA=cube, bodyB=table, physicsClientId=world.client)
        # it stays centred between the pads (the old support set: 0.5 mm towards one pad)
        assert np.max(np.abs(drift)) < 1e-4, f"drifted {np.max(np.abs(drift)) * 1e3:.3f} mm"
        assert kept
        run(clock, arm.move_linear(st.translated(dz=0.05), 0.2, 1.0))
        assert g.support == set() and cube in world.attached   # lifted clear: no support left
        assert abs(_in_tool(world, cube)[1] - y0) < 1e-4
    finally:
        res.close()


def test_seating_undoes_a_14_degree_turn_about_the_closing_axis():
    """A squeeze has no moment about the closing axis, so the seating undoes the solver's turn
    about it since first touch: the sort-and-pack stairs was pitched 14 deg on the table (one end
    4 mm into it) and its imprint missed the pattern. White box: the cube's pose at first touch
    is set 14 deg about the closing axis from its pose when it sticks."""
    from scipy.spatial.transform import Rotation

    clock, res, arm, world, devs = make_cell(
        world={"arm": {"model": "ur5e", "tool": {"type": "gripper"}}}, devices=("gripper",))
    try:
        g = devs["gripper"]
        run(clock, g.move_to(0.045, 0.15, 60))
        tcp = arm.state().tcp_pose.position
        half = 0.0151
        body(world, p.GEOM_BOX, 0, [tcp[0], tcp[1], tcp[2] - half - 0.0101], halfExtents=[0.1, 0.1, 0.01])
        cube = body(world, p.GEOM_BOX, 0.028, [tcp[0], tcp[1], tcp[2]], halfExtents=[half] * 3)
        ticks(clock, 5)
        r_now = g._orientation_in_palm(cube)
        turn = Rotation.from_rotvec(np.radians(14.0) * np.array([0.0, 1.0, 0.0])).as_matrix()
        g.first_touch[cube] = turn @ r_now       # closing axis = palm y
        job = run(clock, g.move_to(0.0, 0.05, 60))
        assert job.result.object_detected and cube in world.attached
        err = Rotation.from_matrix(g._orientation_in_palm(cube) @ (turn @ r_now).T).magnitude()
        assert np.degrees(err) < 0.5
    finally:
        res.close()

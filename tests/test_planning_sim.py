"""Planned trajectories executed by sim.arm in the decaking scene (stations, no parts): the arm
follows them within its limits and never touches a station."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from cell.cellconfig import load_cell_config
from cell.clock import SimClock
from drivers.registry import CellResources, create_device
from drivers.types import JobState
from planning.cell_moves import decaking_moves
from planning.collision import CollisionModel
from planning.planner import Planner, PlanningConfig


@pytest.fixture(scope="module")
def setup():
    cell = load_cell_config("cells/sim.yaml", check_adapters=False)
    world = copy.deepcopy(cell.world)
    world["scene"] = {**world["scene"], "parts": {}, "powder": {"enabled": False}}
    cfg = {"tick_hz": 50, "seed": 1, "world": world, "safety": cell.safety.model_dump(),
           "stations": {k: v.model_dump() for k, v in cell.stations.items()}}
    clock = SimClock()
    res = CellResources(clock, cfg, 1)
    arm = create_device("arm", "sim.arm", {}, res)
    model = CollisionModel(world, margin=0.01)
    planner = Planner(model, PlanningConfig(time_limit_s=5.0), max_tcp_speed=cell.safety.max_tcp_speed)
    yield cell, clock, arm, res.get("sim_world"), planner
    model.close()
    res.close()


def test_sim_arm_executes_planned_moves_without_touching_stations(setup):
    cell, clock, arm, world, planner = setup
    moves = {m.name: m for m in decaking_moves(cell.stations)}
    peak_force, worst_track = 0.0, 0.0
    for name in ("brush_0", "flipper_exit_0", "reject"):
        mv = moves[name]
        q0 = np.asarray(arm.state().joint_positions)
        plan = planner.plan_move(q0, mv.goal, approach=mv.approach)
        job = arm.execute_trajectory(plan.trajectory)
        t0 = clock.now()
        while job.poll() is JobState.RUNNING and clock.now() - t0 < plan.timed.duration + 2.0:
            clock.wait_tick(0.02)
            q = np.asarray(arm.state().joint_positions)
            want = plan.trajectory.sample(clock.now() - t0)
            worst_track = max(worst_track, float(np.max(np.abs(q - want))))
            peak_force = max(peak_force, world.contact_force())
        assert job.state is JobState.SUCCEEDED, f"{name}: {job.error}"
        tcp = arm.state().tcp_pose.as_matrix()
        assert np.linalg.norm(tcp[:3, 3] - mv.goal[:3, 3]) < 0.005, name
    assert peak_force < 1.0, f"the arm touched something ({peak_force:.1f} N)"
    assert worst_track < 0.05


def _planning_context(cell, arm, clock):
    """A run context on the sim arm with `planning:` on (the decaking transits plan)."""
    import py_trees

    from cell.context import RunContext

    py_trees.blackboard.Blackboard.clear()
    config = cell.model_copy(update={"planning": {"margin_m": 0.01}})
    return RunContext({"arm": arm}, clock, stations={k: v.model_dump() for k, v in cell.stations.items()},
                      config=config, seed=1)


def _tick_until_done(node, clock, limit_s: float = 30.0):
    """Tick a behaviour on the simulated clock until it stops running (or `limit_s` passes)."""
    from py_trees.common import Status

    t0 = clock.now()
    status = Status.RUNNING
    while status == Status.RUNNING and clock.now() - t0 < limit_s:
        node.tick_once()
        status = node.status
        clock.wait_tick(0.02)
    return status


def test_decaking_transit_uses_the_planner_when_enabled(setup):
    """MovesMixin.transit_to with `planning:` in the cell config: one planned trajectory per
    transit on sim.arm (no straight joint move), ending on the target."""
    from py_trees.common import Status

    from behaviors.common import ProcessBehaviour, tool_down
    from behaviors.motion import MotionParams, MovesMixin

    cell, clock, arm, world, _ = setup

    class Transit(MovesMixin, ProcessBehaviour):
        Params = MotionParams
        devices = {"arm": object}
        ports = {}

        def process(self):
            for target in self.targets:
                yield from self.transit_to(self.device("arm"), target)
            return Status.SUCCESS

    ctx = _planning_context(cell, arm, clock)
    calls = []
    straight = arm.move_joints
    arm.move_joints = lambda *a, **k: calls.append("move_joints") or straight(*a, **k)
    node = Transit("Transit", MotionParams(), ctx)
    br = cell.stations["brush"].position
    rb = cell.stations["reject_bin"].position
    node.targets = [tool_down((br[0], br[1], br[2] + 0.10)), tool_down((rb[0], rb[1], rb[2] + 0.06))]
    try:
        status = _tick_until_done(node, clock)
    finally:
        arm.move_joints = straight
        ctx.services["planner"].close()
    assert status == Status.SUCCESS, node.failure_reason
    assert not calls
    planned = [d for k, d in ctx.events if k == "planned"]
    assert len(planned) == 2
    end = arm.state().tcp_pose.position
    assert np.allclose(end, (rb[0], rb[1], rb[2] + 0.06), atol=0.005)
    assert world.contact_force() < 1.0


def test_a_held_part_over_the_next_bins_wall_is_lifted_out_before_the_move(setup):
    """A part picked in the origin bin's corner next to the destination bin, lying diagonally:
    the planner's box for it (centred on the cup) reaches into the destination bin's wall, so
    the planner refuses the start; transit_to leaves straight up under the force guard (3 cm at
    a time) and plans from there, instead of failing the move."""
    from py_trees.common import Status

    from behaviors.common import ProcessBehaviour, tool_down
    from behaviors.motion import MotionParams, MovesMixin

    cell, clock, arm, world, _ = setup

    class Carry(MovesMixin, ProcessBehaviour):
        Params = MotionParams
        devices = {"arm": object}
        ports = {}
        held = None

        def _held_tag(self):
            return self.held

        def process(self):
            for target, held in self.targets:
                self.held = held
                yield from self.transit_to(self.device("arm"), target)
            return Status.SUCCESS

    ctx = _planning_context(cell, arm, clock)
    node = Carry("Carry", MotionParams(), ctx)
    br = cell.stations["brush"].position
    corner = tool_down((0.299, -0.229, 0.046), np.radians(45.0))   # as in a 10-part run
    node.targets = [(corner, None), (tool_down((br[0], br[1], br[2] + 0.10)), "part-1")]
    try:
        status = _tick_until_done(node, clock)
        svc = ctx.services["planner"]
        svc._set_held("part-1")
        refused = svc.model.check(np.asarray(arm.state().joint_positions))
    finally:
        ctx.services["planner"].close()
    assert status == Status.SUCCESS, node.failure_reason
    lifts = [d for k, d in ctx.events if k == "start_too_close"]
    assert lifts and "destination_bin" in lifts[0]["what"], ctx.events
    assert refused is None          # at the brush now, clear
    end = arm.state().tcp_pose.position
    assert np.allclose(end, (br[0], br[1], br[2] + 0.10), atol=0.005)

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

"""MoveTo on a fake arm (interfaces only) with the real planner service on cells/sim.yaml."""
from __future__ import annotations

import numpy as np
import py_trees
import pytest
from py_trees.common import Status

from behaviors.motion import MoveTo
from cell.cellconfig import load_cell_config
from cell.clock import SimClock
from cell.context import RunContext
from drivers.interfaces import Arm
from drivers.job import CompletedJob
from drivers.types import ArmState, Pose


class RecordingArm(Arm):
    """Executes a trajectory by jumping to its end; remembers what it was given."""

    def __init__(self, kin, q0):
        super().__init__("arm")
        self.kin, self.q = kin, np.asarray(q0, float)
        self.trajectories = []

    def state(self):
        return ArmState(Pose.from_matrix(self.kin.fk(self.q)), tuple(self.q), (0.0,) * 6, 0.0, False)

    def execute_trajectory(self, trajectory):
        assert np.max(np.abs(trajectory.positions[0] - self.q)) < 1e-6, "must start where the arm is"
        self.trajectories.append(trajectory)
        self.q = np.asarray(trajectory.positions[-1], float)
        return CompletedJob("trajectory", self.state())

    def move_joints(self, q, speed, accel): raise AssertionError("MoveTo must not move straight")
    def move_linear(self, pose, speed, accel): raise AssertionError("MoveTo must not move straight")
    def guarded_move(self, *a, **k): raise AssertionError
    def force_path(self, *a, **k): raise AssertionError
    def stop(self): pass
    def inverse_kinematics(self, pose, seed=None): return self.kin.ik(pose.as_matrix(), seed)
    def forward_kinematics(self, q): return Pose.from_matrix(self.kin.fk(q))


@pytest.fixture(scope="module")
def cell():
    return load_cell_config("cells/sim.yaml", check_adapters=False)


def _run(node, wall_s=60.0):
    import time

    end = time.monotonic() + wall_s  # planning runs on the service's thread: tick until done
    while time.monotonic() < end:
        node.tick_once()
        if node.status != Status.RUNNING:
            return node.status
        time.sleep(0.002)
    raise AssertionError("MoveTo did not finish")


def _context(cell, planning):
    py_trees.blackboard.Blackboard.clear()
    cell = cell.model_copy(update={"planning": planning})
    home = np.radians(cell.world["arm"]["home_deg"])
    from sim_drivers.robots import Kinematics, transform
    kin = Kinematics("vs060", tool=transform((0, 0, 0.0333 + 0.09 + 0.015)))
    arm = RecordingArm(kin, home)
    stations = {k: v.model_dump() for k, v in cell.stations.items()}
    return RunContext({"arm": arm}, SimClock(), stations=stations, config=cell, seed=1), arm


def test_moveto_station_plans_and_prefetches_the_next(cell):
    ctx, arm = _context(cell, {"margin_m": 0.01})
    try:
        first = MoveTo("MoveTo", MoveTo.Params(station="brush", height=0.16,
                                               next_station="reject_bin", next_height=0.06), ctx)
        assert _run(first) == Status.SUCCESS
        second = MoveTo("MoveTo", MoveTo.Params(station="reject_bin", height=0.06), ctx)
        assert _run(second) == Status.SUCCESS
    finally:
        ctx.services["planner"].close()
    planned = [d for k, d in ctx.events if k == "planned"]
    assert [d["prefetched"] for d in planned] == [False, True]
    assert len(arm.trajectories) == 2
    end = arm.state().tcp_pose.position
    rb = cell.stations["reject_bin"].position
    assert np.allclose(end, (rb[0], rb[1], rb[2] + 0.06), atol=1e-3)


def test_moveto_into_a_bin_wall_fails_with_the_reason(cell):
    ctx, arm = _context(cell, {"margin_m": 0.01})
    ob = cell.stations["origin_bin"].position
    try:
        node = MoveTo("MoveTo", MoveTo.Params(joints_deg=None), ctx)
        writer = py_trees.blackboard.Client(name="test")
        writer.register_key("pose", access=py_trees.common.Access.WRITE)
        writer.set("pose", Pose.from_xyz_rpy(ob[0] + 0.154, ob[1], 0.05, np.pi, 0, 0))
        assert _run(node) == Status.FAILURE
        faults = [d for k, d in ctx.events if k == "fault"]
        assert faults and faults[0]["error_kind"] == "goal_in_collision"
        assert "origin_bin" in faults[0]["message"]
    finally:
        if "planner" in ctx.services:
            ctx.services["planner"].close()
    assert not arm.trajectories


def test_moveto_without_planning_section_fails_clearly(cell):
    ctx, _ = _context(cell, None)
    node = MoveTo("MoveTo", MoveTo.Params(station="brush"), ctx)
    assert _run(node) == Status.FAILURE
    assert "planning" in node.failure_reason

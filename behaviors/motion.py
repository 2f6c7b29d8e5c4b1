"""MoveTo: a planned, collision-free move of the arm (planning/, docs/planning.md).

Target, one of: `station` (a station of the cell config; the tool points down over its position,
`height` above it, yaw from the station's rpy_deg), the blackboard port `pose` (a Pose), or
`joints_deg`. Plans on the run's planner service (needs a `planning:` section in the cell config)
— on a wall clock while the tree keeps ticking, on a simulated clock within the tick (so runs
repeat exactly) — then executes the jerk-limited trajectory as a job. With
`next_station`, the move after this one is planned while this one executes; a following MoveTo to
that station takes the prepared plan when the arm stands where it was planned from.

Planning failures are typed (planning/errors.py: start/goal in collision, no path, IK) and end the
node with FAILURE and the reason, for the tree's recovery.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
from py_trees.common import Status

from cell.behavior import BehaviorParams, Port, behavior, param
from drivers.interfaces import Arm
from drivers.types import Pose

from .common import Failed, ProcessBehaviour, station_pose, tool_down


class MoveToParams(BehaviorParams):
    station: str = param("", doc="target station name (empty: use the pose port or joints_deg)")
    height: float = param(0.0, unit="m", ge=-0.5, le=1.0, doc="above the station's position")
    joints_deg: Optional[list[float]] = param(None, doc="target joint values (deg), 6 of them")
    approach: float = param(0.0, unit="m", ge=0, le=0.3, doc="straight descent onto the target")
    retreat: float = param(0.0, unit="m", ge=0, le=0.3, doc="straight lift before the move")
    next_station: str = param("", doc="plan the move to this station while this one runs")
    next_height: float = param(0.0, unit="m", ge=-0.5, le=1.0, doc="height for next_station")


def _station_target(context, name: str, height: float) -> np.ndarray:
    st = station_pose(context, name)
    yaw = st.rpy()[2]
    x, y, z = st.position
    return tool_down((x, y, z + height), yaw).as_matrix()


@behavior("MoveTo")
class MoveTo(ProcessBehaviour):
    """Plan (RRT-Connect, collision-free, ruckig-timed) and execute a move to a station, a
    blackboard pose or joint values; optionally plan the next move while this one executes."""

    Params = MoveToParams
    ports = {"pose": Port.input(Pose, "target TCP pose (when no station/joints)", required=False),
             "held": Port.input(str, "tag of the part in the cup (carried in the plan)",
                                required=False)}
    devices = {"arm": Arm}

    def _goal(self) -> tuple[np.ndarray, bool, str]:
        p = self.params
        if p.joints_deg is not None:
            if len(p.joints_deg) != 6:
                raise Failed(f"joints_deg needs 6 values, got {len(p.joints_deg)}")
            return np.radians(p.joints_deg), False, "joints"
        if p.station:
            return _station_target(self.context, p.station, p.height), True, p.station
        pose = self.read("pose")
        if pose is None:
            raise Failed("MoveTo needs a station, joints_deg or a pose on the blackboard")
        return pose.as_matrix(), True, "pose"

    def process(self):
        from planning.service import planner_service

        p = self.params
        svc = planner_service(self.context)
        if svc is None:
            raise Failed("MoveTo needs motion planning: add `planning: {}` to the cell config")
        arm = self.device("arm")
        goal, is_pose, label = self._goal()
        held = self.read("held")
        q_now = arm.state().joint_positions
        fut = svc.take(label, q_now) if label not in ("pose", "joints") else None
        prefetched = fut is not None
        if fut is None:
            fut = svc.submit(q_now, goal, held=held, approach=p.approach, retreat=p.retreat,
                             goal_is_pose=is_pose)
        started = self.now
        # on a simulated clock the plan is awaited inside this tick: how long planning takes in
        # wall time must not change the run (a seeded run repeats exactly; the plan time is in the
        # `planned` event). On a wall clock the tree keeps ticking while the worker plans.
        while not self.context.clock.simulated and not fut.done():
            yield
        move = fut.result()  # a PlanningError (DriverError) ends the node with its reason
        self.emit("planned", target=label, method=move.method, plan_ms=round(move.plan_time_s * 1e3, 1),
                  checks=move.checks, duration_s=round(move.timed.duration, 3),
                  prefetched=prefetched, waited_s=round(self.now - started, 3))
        job = arm.execute_trajectory(move.trajectory)
        if p.next_station:
            svc.prefetch(p.next_station, move.timed.positions[-1],
                         _station_target(self.context, p.next_station, p.next_height), held=held)
        yield from self.wait(job)
        return Status.SUCCESS

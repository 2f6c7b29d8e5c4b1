"""Arm moves shared by the behaviours: MotionParams and MovesMixin (station to station transits,
planned when the cell config has `planning:`, guarded lifts, a seal watch), and the MoveTo node.

MoveTo: a planned, collision-free move of the arm (planning/, docs/planning.md).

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

from typing import Any, Optional

import numpy as np
from py_trees.common import Status

from cell.behavior import BehaviorParams, Port, behavior, param
from drivers.interfaces import Arm, Vacuum
from drivers.types import Pose
from planning.errors import StartInCollision

from .common import Failed, ProcessBehaviour, station_pose, tool_down


START_LIFTS = 3   # guarded lifts out of a start the planner refuses (3 cm each) before a move fails


class MotionParams(BehaviorParams):
    transit_z: float = param(0.35, unit="m", ge=0.05, le=1.5,
                             doc="height (world z) at which the tool crosses between stations")
    transit_speed: float = param(1.0, unit="m/s", gt=0, le=2.0, doc="linear TCP speed in transit")
    transit_accel: float = param(2.5, unit="m/s^2", gt=0, le=10.0, doc="linear TCP acceleration")
    joint_speed: float = param(2.0, unit="rad/s", gt=0, le=6.0, doc="joint speed of transit moves")
    joint_accel: float = param(6.0, unit="rad/s^2", gt=0, le=30.0, doc="joint acceleration")
    near_speed: float = param(0.25, unit="m/s", gt=0, le=1.0,
                              doc="linear speed for the last approach near a station")


class MovesMixin:
    """Transit between stations: up to transit height, joint move over the target, down linear.
    (The planning package replaces the middle segment with a collision-free planned path.)"""

    params: Any

    def transit_to(self, arm: Arm, target: Pose, approach: float = 0.0, watch=None):
        st = arm.state()
        goal = target.translated(0, 0, approach) if approach else target
        if st.tcp_pose.distance_to(goal) < 1e-3 and st.tcp_pose.angle_to(goal) < 0.01:
            return  # already there (e.g. Park again on a retry): a zero-length move is no move
        self._near = 2
        svc = self._planner()
        if svc is not None:
            # a start in open space (e.g. waiting beside the flipper tray) goes straight into the
            # planned move; one just above something starts it with a straight retreat line; one
            # within the planner's clearance margin (on the bristles, a part on the bin floor)
            # first leaves with a guarded lift
            self._near = svc.near_support(st.joint_positions, held=self._held_tag()).result()
        if self._near == 2 and st.tcp_pose.position[2] < self.params.transit_z - 0.005:
            # straight up off whatever the tool is near (a bin floor, the bristles) before a
            # transit: the planner refuses a start inside its clearance margin
            up = min(0.03, self.params.transit_z - st.tcp_pose.position[2])
            yield from self.wait(arm.guarded_move((0.0, 0.0, 1.0), self.params.near_speed, up,
                                                  getattr(self.params, "collision_force", 60.0)),
                                 watch=watch)
        planned = yield from self._planned_transit(arm, target, approach, watch=watch)
        if planned:
            return
        p = self.params
        state = arm.state()
        x, y, z = state.tcp_pose.position
        if z < p.transit_z - 0.005:
            up = Pose((x, y, p.transit_z), state.tcp_pose.quaternion)
            yield from self.wait(arm.move_linear(up, p.transit_speed, p.transit_accel), watch=watch)
        tx, ty, tz = target.position
        over = Pose((tx, ty, max(p.transit_z, tz + approach)), target.quaternion)
        q = arm.inverse_kinematics(over, seed=arm.state().joint_positions)
        if q is None:
            raise Failed(f"no IK solution above the target at {np.round(target.position, 3).tolist()}")
        yield from self.wait(arm.move_joints(q, p.joint_speed, p.joint_accel), watch=watch)
        if over.position[2] - tz > 1e-3:
            yield from self.wait(arm.move_linear(target.translated(0, 0, approach) if approach else target,
                                                 p.transit_speed, p.transit_accel), watch=watch)

    def guarded_lift(self, arm: Arm, direction: np.ndarray, watch=None):
        """Leave a contact along `direction` as a force-guarded move (thesis 3.4.2, step 4: lift
        while watching the F/T sensor; a sudden large force is a collision and stops the arm)."""
        p = self.params
        limit = getattr(p, "collision_force", 60.0)
        res = yield from self.wait(arm.guarded_move(tuple(np.asarray(direction, float)), p.near_speed,
                                                    getattr(p, "approach_height", 0.05), limit), watch=watch)
        if res is not None and res.contact:
            arm.stop()
            raise Failed(f"collision while leaving the contact ({res.wrench.force_norm():.0f} N)")

    def seal_watch(self, vac: Vacuum, arm: Arm, tag: Any, where: str):
        """A watch for wait(): a part that falls off the cup in transit is reported, not carried on."""
        def watch():
            if not vac.state().seal_ok:
                arm.stop()
                vac.set_vacuum(False)
                self.write("held", None)
                at = np.round(arm.state().tcp_pose.position, 3).tolist()
                self.emit("part_state", part=tag, state="lost", place=f"below {at}")
                raise Failed(f"part lost from the cup {where}", part=tag)
        return watch

    def _planned_transit(self, arm: Arm, target: Pose, approach: float, watch=None):
        """With `planning:` in the cell config: one collision-free planned move (short straight
        lift, RRT-Connect path, straight descent) on the shared planner service; the held part
        (vacuum seal on) is carried in the plan. Returns False when planning is off."""
        svc = self._planner()
        if svc is None:
            return False
        state = arm.state()
        z = state.tcp_pose.position[2]
        final = target.translated(0, 0, approach) if approach else target
        lift = svc.config.transit_z or self.params.transit_z
        retreat = float(min(0.06, max(0.0, lift - z))) if z < lift - 0.005 else 0.0
        if getattr(self, "_near", 2) == 0:
            retreat = 0.0
        descent = float(min(0.06, max(0.0, lift - final.position[2])))
        held = self._held_tag()
        for attempt in range(START_LIFTS + 1):
            fut = svc.submit(state.joint_positions, final.as_matrix(), held=held, approach=descent,
                             retreat=retreat, goal_is_pose=True)
            # on a simulated clock, wait for the plan without letting simulated time run on: how
            # long planning takes in wall time must not change the run (a seed repeats exactly);
            # the plan time is journaled with the move. On hardware the tree keeps ticking meanwhile.
            while not self.context.clock.simulated and not fut.done():
                yield
            try:
                move = fut.result()  # typed PlanningError -> FAILURE with the reason
                break
            except StartInCollision as e:
                # within the margin (a held part still in the flipper's mouth after a failed
                # release, high above the transit height, so no retreat line), or the held part's
                # box inside a neighbouring bin's wall (the model centres a 250 mm box on the cup;
                # a part lifted beside the origin bin's wall next to the destination bin, 30 mm
                # away): leave straight up under the force guard (what really touches stops it)
                # and plan from there, up to START_LIFTS times
                if attempt == START_LIFTS or held is None or (e.distance <= 0 and "held part" not in e.what):
                    raise
                self.emit("start_too_close", what=e.what, clearance_mm=round(e.distance * 1000, 1))
                yield from self.guarded_lift(arm, np.array([0.0, 0.0, 1.0]), watch=watch)
                state = arm.state()
        self.emit("planned", target=np.round(final.position, 3).tolist(), method=move.method,
                  plan_ms=round(move.plan_time_s * 1e3, 1), duration_s=round(move.timed.duration, 3))
        yield from self.wait(arm.execute_trajectory(move.trajectory), watch=watch)
        return True

    def _planner(self):
        from planning.service import planner_service
        return planner_service(self.context)

    def _held_tag(self) -> str | None:
        """Tag of the part in the cup (carried in the plan), None when the cup holds nothing."""
        if "vacuum" not in self.devices or not self.device("vacuum").state().seal_ok:
            return None
        try:
            return self.read("held") or "part"
        except Exception:  # noqa: BLE001 -- a node without a readable `held` port
            return "part"

    def lift_to_transit(self, arm: Arm, watch=None):
        p = self.params
        st = arm.state()
        x, y, z = st.tcp_pose.position
        if z < p.transit_z:
            yield from self.wait(arm.move_linear(Pose((x, y, p.transit_z), st.tcp_pose.quaternion),
                                                 p.transit_speed, p.transit_accel), watch=watch)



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
        if move.timed.duration < 1e-3:
            return Status.SUCCESS  # already there (a retry of the same move): nothing to execute
        job = arm.execute_trajectory(move.trajectory)
        if p.next_station:
            svc.prefetch(p.next_station, move.timed.positions[-1],
                         _station_target(self.context, p.next_station, p.next_height), held=held)
        yield from self.wait(job)
        return Status.SUCCESS

"""Typed planning errors. Each says what blocked the move and what a person can do about it.

They subclass drivers.errors.DriverError so behaviours and the tree's recovery treat them like any
other typed device error (FAILURE with the reason journaled).
"""
from __future__ import annotations

from drivers.errors import DriverError


class PlanningError(DriverError):
    """Base of all planning failures."""

    kind = "planning"

    def __init__(self, message: str, device: str | None = "planner", code: str | int | None = None):
        super().__init__(message, device=device, code=code)


class StartInCollision(PlanningError):
    """The arm's current configuration is already in (or within the margin of) a collision."""

    kind = "start_in_collision"

    def __init__(self, what: str, distance: float, margin: float):
        super().__init__(
            f"start configuration in collision: {what} ({distance * 1000:+.1f} mm, clearance "
            f"margin {margin * 1000:.0f} mm); jog the arm clear of it (or lower planning.margin_m) "
            f"before planning")
        self.what, self.distance = what, distance


class GoalInCollision(PlanningError):
    """The goal configuration (or a point of the approach line) collides with a body."""

    kind = "goal_in_collision"

    def __init__(self, what: str, distance: float, margin: float, where: str = "goal"):
        super().__init__(
            f"{where} in collision: {what} ({distance * 1000:+.1f} mm, clearance margin "
            f"{margin * 1000:.0f} mm); move the target away from that body or check the station "
            f"pose in the cell config")
        self.what, self.distance = what, distance


class NoPathFound(PlanningError):
    """RRT-Connect found no collision-free path within the time limit."""

    kind = "no_path"

    def __init__(self, time_limit: float, detail: str = ""):
        super().__init__(
            f"no collision-free path within {time_limit * 1000:.0f} ms{': ' + detail if detail else ''}; "
            f"the goal may be enclosed by obstacles, or raise planning.time_limit_s")
        self.time_limit = time_limit


class IKFailed(PlanningError):
    """No joint solution for a pose (unreachable, or outside the joint limits)."""

    kind = "ik_failed"

    def __init__(self, what: str):
        super().__init__(f"no inverse-kinematics solution for {what}; the pose is out of the arm's "
                         f"reach or needs a joint beyond its limits: move the station/target closer")


class LimitViolation(PlanningError):
    """A timed trajectory could not be made to respect a joint limit (internal check failed)."""

    kind = "limit_violation"

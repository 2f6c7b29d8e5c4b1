"""The planner as a shared run service: one collision model + planner per run, one worker thread.

Behaviours get it with `planner_service(context)` (None when the cell config has no `planning:`
section or `planning: {enabled: false}`, so callers keep their straight moves). All planning runs
on the service's single worker thread (the pybullet client is not thread-safe), so a behaviour can
submit a plan, keep ticking, and plan the next move while the current one executes (`prefetch`).
"""
from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np
from pydantic import ValidationError

from drivers.errors import InvalidCommand

from .cell_moves import INSOLE_HALF
from .collision import CollisionModel
from .planner import PlannedMove, Planner, PlanningConfig


class PlannerService:
    def __init__(self, cell_config: Any, planning: PlanningConfig):
        world = getattr(cell_config, "world", None) or {}
        self.config = planning
        self.model = CollisionModel(world, margin=planning.margin_m)
        scale = float(((world.get("limits") or {}).get("joint_accel_scale", 1.0))
                      if isinstance(world, dict) else 1.0)
        safety = getattr(cell_config, "safety", None)
        lo, hi = getattr(safety, "workspace_min", None), getattr(safety, "workspace_max", None)
        if lo is not None and hi is not None:
            # a little inside the limit: the executed trajectory is sampled between checks
            self.model.workspace = (np.asarray(lo, float) + 0.005, np.asarray(hi, float) - 0.005)
        self.planner = Planner(self.model, planning, accel_scale=scale,
                               max_tcp_speed=getattr(safety, "max_tcp_speed", None))
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
        self._prefetched: dict[str, tuple[np.ndarray, Future]] = {}
        self.holding: str | None = None

    def _set_held(self, held: str | None, half_extents=INSOLE_HALF) -> None:
        if held == self.holding:
            return
        if held:
            self.model.attach_box(held, half_extents)
        else:
            self.model.detach()
        self.holding = held

    def submit(self, q_start, goal: np.ndarray, *, held: str | None = None, approach: float = 0.0,
               retreat: float = 0.0, goal_is_pose: bool | None = None) -> "Future[PlannedMove]":
        q0 = np.asarray(q_start, float).copy()
        g = np.asarray(goal, float).copy()

        def run() -> PlannedMove:
            self._set_held(held)
            return self.planner.plan_move(q0, g, approach=approach, retreat=retreat,
                                          goal_is_pose=goal_is_pose)
        return self._pool.submit(run)

    def near_support(self, q, *, held: str | None = None, probe: float = 0.03) -> "Future[int]":
        """How close the arm at `q` is to what lies below it: 2 = within the clearance margin (the
        planner refuses such a start: first a guarded lift), 1 = clear but less than `probe` m above
        something (the plan starts with a straight retreat line), 0 = open space (straight into the
        free move)."""
        q0 = np.asarray(q, float).copy()

        def run() -> int:
            self._set_held(held)
            if self.model.check(q0) is not None:
                return 2
            T = self.planner.kin.fk(q0)
            T[2, 3] -= probe
            q1 = self.planner.kin.ik(T, seed=q0, restarts=0)
            return 1 if q1 is None or self.model.check(q1) is not None else 0
        return self._pool.submit(run)

    def line_clear(self, q_seed, T_from: np.ndarray, T_to: np.ndarray, *, held: str | None = None,
                   T_deep: np.ndarray | None = None, what: str = "descent") -> "Future[str | None]":
        """Whether a straight TCP line from T_from to T_to (the arm at T_from by IK near `q_seed`)
        keeps the planner's line margin to the stations, and (with `T_deep`) whether the arm is
        still clear, its cup aside, at T_deep further along (where the cup's lip stays on the
        surface and the bellows compresses: the links above it go on down). None when clear,
        else the reason. A guarded descent is not planned, but the tool's upper links can meet a
        bin wall on it."""
        q0 = np.asarray(q_seed, float).copy()
        a, b = np.asarray(T_from, float).copy(), np.asarray(T_to, float).copy()
        deep = None if T_deep is None else np.asarray(T_deep, float).copy()

        def run() -> str | None:
            from .errors import PlanningError
            self._set_held(held)
            model = self.model
            try:
                q = self.planner.ik(a, q0, what=f"the {what} start")
                line = self.planner.cartesian_line(q, b, what=what)
                if deep is None:
                    return None
                qd = self.planner.kin.ik(deep, seed=line[-1], restarts=0)
                if qd is None:
                    return f"the {what}: no joint solution at the bottom of the bellows stroke"
                saved = model.allowed
                model.allowed = saved | {frozenset(("cup", o)) for o in set(model.obstacles.values())}
                try:
                    with model.reduced_margin(min(self.planner.cfg.line_margin_m, model.margin)):
                        hit = model.check(qd)
                finally:
                    model.allowed = saved
                if hit is not None:
                    return (f"the {what}: {hit} ({hit.distance * 1000:+.1f} mm) with the bellows "
                            f"compressed at {np.round(deep[:3, 3], 3).tolist()}")
            except PlanningError as e:
                return str(e)
            return None
        return self._pool.submit(run)

    def prefetch(self, key: str, q_start, goal: np.ndarray, **kw: Any) -> None:
        """Plan a later move now (from where the current one will end)."""
        self._prefetched[key] = (np.asarray(q_start, float).copy(), self.submit(q_start, goal, **kw))

    def take(self, key: str, q_now) -> "Future[PlannedMove] | None":
        """A prefetched plan for `key` if it starts where the arm now is (else None)."""
        item = self._prefetched.pop(key, None)
        if item is None:
            return None
        q0, fut = item
        if float(np.max(np.abs(q0 - np.asarray(q_now, float)))) > 0.01:
            fut.cancel()
            return None
        return fut

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        self.model.close()


def planning_config(context: Any) -> PlanningConfig | None:
    raw = getattr(getattr(context, "config", None), "planning", None)
    if raw is None:
        return None
    try:
        cfg = PlanningConfig.model_validate(raw)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise InvalidCommand(f"cell config planning.{where}: {first['msg']}", device="planner") from None
    return cfg if cfg.enabled else None


def planner_service(context: Any) -> PlannerService | None:
    """The run's planner service, or None when planning is off in the cell config."""
    cfg = planning_config(context)
    if cfg is None:
        return None
    return context.service("planner", lambda: PlannerService(context.config, cfg))

"""Collision-free joint-space planning on OMPL (RRT-Connect, the thesis's BiRRT) + Cartesian lines.

    planner = Planner(CollisionModel.from_cell_config(cfg), PlanningConfig())
    move = planner.plan_move(q_now, goal_pose, approach=0.06)   # PlannedMove: path + timed trajectory
    arm.execute_trajectory(move.trajectory)

A move is: [retreat line] -> free-space path -> [approach line]. The free-space part first tries
the straight joint segment (checked densely); only when that collides does RRT-Connect run, and
its path is shortcut (OMPL's PathSimplifier) and re-checked at the fine resolution. Approach and
retreat lines are straight in Cartesian space: IK every `cartesian_step_m` seeded with the previous
solution, joint continuity required, every point and every joint segment between them checked.
Failures raise the typed errors of planning/errors.py.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from drivers.types import JointTrajectory

from .collision import CollisionModel
from .config import PlanningConfig
from .errors import GoalInCollision, IKFailed, LimitViolation, NoPathFound, StartInCollision
from .timing import TimedPath, time_parametrize

WRIST_MARGIN_RAD = math.radians(60.0)   # a multi-turn wrist joint nearer its limit than this is unwound


@dataclass
class PlannedMove:
    path: np.ndarray                    # (N, 6) collision-checked vertices
    timed: TimedPath
    method: str                         # "direct" or "rrt_connect" (+ "+lines")
    plan_time_s: float                  # wall clock
    checks: int
    cpu_time_s: float = 0.0             # CPU time of the planning thread (load-independent)
    segments: dict = field(default_factory=dict)

    @property
    def trajectory(self) -> JointTrajectory:
        return self.timed.trajectory()


def batch_chain(kin, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint positions (N, dof, 3), joint axes (N, dof, 3) and TCP positions (N, 3) in the world
    for N configurations, vectorised over N; the same chain as `Kinematics._chain`."""
    Q = np.asarray(Q, float)
    n, dof = Q.shape
    R = np.broadcast_to(kin._R0, (n, 3, 3)).copy()
    t = np.broadcast_to(kin._t0, (n, 3)).copy()
    P = np.empty((n, dof, 3))
    Z = np.empty((n, dof, 3))
    for i, (Ro, to, axis) in enumerate(zip(kin._oR, kin._ot, kin._axes)):
        t = t + R @ to
        R = R @ Ro
        P[:, i] = t
        Z[:, i] = R @ axis
        c, s = np.cos(Q[:, i]), np.sin(Q[:, i])
        x, y, z = axis
        C = 1.0 - c
        rot = np.empty((n, 3, 3))  # Rodrigues, batched
        rot[:, 0, 0], rot[:, 0, 1], rot[:, 0, 2] = c + x * x * C, x * y * C - z * s, x * z * C + y * s
        rot[:, 1, 0], rot[:, 1, 1], rot[:, 1, 2] = y * x * C + z * s, c + y * y * C, y * z * C - x * s
        rot[:, 2, 0], rot[:, 2, 1], rot[:, 2, 2] = z * x * C - y * s, z * y * C + x * s, c + z * z * C
        R = R @ rot
    tcp = t + R @ kin._et
    return P, Z, tcp


class Planner:
    """RRT-Connect + shortcutting in joint space over a CollisionModel."""

    def __init__(self, model: CollisionModel, config: PlanningConfig | dict | None = None,
                 accel_scale: float = 1.0, max_tcp_speed: float | None = None):
        self.model = model
        self.cfg = config if isinstance(config, PlanningConfig) else PlanningConfig.model_validate(config or {})
        spec = model.spec
        self.kin = model.kinematics
        self.lower, self.upper = spec.lower, spec.upper
        self.vmax = spec.max_velocity * self.cfg.velocity_scale
        self.amax = spec.max_acceleration * self.cfg.acceleration_scale * accel_scale
        self.jmax = self.amax * self.cfg.jerk_per_accel
        self.max_tcp_speed = self.cfg.max_tcp_speed or (0.9 * max_tcp_speed if max_tcp_speed else None)
        self._rng = np.random.default_rng(self.cfg.seed)
        self._experience: list[np.ndarray] = []  # earlier RRT paths (both directions), newest first
        self._setup_ompl()

    # --- OMPL -----------------------------------------------------------------------------------
    def _setup_ompl(self) -> None:
        from ompl import base as ob
        from ompl import util as ou

        ou.setLogLevel(ou.LOG_WARN)
        try:  # reproducible plans: OMPL's sampler seed (only settable before its first use)
            ou.RNG.setSeed(int(self.cfg.seed))
        except Exception:  # noqa: BLE001 -- already seeded in this process
            pass
        self._ob = ob
        dof = len(self.lower)
        space = ob.RealVectorStateSpace(dof)
        bounds = ob.RealVectorBounds(dof)
        for i in range(dof):
            bounds.setLow(i, float(self.lower[i]))
            bounds.setHigh(i, float(self.upper[i]))
        space.setBounds(bounds)
        self.space = space
        self.dof = dof

    def _space(self, q0: np.ndarray, q1: np.ndarray, window: float | None):
        ob = self._ob
        space = ob.RealVectorStateSpace(self.dof)
        bounds = ob.RealVectorBounds(self.dof)
        for i in range(self.dof):
            lo, hi = float(self.lower[i]), float(self.upper[i])
            if window is not None:  # most cell moves need no wrist excursion beyond the window
                lo = max(lo, min(q0[i], q1[i]) - window)
                hi = min(hi, max(q0[i], q1[i]) + window)
            bounds.setLow(i, lo)
            bounds.setHigh(i, hi)
        space.setBounds(bounds)
        return space

    def _rrt(self, q0: np.ndarray, q1: np.ndarray, time_limit: float,
             window: float | None = None, coarse: float = 1.0) -> np.ndarray:
        from ompl import geometric as og

        self.space = self._space(q0, q1, window)
        ss = og.SimpleSetup(self.space)
        ss.setStateValidityChecker(lambda s: self.model.is_valid([s[i] for i in range(self.dof)]))
        si = ss.getSpaceInformation()
        # OMPL's resolution is a fraction of the space's extent and it steps by the Euclidean
        # joint distance, never less than our max-joint step: with coarse=1 at least as dense.
        # The search runs coarser (fewer checks); the result is re-checked and repaired below
        si.setStateValidityCheckingResolution(
            coarse * self.cfg.resolution_rad / self.space.getMaximumExtent())
        start, goal = self.space.allocState(), self.space.allocState()
        for i in range(self.dof):
            start[i], goal[i] = float(q0[i]), float(q1[i])
        ss.setStartAndGoalStates(start, goal)
        planner = og.RRTConnect(si)
        planner.setRange(self.cfg.rrt_range_rad)
        ss.setPlanner(planner)
        status = ss.solve(time_limit)
        if not ss.haveExactSolutionPath() or "Exact" not in str(status):
            raise NoPathFound(time_limit, f"RRT-Connect: {status}")
        path = ss.getSolutionPath()
        if self.cfg.simplify_time_s > 0:
            # OMPL's simplifier, run to completion rather than for a time budget: with the seeded
            # OMPL RNG the result then does not depend on how fast this machine is (a seeded cell
            # run repeats exactly)
            ss.getPathSimplifier().simplifyMax(path)
        return np.array([[path.getState(k)[i] for i in range(self.dof)]
                         for k in range(path.getStateCount())])

    # --- checks -----------------------------------------------------------------------------------
    def _check_ends(self, q0: np.ndarray, q1: np.ndarray) -> None:
        hit = self.model.check(q0)
        if hit is not None:
            raise StartInCollision(str(hit), hit.distance, self.model.margin)
        hit = self.model.check(q1)
        if hit is not None:
            raise GoalInCollision(str(hit), hit.distance, self.model.margin)

    def path_clear(self, path: np.ndarray, resolution: float | None = None) -> bool:
        r = resolution or self.cfg.resolution_rad
        return all(self.model.segment_clear(path[i], path[i + 1], r)[0] for i in range(len(path) - 1))

    def _shortcut(self, path: np.ndarray, tries: int = 15) -> np.ndarray:
        """Random shortcuts after OMPL's own simplification: fewer vertices = fewer direction
        changes to time."""
        P = [np.asarray(q) for q in path]
        for _ in range(tries):
            if len(P) <= 2:
                break
            i, j = sorted(self._rng.choice(len(P), 2, replace=False))
            if j - i < 2:
                continue
            if self.model.segment_clear(P[i], P[j], self.cfg.resolution_rad)[0]:
                P = P[:i + 1] + P[j:]
        return np.array(P)

    # --- free-space joint path ------------------------------------------------------------------
    def joint_path(self, q0: Sequence[float], q1: Sequence[float],
                   time_limit: float | None = None) -> tuple[np.ndarray, str]:
        a, b = np.asarray(q0, float), np.asarray(q1, float)
        for q, what in ((a, "start"), (b, "goal")):
            if np.any(q < self.lower - 1e-9) or np.any(q > self.upper + 1e-9):
                j = int(np.argmax(np.maximum(self.lower - q, q - self.upper)))
                raise IKFailed(f"the {what} configuration (joint {j + 1} at "
                               f"{math.degrees(q[j]):.1f} deg is outside its limits)")
        self._check_ends(a, b)
        if self.model.segment_clear(a, b, self.cfg.resolution_rad)[0]:
            return np.array([a, b]), "direct"
        via = self._lift_over(a, b)
        if via is not None:
            return via, "lift_over"
        reused = self._reuse(a, b)
        if reused is not None:
            return reused, "reused"
        limit = time_limit or self.cfg.time_limit_s
        deadline = time.perf_counter() + limit
        for attempt in range(3):  # a path that fails the fine re-check is planned again
            left = deadline - time.perf_counter()
            if left <= 0:
                break
            try:  # first within the window around the start-goal span, then the whole space
                window = self.cfg.search_window_rad if attempt == 0 else None
                path = self._rrt(a, b, left / 2 if attempt == 0 else left, window,
                                 coarse=self.cfg.search_coarseness)
            except NoPathFound:
                if attempt > 0:
                    raise
                continue
            path[0], path[-1] = a, b
            path = self._repair(path, deadline)
            if path is not None:
                path = self._shortcut(path)
                self._remember(path)
                return path, "rrt_connect"
        raise NoPathFound(limit, "paths found failed the fine-resolution re-check")

    def _remember(self, path: np.ndarray) -> None:
        if self.cfg.reuse_paths:
            self._experience[:0] = [path.copy(), path[::-1].copy()]
            del self._experience[32:]

    def _reuse(self, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
        """A cell repeats its station moves: an earlier RRT path whose ends are within
        `reuse_tolerance_rad` of this start and goal, with its ends replaced by them, is used if
        it passes the full check now (held part, margin and all)."""
        if not self.cfg.reuse_paths:
            return None
        tol = self.cfg.reuse_tolerance_rad
        for old in self._experience:
            if np.max(np.abs(old[0] - a)) <= tol and np.max(np.abs(old[-1] - b)) <= tol:
                path = np.array([a, *old[1:-1], b])
                if self.path_clear(path):
                    return path
        return None

    def _repair(self, path: np.ndarray, deadline: float) -> np.ndarray | None:
        """Fine re-check of a coarse-searched path; a segment that fails it is planned again
        on its own at the fine resolution and spliced in. None if that fails too."""
        out = [path[0]]
        for q0, q1 in zip(path[:-1], path[1:]):
            if self.model.segment_clear(q0, q1, self.cfg.resolution_rad)[0]:
                out.append(q1)
                continue
            left = deadline - time.perf_counter()
            if left <= 0:
                return None
            try:
                piece = self._rrt(q0, q1, left, None, coarse=1.0)
            except NoPathFound:
                return None
            piece[0], piece[-1] = q0, q1
            if not self.path_clear(piece):
                return None
            out.extend(piece[1:])
        return np.array(out)

    def _lift_over(self, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
        """The integrator's usual transit as candidates before any search: lift to a safe height,
        cross, descend (start -> above start -> above goal -> goal), then the same through the
        home configuration (the cell's central safe pose), for each of `via_heights_m`; each a
        straight joint segment, all checked. Much cheaper than a search when one is clear; None
        when every candidate collides."""
        home = np.asarray(self.model.home, float)
        Ta, Tb = self.kin.fk(a), self.kin.fk(b)
        for h in self.cfg.via_heights_m:
            ups = []
            for q, T0 in ((a, Ta), (b, Tb)):
                if T0[2, 3] >= h - 1e-3:
                    ups.append([])
                    continue
                T = T0.copy()
                T[2, 3] = h
                qu = self.kin.ik(T, seed=q, restarts=0)
                ups.append([] if qu is None or float(np.max(np.abs(qu - q))) > 1.0 else [qu])
            for middle in ([], [home]):
                path = np.array([a, *ups[0], *middle, *ups[1], b])
                if self.path_clear(path):
                    return path
        return None

    # --- Cartesian lines --------------------------------------------------------------------------
    def cartesian_line(self, q0: Sequence[float], T1: np.ndarray, what: str = "approach"
                       ) -> np.ndarray:
        """Joint path of a straight TCP line from FK(q0) to T1 (orientation interpolated)."""
        from scipy.spatial.transform import Rotation, Slerp

        q = np.asarray(q0, float)
        T0 = self.kin.fk(q)
        dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        n = max(1, int(math.ceil(dist / self.cfg.cartesian_step_m)))
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
        out = [q]
        for k in range(1, n + 1):
            s = k / n
            T = np.eye(4)
            T[:3, :3] = slerp([s]).as_matrix()[0]
            T[:3, 3] = T0[:3, 3] + s * (T1[:3, 3] - T0[:3, 3])
            qk = self.kin.ik(T, seed=out[-1], restarts=0)
            where = np.round(T[:3, 3], 3).tolist()
            if qk is None or float(np.max(np.abs(qk - out[-1]))) > 0.2:
                raise IKFailed(f"the {what} line at {where} (no continuous joint solution)")
            with self.model.reduced_margin(min(self.cfg.line_margin_m, self.model.margin)):
                clear, hit, _ = self.model.segment_clear(out[-1], qk, self.cfg.resolution_rad)
            if not clear:
                raise GoalInCollision(str(hit), hit.distance, self.model.margin,
                                      where=f"{what} line at {where}")
            out.append(qk)
        return np.array(out)

    def thin_line(self, line: np.ndarray, tol_m: float = 0.0005, tol_rad: float = 0.005
                  ) -> np.ndarray:
        """The joint path of a Cartesian line with the vertices dropped that a straight joint
        chord can skip while the TCP stays within `tol_m` of the line (and the tool within
        `tol_rad` of its orientation there). Why: the timing passes every vertex at zero
        acceleration, so a 60 mm approach cut into 5 mm steps peaked at 0.13 m/s and took
        0.7 s; one or two chords take it at the arm's limits. Chords are collision-checked
        (with whatever `model.allowed` holds, at the line margin); if one is not clear the line
        is kept as it is."""
        W = np.asarray(line, float)
        if len(W) <= 2:
            return W
        Ts = [self.kin.fk(q) for q in W]
        a, b = Ts[0][:3, 3], Ts[-1][:3, 3]
        u = b - a
        u = u / max(float(np.linalg.norm(u)), 1e-12)

        def chord_ok(i: int, j: int) -> bool:
            for s in np.linspace(0.0, 1.0, 2 * (j - i) + 1)[1:-1]:
                T = self.kin.fk(W[i] + s * (W[j] - W[i]))
                x = T[:3, 3] - a
                if float(np.linalg.norm(x - np.dot(x, u) * u)) > tol_m:
                    return False
                # orientation against the line's at the same place (the nearer vertex)
                k = i + int(round(s * (j - i)))
                R = Ts[k][:3, :3].T @ T[:3, :3]
                if math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))) > tol_rad:
                    return False
            return True

        keep, i = [0], 0
        while i < len(W) - 1:
            j = i + 1
            while j + 1 < len(W) and chord_ok(i, j + 1):
                j += 1
            keep.append(j)
            i = j
        if len(keep) == len(W):
            return W
        with self.model.reduced_margin(min(self.cfg.line_margin_m, self.model.margin)):
            for i, j in zip(keep[:-1], keep[1:]):
                if j > i + 1 and not self.model.segment_clear(W[i], W[j], self.cfg.resolution_rad)[0]:
                    return W
        return W[keep]

    # --- whole moves ------------------------------------------------------------------------------
    def ik(self, T: np.ndarray, seed: Sequence[float], what: str = "the goal pose") -> np.ndarray:
        """IK near `seed`; then from the home pose turned towards the target about J1 (fast to
        converge for the cell's tool-down poses); then the solver's own restarts."""
        s = np.asarray(seed, float)
        q = self.kin.ik(T, seed=s, restarts=0)
        if q is None:
            toward = np.array(self.model.home, float)
            b = np.linalg.inv(self.kin.base) @ T
            toward[0] = math.atan2(b[1, 3], b[0, 3])
            q = self.kin.ik(T, seed=toward, restarts=0)
        if q is None:
            q = self.kin.ik(T, seed=s)
        if q is None:
            raise IKFailed(f"{what} at {np.round(T[:3, 3], 3).tolist()}")
        return q

    def wrist_unwound(self, q: np.ndarray, margin: float = WRIST_MARGIN_RAD) -> np.ndarray:
        """`q` with every joint that can turn more than a full turn (a VS060's J6 +-360 deg, J4
        +-270 deg) taken a turn back when it is within `margin` of a limit and the turn leaves it
        further from both: IK follows its seed, so goal after goal the wrist creeps round, and a
        force path or a straight line that starts at a limit cannot move at all (a brushing side
        failed so, J6 at -360.0 deg, and every Cartesian move after it). The same pose; the
        planned move turns the wrist back on the way (2 pi at 2 rad/s: ~3 s, rarely)."""
        q = np.asarray(q, float).copy()
        for j in range(len(q)):
            lo, hi = float(self.lower[j]), float(self.upper[j])
            if hi - lo <= 2 * math.pi + 2 * margin:
                continue
            room = min(q[j] - lo, hi - q[j])
            if room >= margin:
                continue
            other = q[j] - 2 * math.pi if q[j] > 0 else q[j] + 2 * math.pi
            if lo <= other <= hi and min(other - lo, hi - other) > room:
                q[j] = other
        return q

    def ik_candidates(self, T: np.ndarray, seed: Sequence[float], what: str = "the goal",
                      n_seeds: int = 16) -> list[np.ndarray]:
        """Collision-free IK solutions of T, closest to `seed` first. The seed's own branch is
        tried first; when it collides, other branches (elbow/wrist flips) from further seeds:
        one IK branch often clears a station the other one hits."""
        s = np.asarray(seed, float)
        first = self.wrist_unwound(self.ik(T, s, f"{what} pose"))
        hit = self.model.check(first)
        if hit is None:
            return [first]
        found = []
        rng = np.random.default_rng(7)  # fixed: the same problem gives the same plan
        toward = np.array(self.model.home, float)
        b = np.linalg.inv(self.kin.base) @ T
        toward[0] = math.atan2(b[1, 3], b[0, 3])
        seeds = [toward, np.asarray(self.model.home, float)]
        seeds += [rng.uniform(np.maximum(self.lower, -math.pi), np.minimum(self.upper, math.pi))
                  for _ in range(n_seeds)]
        for sd in seeds:
            # the solver from this seed alone (ik() would fall back to its own home start)
            q = self.kin._solve(T, np.clip(sd, self.lower, self.upper), 1e-5, 1e-4, 200)
            if q is None or any(np.max(np.abs(q - f)) < 1e-3 for f in found):
                continue
            if self.model.check(q) is None:
                found.append(self.wrist_unwound(q))
        if not found:
            raise GoalInCollision(str(hit), hit.distance, self.model.margin, where=what)
        return sorted(found, key=lambda q: float(np.max(np.abs(q - s))))

    def _approach(self, T_goal: np.ndarray, approach: float, seed: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """(configuration above the goal, joint path of the straight descent onto it).

        The line is checked at `line_margin_m`, its top (where the free move ends) at the full
        margin; when the top is too near something (a cup beside a tray wall), the line starts
        higher, up to 3x `approach`."""
        error: Exception | None = None
        for k, length in enumerate((approach, 2.0 * approach, 3.0 * approach)):
            T_above = T_goal.copy()
            T_above[2, 3] += length
            try:
                candidates = self.ik_candidates(T_above, seed, "the point above the goal")
            except GoalInCollision as e:
                if error is None or k == 0:
                    error = e
                continue
            for q_above in candidates:
                try:
                    return q_above, self.cartesian_line(q_above, T_goal, "approach")
                except (GoalInCollision, IKFailed) as e:
                    error = e
        assert error is not None
        raise error

    def plan_move(self, q_start: Sequence[float], goal: np.ndarray | Sequence[float], *,
                  goal_is_pose: bool | None = None, approach: float = 0.0, retreat: float = 0.0,
                  time_limit: float | None = None) -> PlannedMove:
        """Plan start -> goal (joint vector, or 4x4 TCP pose in the world). `retreat` (m): first a
        straight line that far up (world +z); `approach` (m): the goal is reached by a straight
        line from that far above it. Returns the checked path and its jerk-limited timing."""
        t0, t0_cpu = time.perf_counter(), time.thread_time()
        c0 = self.model.checks
        q0 = np.asarray(q_start, float)
        g = np.asarray(goal, float)
        is_pose = g.shape == (4, 4) if goal_is_pose is None else goal_is_pose
        hit = self.model.check(q0)
        start_contact: set = set()
        if hit is not None and retreat > 0 and "held part" in str(hit):
            # a part just picked lies on its support (bin floor, flipper tray): the retreat line
            # may leave that one contact; its end and everything after must be clear
            start_contact = {frozenset((hit.a, hit.b))}
            self.model.allowed = set(start_contact)
            hit = self.model.check(q0)
        if hit is not None and retreat > 0 and hit.distance > 0:
            # closer than the margin to something (a cup 9 mm from a tray wall after a pick) but
            # clear at the line margin: the straight retreat line leaves it, its end must be clear
            with self.model.reduced_margin(min(self.cfg.line_margin_m, self.model.margin)):
                if self.model.check(q0) is None:
                    hit = None
        pieces: list[np.ndarray] = []
        method = []
        try:
            if hit is not None:
                raise StartInCollision(str(hit), hit.distance, self.model.margin)
            if retreat > 0:
                q_lift = q0
                for length in (retreat, 2.0 * retreat):
                    # a held part still over its bin's wall at the end of the line: lift further
                    T = self.kin.fk(q_lift)
                    T[2, 3] += length
                    line = self.thin_line(self.cartesian_line(q_lift, T, "retreat"))
                    saved, self.model.allowed = self.model.allowed, set()
                    clear = self.model.check(line[-1]) is None
                    self.model.allowed = saved
                    if clear:
                        break
                retreat = length
                pieces.append(line)
                q0 = line[-1]
                method.append("retreat")
        finally:
            self.model.allowed = set()
        if retreat > 0:
            hit = self.model.check(q0)
            if hit is not None:
                raise GoalInCollision(str(hit), hit.distance, self.model.margin,
                                      where=f"the end of the {retreat * 1000:.0f} mm retreat "
                                            f"(change the lift height or the pick point)")
        approach_line = None
        if is_pose:
            T_goal = g
            if approach > 0:
                q_free_goal, approach_line = self._approach(T_goal, approach, q0)
            else:
                q_free_goal = self.ik_candidates(T_goal, q0, "the goal")[0]
        else:
            q_free_goal = g
        free, how = self.joint_path(q0, q_free_goal, time_limit)
        method.append(how)
        pieces.append(free)
        if approach_line is not None:
            approach_line = self.thin_line(approach_line)
            pieces.append(approach_line)
            method.append("approach")
        path = pieces[0]
        for piece in pieces[1:]:
            path = np.vstack([path, piece[1:]])
        timed = self.time(path, start_contact)
        return PlannedMove(path, timed, "+".join(method), time.perf_counter() - t0,
                           self.model.checks - c0, time.thread_time() - t0_cpu)

    def tcp_speed(self, timed: TimedPath) -> np.ndarray:
        """TCP speed (m/s) at each sample: |sum_i z_i x (p_tcp - p_i) qdot_i| (the geometric
        Jacobian's linear rows), for all samples at once (a per-sample Jacobian call costs
        ~100 us, which dominated the planning time)."""
        P, Z, tcp = batch_chain(self.kin, timed.positions)
        D = tcp[:, None, :] - P                                  # (N, dof, 3)
        v = np.einsum("nij,ni->nj", np.cross(Z, D), timed.velocities)
        return np.linalg.norm(v, axis=1)

    def time(self, path: np.ndarray, start_contact: set | None = None) -> TimedPath:
        """Jerk-limited timing; each segment on which the TCP would exceed the speed cap is timed
        again slower (its limits v*k, a*k^2, j*k^3), the others keep the arm's full limits.
        A blended result is collision-checked once, at the end (it leaves the checked segments);
        if it collides, the vertices are stopped at instead (exactly the checked path)."""
        if self.cfg.blend:
            # two ways to keep the TCP under its cap: slow only the pieces where it is fast
            # (each piece boundary is passed at zero acceleration, which costs time on long
            # free moves), or slow whole segments; the faster one that stays clear is executed
            # (and with blend_stops two ways through the corners: the corner rule's
            # through-velocities, or a stop at each that blend_corners rounds where it fits)
            dense, ks = self._speed_pieces(path)
            ways = ((dense, ks), (path, None)) if len(dense) != len(path) else ((path, None),)
            best = None
            for corners in ("pass", "rest") if self.cfg.blend_stops else ("pass",):
                options = []
                for way in ways:
                    try:
                        options.append(self._capped(way[0], blend=True, speed_scale=way[1],
                                                    corners=corners))
                    except LimitViolation:
                        continue  # the blend could not be brought under the cap: the next way
                for timed in sorted(options, key=lambda t: t.duration):
                    if not timed.blended or self._samples_clear(timed.positions, start_contact):
                        if best is None or timed.duration < best.duration:
                            best = timed
                        break
            if best is not None:
                return best
        return self._capped(path, blend=False)

    def _corner_fits(self, P: np.ndarray, V: np.ndarray, A: np.ndarray) -> bool:
        """A blended corner (timing.blend_corners) under the TCP speed cap and clear of every
        body at the full margin from where it leaves the path (not from a retreat line's start
        near the support, which is checked at the line margin; ruckig keeps the joint limits)."""
        if self.model.check(P[0]) is not None:
            return False
        if self.max_tcp_speed is not None:
            probe = TimedPath(np.zeros(len(P)), P, V, A, blended=True)
            if float(np.max(self.tcp_speed(probe))) > self.max_tcp_speed:
                return False
        return self._samples_clear(P)

    def _tcp_gain(self, Q: np.ndarray, U: np.ndarray) -> np.ndarray:
        """TCP speed (m/s) per unit joint-space speed along direction U[i] at configuration Q[i]."""
        P, Z, tcp = batch_chain(self.kin, Q)
        v = np.einsum("nij,ni->nj", np.cross(Z, tcp[:, None, :] - P), U)
        return np.linalg.norm(v, axis=1)

    def _speed_pieces(self, path: np.ndarray, piece: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
        """The path with each segment on which the TCP speed cap binds cut into pieces (same
        geometry, so the same collision check), and per segment the factor on the joint speed
        limit that keeps the TCP under the cap there: a move is slowed only where the TCP is fast,
        not as a whole, and the acceleration limits stay those of the arm."""
        W = np.asarray(path, float)
        if self.max_tcp_speed is None or len(W) < 2:
            return W, np.ones(max(1, len(W) - 1))
        out, ks = [W[0]], []
        cap = 0.95 * self.max_tcp_speed
        for a, b in zip(W[:-1], W[1:]):
            d = b - a
            length = float(np.linalg.norm(d))
            if length < 1e-9:
                continue
            u = d / length
            top = float(np.min(self.vmax / np.maximum(np.abs(u), 1e-12)))  # fastest speed along u
            m = max(1, int(np.ceil(float(np.max(np.abs(d))) / piece)))
            probe = np.linspace(0.0, 1.0, 4 * m + 1)
            gain = self._tcp_gain(a + probe[:, None] * d, np.tile(u, (len(probe), 1)))
            if float(np.max(gain)) * top <= cap:
                out.append(b)
                ks.append(1.0)
                continue
            for j in range(m):
                g = float(np.max(gain[4 * j:4 * j + 5]))
                out.append(a + d * ((j + 1) / m))
                ks.append(min(1.0, cap / max(g * top, 1e-9)))
        return np.array(out), np.array(ks)

    def _capped(self, path: np.ndarray, blend: bool, speed_scale: np.ndarray | None = None,
                corners: str = "pass") -> TimedPath:
        """Timing under the TCP speed cap (see `time`). With corners="rest" the cap is found
        with the stops in place, then the stops are rounded once (blend_corners): each turn is
        checked against the cap and for collisions itself, and the rest of the motion is the
        capped one, so the collision-checked search for turns is not repeated per re-timing."""
        n = max(1, len(path) - 1)
        k = np.ones(n)
        ks = np.ones(n) if speed_scale is None else np.asarray(speed_scale, float).copy()

        def timing(fits=None) -> TimedPath:
            return time_parametrize(path, self.vmax, self.amax, self.jmax, self.cfg.timing_dt_s,
                                    blend=blend, validate=None, lower=self.lower,
                                    upper=self.upper, scale=k, speed_scale=ks, corners=corners,
                                    corner_fits=fits)

        rounded = corners == "rest"
        peak = 0.0
        for _ in range(10):
            timed = timing()
            if self.max_tcp_speed is None:
                return timing(self._corner_fits) if rounded else timed
            speed = self.tcp_speed(timed)
            peak = float(np.max(speed))
            if peak <= self.max_tcp_speed:
                return timing(self._corner_fits) if rounded else timed
            seg = timed.segment
            kept = [0] + [i for i in range(1, len(path))
                          if np.max(np.abs(path[i] - path[i - 1])) > 1e-9]
            index = np.array(kept[1:]) - 1 if len(kept) > 1 else np.array([0])
            for s in np.unique(seg):  # segment s of the timed path = path segment index[s]
                top = float(np.max(speed[seg == s]))
                if top > self.max_tcp_speed:
                    # blended: lower only that piece's speed limit (its neighbours a little, as
                    # blending couples them); stopping at vertices: slow the whole segment
                    f = ks if blend else k
                    f[index[s]] *= (0.93 if blend else 0.97) * self.max_tcp_speed / top
                    for nb in (index[s] - 1, index[s] + 1):
                        if 0 <= nb < n:
                            f[nb] = min(f[nb], f[index[s]] ** 0.5)
        raise LimitViolation(f"TCP speed {peak:.2f} m/s above the cap {self.max_tcp_speed:.2f} m/s "
                             f"after re-timing")

    def _samples_clear(self, positions: np.ndarray, start_contact: set | None = None) -> bool:
        """Dense check of a blended trajectory as executed (linear between its samples): the
        samples thinned to about one per `resolution_rad` of joint motion, then every segment
        between kept samples checked at that resolution. `start_contact`: the body pair allowed
        to touch at the start (a held part leaving its support), until the first sample clear of it."""
        r = self.cfg.resolution_rad
        kept = [positions[0]]
        for q in positions[1:-1]:
            if float(np.max(np.abs(q - kept[-1]))) >= r:
                kept.append(q)
        kept.append(positions[-1])
        first = 0
        if start_contact:
            while first < len(kept) - 1 and self.model.check(kept[first]) is not None:
                first += 1
            self.model.allowed = set(start_contact)
            try:
                if first > 0 and not self.path_clear(np.array(kept[:first + 1])):
                    return False
            finally:
                self.model.allowed = set()
        return self.path_clear(np.array(kept[first:]))

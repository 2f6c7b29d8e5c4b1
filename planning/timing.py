"""Time parametrisation of a joint path within velocity, acceleration and jerk limits (ruckig).

Why ruckig and not toppra: toppra is time-optimal along a fixed path but limits only velocity and
acceleration (the acceleration it produces jumps at every switch point), while the arms we drive
are fed set-points at their controller rate (UR servoJ at 500 Hz, Denso slave mode at 125 Hz) and
both controllers trip or shake on acceleration steps; ruckig gives jerk-limited, time-optimal
state-to-state profiles and is the same library one would run on-line. Its community edition has
no intermediate waypoints, so we do that part ourselves:

1. every straight segment of the planned path gets a rest-to-rest, phase-synchronised profile
   (all joints on the straight line, so the timed motion is exactly the collision-checked path);
2. with `blend`, the vertices get through-velocities so the arm does not stop at each vertex:
   where the path goes on (nearly) straight through a vertex (a Cartesian approach line sampled
   every few mm, a long segment cut into pieces so the TCP speed cap can slow only part of it),
   the speed along the path comes from a forward-backward pass (as fast as the joint limits allow,
   reachable from the start and able to stop at the end with half the acceleration limit, which
   leaves ruckig room for the jerk limit); at a real corner, per joint the smaller of the
   neighbouring segments' mean speeds when both move that joint the same way, else 0. The older
   corner rule alone made a 60 mm approach line of 12 vertices crawl at ~45 mm/s (1.3 s): each
   short rest-to-rest piece has a low mean speed, and that mean was all a vertex could pass at.
   A blended profile leaves the straight segments, so the caller's `validate` (a dense collision
   check) must accept it, else that move falls back to stopping at vertices.
3. `corners="rest"` with `corner_fits`: the corners are stopped at, and `blend_corners` rounds
   each stop where the caller's check accepts the turn (the planner times a move both ways and
   executes the faster): the corner rule of 2. passes the corners of a lift -> swing -> descent
   move nearly at rest, because the joints that lift are not the ones that swing.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import ruckig

from drivers.types import JointTrajectory

from .errors import LimitViolation


@dataclass
class TimedPath:
    """Sampled trajectory with the profile's own velocities and accelerations (rad, rad/s,
    rad/s^2) at `times`; `blended` tells whether vertices were passed without stopping."""

    times: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    blended: bool
    segment: np.ndarray | None = None   # index of the path segment each sample belongs to

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def trajectory(self) -> JointTrajectory:
        return JointTrajectory(self.times.copy(), self.positions.copy(), self.velocities.copy())


def _profile(q0, v0, q1, v1, vmax, amax, jmax, lower, upper, phase: bool,
             a0=None) -> ruckig.Trajectory:
    dof = len(q0)
    inp = ruckig.InputParameter(dof)
    inp.current_position, inp.current_velocity = list(q0), list(v0)
    inp.current_acceleration = [0.0] * dof if a0 is None else list(a0)
    inp.target_position, inp.target_velocity = list(q1), list(v1)
    inp.target_acceleration = [0.0] * dof
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = list(vmax), list(amax), list(jmax)
    if lower is not None:
        inp.min_position, inp.max_position = list(lower), list(upper)
    inp.synchronization = ruckig.Synchronization.Phase if phase else ruckig.Synchronization.Time
    traj = ruckig.Trajectory(dof)
    try:
        result = ruckig.Ruckig(dof).calculate(inp, traj)
    except ruckig.RuckigError as e:   # an input it refuses (a state beyond the limits)
        raise LimitViolation(f"ruckig refused a segment: {str(e).strip()}") from None
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise LimitViolation(f"ruckig could not time a segment ({result})")
    return traj


def _sample(segments: list, dt: float) -> tuple[np.ndarray, ...]:
    """Samples of consecutive profiles; an entry is a ruckig trajectory, or (trajectory, end
    time, path segment index) for one left early (a blended corner) or added by a blend."""
    T, P, V, A, S = [], [], [], [], []
    t0 = 0.0
    for k, item in enumerate(segments):
        traj, d, index = (item, item.duration, k) if isinstance(item, ruckig.Trajectory) else item
        n = max(1, int(math.ceil(d / dt)))
        ts = np.linspace(0.0, d, n + 1)[(1 if k else 0):]  # segment starts = previous end
        for t in ts:
            pos, vel, acc = traj.at_time(float(t))
            T.append(t0 + t)
            P.append(pos)
            V.append(vel)
            A.append(acc)
            S.append(index)
        t0 += d
    return np.array(T), np.array(P), np.array(V), np.array(A), np.array(S)


def via_velocities(waypoints: np.ndarray, durations: Sequence[float], vmax: np.ndarray
                   ) -> np.ndarray:
    """Through-velocities at the vertices (zero at both ends), see the module docstring."""
    W = np.asarray(waypoints, float)
    V = np.zeros_like(W)
    for i in range(1, len(W) - 1):
        d_in, d_out = W[i] - W[i - 1], W[i + 1] - W[i]
        s_in = d_in / max(durations[i - 1], 1e-6)
        s_out = d_out / max(durations[i], 1e-6)
        same = np.sign(s_in) == np.sign(s_out)
        V[i] = np.where(same, np.sign(s_in) * np.minimum(np.abs(s_in), np.abs(s_out)), 0.0)
        V[i] = np.clip(V[i], -vmax, vmax)
    return V


def _speed_gain(v_low: float, length: float, a: float, j: float) -> float:
    """Largest speed increase from `v_low` (zero acceleration at both ends, acceleration <= a,
    jerk <= j) that fits in `length`: the S-curve takes T = 2 sqrt(dv/j) (or dv/a + a/j once the
    acceleration saturates) and covers (v_low + dv/2) T; bisection, the distance grows with dv."""
    def distance(dv: float) -> float:
        T = 2.0 * math.sqrt(dv / j) if dv <= a * a / j else dv / a + a / j
        return (v_low + 0.5 * dv) * T
    lo, hi = 0.0, 1.0
    while distance(hi) < length and hi < 1e3:
        hi *= 2.0
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if distance(mid) <= length else (lo, mid)
    return lo


def along_path_speeds(waypoints: np.ndarray, vmax: np.ndarray, amax: np.ndarray,
                      jmax: np.ndarray | None = None, min_cos: float = 0.98,
                      share: float = 0.5) -> np.ndarray:
    """Through-velocities at the vertices where the path goes on straight (cosine between the
    neighbouring segments' joint-space directions >= `min_cos`), zero elsewhere. `vmax`, `amax`,
    `jmax`: per segment (n x dof) limits. Forward-backward pass on the speed along the path: each
    vertex as fast as both neighbours' joint limits allow, reachable from the previous vertex and
    able to slow to the next with `share` of the acceleration and jerk limits (ruckig needs the
    rest of them: every vertex is passed at zero acceleration)."""
    W = np.asarray(waypoints, float)
    n = len(W) - 1
    V = np.zeros_like(W)
    if n < 2:
        return V
    D = np.diff(W, axis=0)
    L = np.linalg.norm(D, axis=1)
    U = D / np.maximum(L, 1e-12)[:, None]
    jmax = amax * 10.0 if jmax is None else jmax
    seg_a = share * np.min(amax / np.maximum(np.abs(U), 1e-12), axis=1)   # along the path, (n,)
    seg_j = share * np.min(jmax / np.maximum(np.abs(U), 1e-12), axis=1)
    top = np.zeros(n + 1)
    dirs = np.zeros_like(W)
    for i in range(1, n):
        if L[i - 1] < 1e-9 or L[i] < 1e-9 or float(U[i - 1] @ U[i]) < min_cos:
            continue
        u = U[i - 1] + U[i]
        u /= np.linalg.norm(u)
        lim = np.minimum(vmax[i - 1], vmax[i])
        top[i] = float(np.min(lim / np.maximum(np.abs(u), 1e-12)))
        dirs[i] = u
    s = top.copy()
    s[0] = s[n] = 0.0
    for i in range(1, n + 1):   # reachable from the start
        s[i] = min(s[i], s[i - 1] + _speed_gain(s[i - 1], L[i - 1], seg_a[i - 1], seg_j[i - 1]))
    for i in range(n - 1, -1, -1):   # able to slow down to the end
        s[i] = min(s[i], s[i + 1] + _speed_gain(s[i + 1], L[i], seg_a[i], seg_j[i]))
    return dirs * s[:, None]


def subdivide(waypoints: np.ndarray, max_step: float) -> np.ndarray:
    """The same polyline with every segment longer than `max_step` (largest joint change, rad)
    cut into equal pieces: the geometry is unchanged, but a speed cap can then slow only the
    pieces where the TCP is fast."""
    W = np.asarray(waypoints, float)
    out = [W[0]]
    for a, b in zip(W[:-1], W[1:]):
        k = max(1, int(math.ceil(float(np.max(np.abs(b - a))) / max_step)))
        for j in range(1, k + 1):
            out.append(a + (b - a) * (j / k))
    return np.array(out)


def time_parametrize(waypoints: np.ndarray, vmax: np.ndarray, amax: np.ndarray, jmax: np.ndarray,
                     dt: float = 0.008, blend: bool = True,
                     validate: Callable[[np.ndarray], bool] | None = None,
                     lower: np.ndarray | None = None, upper: np.ndarray | None = None,
                     scale: Sequence[float] | None = None,
                     speed_scale: Sequence[float] | None = None,
                     corners: str = "pass",
                     corner_fits: Callable[[np.ndarray, np.ndarray, np.ndarray], bool] | None = None
                     ) -> TimedPath:
    """Jerk-limited timing of a piecewise-linear joint path; samples every `dt` s. `scale` (one
    factor <= 1 per segment) slows single segments: limits v*k, a*k^2, j*k^3 there (a slowed
    copy of the same motion). `speed_scale` (one factor per segment) lowers only the velocity
    limit there, for a speed cap that should not also make the arm sluggish to accelerate.
    `corners`: "pass" gives real corners the corner rule's through-velocities; "rest" stops there,
    and with `corner_fits` blends each stop where the blend fits (blend_corners)."""
    W = np.asarray(waypoints, float)
    if len(W) < 2:
        W = np.vstack([W, W])
    # drop repeated vertices (zero-length segments have nothing to time)
    keep = [0] + [i for i in range(1, len(W)) if np.max(np.abs(W[i] - W[i - 1])) > 1e-9]
    if scale is not None and len(keep) > 1:
        scale = [scale[i - 1] for i in keep[1:]]
    if speed_scale is not None and len(keep) > 1:
        speed_scale = [speed_scale[i - 1] for i in keep[1:]]
    W = W[keep] if len(keep) > 1 else W[:2]
    n = len(W) - 1
    k = np.ones(n) if scale is None or len(scale) != n else np.asarray(scale, float)
    ks = np.ones(n) if speed_scale is None or len(speed_scale) != n else np.asarray(speed_scale, float)
    lim = [(vmax * k[i] * ks[i], amax * k[i] ** 2, jmax * k[i] ** 3) for i in range(n)]
    zero = np.zeros(W.shape[1])
    rest = [_profile(W[i], zero, W[i + 1], zero, *lim[i], lower, upper, True) for i in range(n)]
    if blend and len(W) > 2:
        corner = (via_velocities(W, [t.duration for t in rest], vmax) if corners == "pass"
                  else np.zeros_like(W))
        straight = along_path_speeds(W, np.array([l[0] for l in lim]), np.array([l[1] for l in lim]),
                                     np.array([l[2] for l in lim]))
        on_line = np.any(straight != 0.0, axis=1)
        # if ruckig cannot reach a through-velocity, try the straight-line speeds lower, then the
        # corner rule alone, before stopping at every vertex
        for share in (1.0, 0.6, 0.3, 0.0):
            V = np.where(on_line[:, None], straight * share, corner) if share else corner
            for i in range(1, n):  # a through-velocity within both neighbours' (scaled) limits
                V[i] = np.clip(V[i], -np.minimum(lim[i - 1][0], lim[i][0]),
                               np.minimum(lim[i - 1][0], lim[i][0]))
            try:
                segs = [_profile(W[i], V[i], W[i + 1], V[i + 1], *lim[i], lower, upper, True)
                        for i in range(n)]
            except LimitViolation:
                continue
            if corners == "rest" and corner_fits is not None:
                segs = blend_corners(W, segs, V, lim, lower, upper, corner_fits, dt)
            out = _sample(segs, dt)
            if validate is None or validate(out[1]):
                return TimedPath(*out[:4], blended=True, segment=out[4])
            break  # the validator refused the blended motion: stop at the vertices
    out = _sample(rest, dt)
    return TimedPath(*out[:4], blended=False, segment=out[4])


def _sampled(traj: ruckig.Trajectory, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = max(1, int(math.ceil(traj.duration / dt)))
    rows = [traj.at_time(float(t)) for t in np.linspace(0.0, traj.duration, n + 1)]
    return tuple(np.array([r[k] for r in rows]) for k in range(3))


def blend_corners(W: np.ndarray, segs: list[ruckig.Trajectory], V: np.ndarray, lim: list,
                  lower, upper, fits: Callable[[np.ndarray, np.ndarray, np.ndarray], bool],
                  dt: float, lead_times: Sequence[float] = (0.3, 0.24, 0.18, 0.12, 0.06),
                  speed_shares: Sequence[float] = (0.8, 0.6, 0.4, 0.25, 0.1)) -> list:
    """Round the corners a timed path stops at (through-velocity zero: the top of a lift, a via
    height, the top of an approach line), like a robot controller's blend radius: the arm leaves
    the segment into the corner `lead` s before its end and, in one ruckig profile from that
    state (position, velocity, acceleration: every limit holds), turns onto the next segment,
    joining it as far past the corner as it left before it, moving along it at a share of the
    speed it had; from there a straight profile finishes that segment as before. The candidates
    (lead x speed share) that save time are offered, fastest first, to `fits(P, V, A)` (the
    cell's TCP speed cap and a collision check: the turn leaves the checked path, inside the
    corner); the first that fits is kept, else the corner stays a stop. Returns the entries for
    `_sample`."""
    out: list = [[segs[0], segs[0].duration, 0]]
    for i in range(1, len(W) - 1):
        nxt = segs[i]
        if np.any(V[i] != 0.0):
            out.append([nxt, nxt.duration, i])
            continue
        prev, T, _ = out[-1]
        d = W[i + 1] - W[i]
        L = float(np.linalg.norm(d))
        candidates = []
        for lead in lead_times:
            if L < 1e-6 or lead >= 0.8 * T:
                continue
            q, v, a = (np.asarray(x, float) for x in prev.at_time(T - lead))
            c = min(float(np.linalg.norm(W[i] - q)), 0.5 * L)
            if c < 1e-4:
                continue
            u = d / L
            mid = W[i] + u * c
            # the turn spans both segments: the lower of their (capped) limits
            both = tuple(np.minimum(x, y) for x, y in zip(lim[i - 1], lim[i]))
            top = min(float(np.linalg.norm(v)), float(np.min(both[0] / np.maximum(np.abs(u), 1e-12))))
            for share in speed_shares:
                try:
                    turn = _profile(q, v, mid, u * top * share, *both, lower, upper, False, a0=a)
                    rest = _profile(mid, u * top * share, W[i + 1], V[i + 1], *lim[i], lower,
                                    upper, True)
                except LimitViolation:
                    continue
                gain = lead + nxt.duration - turn.duration - rest.duration
                if gain > 0.005:
                    candidates.append((gain, lead, turn, rest))
        blended = False
        for gain, lead, turn, rest in sorted(candidates, key=lambda x: -x[0])[:6]:
            if all(fits(*_sampled(x, dt)) for x in (turn, rest)):
                out[-1][1] = T - lead
                out += [[turn, turn.duration, i], [rest, rest.duration, i]]
                blended = True
                break
        if not blended:
            out.append([nxt, nxt.duration, i])
    return [tuple(x) for x in out]

"""Time parametrisation of a joint path within velocity, acceleration and jerk limits (ruckig).

Why ruckig and not toppra: toppra is time-optimal along a fixed path but limits only velocity and
acceleration (the acceleration it produces jumps at every switch point), while the arms we drive
are fed set-points at their controller rate (UR servoJ at 500 Hz, Denso slave mode at 125 Hz) and
both controllers trip or shake on acceleration steps; ruckig gives jerk-limited, time-optimal
state-to-state profiles and is the same library one would run on-line. Its community edition has
no intermediate waypoints, so we do that part ourselves:

1. every straight segment of the planned path gets a rest-to-rest, phase-synchronised profile
   (all joints on the straight line, so the timed motion is exactly the collision-checked path);
2. with `blend`, the vertices get through-velocities (per joint: the smaller of the neighbouring
   segments' mean speeds when both move that joint the same way, else 0) so the arm does not stop
   at each vertex; such a profile leaves the straight segments, so the caller's `validate`
   (a dense collision check) must accept it, else that move falls back to stopping at vertices.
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


def _profile(q0, v0, q1, v1, vmax, amax, jmax, lower, upper, phase: bool) -> ruckig.Trajectory:
    dof = len(q0)
    inp = ruckig.InputParameter(dof)
    inp.current_position, inp.current_velocity = list(q0), list(v0)
    inp.current_acceleration = [0.0] * dof
    inp.target_position, inp.target_velocity = list(q1), list(v1)
    inp.target_acceleration = [0.0] * dof
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = list(vmax), list(amax), list(jmax)
    if lower is not None:
        inp.min_position, inp.max_position = list(lower), list(upper)
    inp.synchronization = ruckig.Synchronization.Phase if phase else ruckig.Synchronization.Time
    traj = ruckig.Trajectory(dof)
    result = ruckig.Ruckig(dof).calculate(inp, traj)
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise LimitViolation(f"ruckig could not time a segment ({result})")
    return traj


def _sample(segments: list[ruckig.Trajectory], dt: float) -> tuple[np.ndarray, ...]:
    T, P, V, A, S = [], [], [], [], []
    t0 = 0.0
    for k, traj in enumerate(segments):
        d = traj.duration
        n = max(1, int(math.ceil(d / dt)))
        ts = np.linspace(0.0, d, n + 1)[(1 if k else 0):]  # segment starts = previous end
        for t in ts:
            pos, vel, acc = traj.at_time(float(t))
            T.append(t0 + t)
            P.append(pos)
            V.append(vel)
            A.append(acc)
            S.append(k)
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


def time_parametrize(waypoints: np.ndarray, vmax: np.ndarray, amax: np.ndarray, jmax: np.ndarray,
                     dt: float = 0.008, blend: bool = True,
                     validate: Callable[[np.ndarray], bool] | None = None,
                     lower: np.ndarray | None = None, upper: np.ndarray | None = None,
                     scale: Sequence[float] | None = None) -> TimedPath:
    """Jerk-limited timing of a piecewise-linear joint path; samples every `dt` s. `scale` (one
    factor <= 1 per segment) slows single segments: limits v*k, a*k^2, j*k^3 there."""
    W = np.asarray(waypoints, float)
    if len(W) < 2:
        W = np.vstack([W, W])
    # drop repeated vertices (zero-length segments have nothing to time)
    keep = [0] + [i for i in range(1, len(W)) if np.max(np.abs(W[i] - W[i - 1])) > 1e-9]
    if scale is not None and len(keep) > 1:
        scale = [scale[i - 1] for i in keep[1:]]
    W = W[keep] if len(keep) > 1 else W[:2]
    n = len(W) - 1
    k = np.ones(n) if scale is None or len(scale) != n else np.asarray(scale, float)
    lim = [(vmax * k[i], amax * k[i] ** 2, jmax * k[i] ** 3) for i in range(n)]
    zero = np.zeros(W.shape[1])
    rest = [_profile(W[i], zero, W[i + 1], zero, *lim[i], lower, upper, True) for i in range(n)]
    if blend and len(W) > 2:
        V = via_velocities(W, [t.duration for t in rest], vmax)
        for i in range(1, n):  # a through-velocity within both neighbours' (scaled) limits
            V[i] = np.clip(V[i], -np.minimum(lim[i - 1][0], lim[i][0]), np.minimum(lim[i - 1][0], lim[i][0]))
        try:
            segs = [_profile(W[i], V[i], W[i + 1], V[i + 1], *lim[i], lower, upper, False)
                    for i in range(n)]
            out = _sample(segs, dt)
            if validate is None or validate(out[1]):
                return TimedPath(*out[:4], blended=True, segment=out[4])
        except LimitViolation:
            pass  # a through-velocity was not reachable: stop at the vertices instead
    out = _sample(rest, dt)
    return TimedPath(*out[:4], blended=False, segment=out[4])

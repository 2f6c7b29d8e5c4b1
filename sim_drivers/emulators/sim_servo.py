"""Streamed set-points (Denso slave mode slvMove, UR servoJ) on the simulated arm.

A robot controller in a streaming mode takes one joint set-point per cycle and tracks it at the
next cycle. `SimArm` (sim_drivers/devices/arm.py) has no such command: without one the emulators
fell back to a `move_joints` per set-point, and every new move starts from rest after the
command latency and preempts the last one, so a streamed trajectory crawled (the HIL pick failed
with the arm 2.6 rad short of the trajectory's end). `ServoArm` wraps a SimArm and adds
`servo_joints(q)`: a motion that buffers the set-points and plays one per control cycle of the
arm within the joints' speed and acceleration limits (see `_ServoMotion`), and `servo_stop()`
that ends it once the last set-point is reached. Everything else is the wrapped arm's.

It drives the SimArm through its motion plumbing (`_start`, `Motion`), so it lives here, next to
the emulators that need it; a native `SimArm.servo_joints` would replace it.
"""
from __future__ import annotations

from collections import deque
from typing import Any, Sequence

import numpy as np

from drivers.errors import InvalidCommand
from drivers.job import Job


def _motion_base() -> type:
    from sim_drivers.devices.arm import Motion

    return Motion


class _ServoMotion(_motion_base()):  # type: ignore[misc]
    """A controller's streaming buffer. Once `PREFILL` set-points wait, one is played per
    control cycle, so a set-point that arrives up to PREFILL - 1 cycles late (a loaded client,
    a GIL pause) still finds one to play. When the buffer runs dry while streaming, the command
    goes on at its last velocity for up to `EXTRAPOLATE` cycles (then holds; counted in `late`):
    stopping dead for a cycle and jumping on is a velocity step, and the wrist sensor reads the
    jerk as a 10-15 N force spike, which a guarded move takes for a contact (measured in the HIL
    pick). Older set-points beyond PREFILL are dropped (counted in `skipped`): the newest win,
    as on a controller, so the delay stays at most PREFILL cycles. The Denso emulator's slave
    mode 2 paces its client on this buffer (`servo_backlog`, `DEPTH`), so there none is dropped.
    Each joint is clamped to its speed limit."""

    PREFILL = 3
    EXTRAPOLATE = 2

    def __init__(self, arm: Any, job: Job, target: np.ndarray):
        super().__init__(arm, job)
        self.queue: deque[np.ndarray] = deque([target])
        self.target = np.asarray(arm.q_cmd, dtype=float).copy()
        self.v = np.zeros(6)
        self.started = False
        self.ending = False
        self.dry = 0
        self.ahead = 0     # cycles extrapolated ahead of the stream
        self.cycles = 0
        self.late = 0      # cycles that found the buffer empty while streaming
        self.holds = 0     # of those, cycles past the extrapolation: the arm held, then jerked on
        self.skipped = 0   # set-points dropped to bound the delay
        self.owner: Any = None  # the ServoArm (its underrun count)

    def push(self, target: np.ndarray) -> None:
        self.queue.append(target)
        self.ending = False

    def step(self, dt: float) -> bool:
        a = self.arm
        self.started = self.started or len(self.queue) >= self.PREFILL or self.ending
        if self.started:
            # the newest set-points win: a client faster than this arm's control cycle (UR
            # servoj at 500 Hz on a 125 Hz sim controller) or a burst leaves at most PREFILL
            while len(self.queue) > self.PREFILL:
                self.queue.popleft()
                self.skipped += 1
            # after extrapolating, the set-points that come late are behind the command:
            # playing them would stop the arm for a cycle and start it again (a jerk); skip
            # them while newer ones wait, else keep going at the same velocity
            while self.ahead > 0 and len(self.queue) >= 2 and not self.ending:
                self.queue.popleft()
                self.ahead -= 1
                self.skipped += 1
            if self.queue and (self.ahead == 0 or self.ending):
                self.target = self.queue.popleft()
                self.dry = 0
                self.ahead = 0
            elif self.queue:  # one late set-point, behind us: drop it, go on
                self.queue.popleft()
                self.ahead -= 1
                self.target = self.target + self.v * dt
            elif not self.ending:
                self.late += 1
                if self.owner is not None:
                    self.owner.late_cycles += 1
                self.dry += 1
                if self.dry <= self.EXTRAPOLATE:
                    self.target = self.target + self.v * dt
                    self.ahead += 1
        q0 = np.asarray(a.q_cmd, dtype=float)
        v = np.clip((self.target - q0) / dt, -a.vmax, a.vmax)
        if self.dry > self.EXTRAPOLATE:
            v = np.zeros(6)
            if not self.ending:
                self.holds += 1
                if self.owner is not None:
                    self.owner.underrun_cycles += 1
        a.q_cmd = q0 + v * dt
        a.qd_cmd = v
        if self.started:
            self.v = v
        self.cycles += 1
        if self.ending and not self.queue and \
                float(np.max(np.abs(self.target - a.q_cmd))) < 1e-9:
            a.qd_cmd = np.zeros(6)
            self.job.succeed(a.state())
            return True
        return False


class ServoArm:
    """`arm` (a SimArm) plus streamed joint set-points."""

    DEPTH = _ServoMotion.PREFILL  # a pacing client keeps this many set-points waiting

    def __init__(self, arm: Any):
        self._arm = arm
        self._motion: _ServoMotion | None = None
        # control cycles the arm held in a stream for want of a set-point (the client fell more
        # than PREFILL + EXTRAPOLATE cycles behind): each is a stop and a jerk on
        self.underrun_cycles = 0
        self.late_cycles = 0  # cycles that found the buffer empty in a stream (extrapolated)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._arm, name)

    def servo_joints(self, q: Sequence[float]) -> None:
        """Track `q` (rad) from the next control cycle on (call with the world's lock held)."""
        a = self._arm
        target = np.asarray(q, dtype=float)
        if target.shape != (6,):
            raise InvalidCommand(f"expected 6 joint positions, got {target.shape}", device=a.name)
        if np.any(target < a.lower - 1e-9) or np.any(target > a.upper + 1e-9):
            raise InvalidCommand("set-point outside the joint limits", device=a.name)
        m = self._motion
        if m is not None and a.motion is m and not m.job.done:
            m.push(target)
            return
        holder: dict = {}

        def make(job: Job) -> _ServoMotion:
            holder["m"] = _ServoMotion(a, job, target)
            holder["m"].owner = self
            return holder["m"]

        job = a._start("servo stream", make)
        if job.done and job.error is not None:  # refused (protective stop)
            raise job.error
        self._motion = holder.get("m")

    def servo_backlog(self) -> int:
        """Set-points waiting in the buffer (0 when not streaming)."""
        m = self._motion
        if m is None or m.job.done or self._arm.motion is not m:
            return 0
        return len(m.queue)

    def servo_stop(self) -> None:
        """The stream ended: finish at the last set-point (the motion then completes)."""
        m = self._motion
        if m is not None and not m.job.done:
            m.ending = True

"""Put parts that have come to rest to sleep by how far they moved, not by their velocity.

Why: Bullet lets a multibody sleep only after its velocity (the sum of squared linear and angular
velocity components) has stayed under its sleep threshold for 2 s without a break. Two insoles
lying on each other in the origin bin never get there: the contact solver makes them jitter
(velocity spikes up to ~0.02 in that sum, 0.1-0.4 mm of drift in 20 s), each spike restarts the
2 s, and a pile that the cup disturbed stays awake for the whole 20 s brushing side that follows.
Awake, two stacked insoles (16 convex pieces each) made the physics step 1.3 ms instead of 0.3 ms
(measured on the 3-part decaking job, docs/simcell.md "Simulation speed").

A `RestDetector` looks at every free part ten times a second and asks the ones that rest to
sleep (the test is in its docstring: the part is now within 0.5 mm + 6 mm/s x age, and 0.5 deg +
3 deg/s x age, of every pose of the last second). The rates are above the creep of a woken pile
(three stacked insoles turned together by 2.5 deg/s and slid 5 mm/s on the bin floor, a solver
artefact: nothing pushes them) and far below any real motion here: a part on the chutes
accelerates, one reaching the tray stops within 0.1 s. Bullet decides the rest: a part in the
same simulation island as a moving body (touching it, or with overlapping bounding boxes: the
arm, a held part, a part still sliding) is kept awake, and any contact with an active body wakes
it again, as at the start of a run when the cup touches the settled pile.

Parts at rest in a `hold_in` station (the origin bin) go further: they become fixed bodies until
the tool or what it holds comes near them (`Scene.wake_near`). Why: Bullet wakes a whole island,
so each pick woke the whole pile of insoles, and an awake pile of 10 (16 convex pieces each)
costs ~4 ms a physics step against ~0.2 ms (docs/simcell.md, sessions 10 and 11); the pile's
parts that the tool does not come near only lay still under the pick, and now they lie still as
fixed bodies. What the tool comes within `wake_margin_mm` of (pybullet's closest points, looked
at 50 times a second; Bullet itself wakes whatever overlaps a moving body's bounding box grown by
20 mm, and an insole's box is most of the bin) is a free body again, and so is every part resting
on it, at once: the cup touches and lifts free parts, and a part left lying on a lifted one falls.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Any

import pybullet as p
from pydantic import BaseModel, ConfigDict, Field


class RestCfg(BaseModel):
    """`world: scene: rest:` in the cell config."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = True
    window_s: float = Field(1.0, gt=0, le=10, description="how long a part must have stayed put")
    max_move_mm: float = Field(6.0, gt=0, le=20)
    max_turn_deg: float = Field(3.0, gt=0, le=20)
    check_hz: float = Field(10.0, gt=0, le=250, description="how often the parts are looked at")
    freeze_in: list[str] = Field(
        default_factory=lambda: ["destination_bin", "reject_bin"],
        description="stations whose parts are done: a part that comes to rest in one becomes a "
                    "fixed body (a part put down on it later lands on a rigid pile; the suction "
                    "cup sealing on it makes it a free body again)")
    hold_in: list[str] = Field(
        default_factory=lambda: ["origin_bin"],
        description="stations whose parts at rest become fixed bodies until the tool or a part "
                    "it holds comes within wake_margin_mm of them: then they, and the parts "
                    "resting on them, are free bodies again")
    wake_margin_mm: float = Field(
        15.0, ge=0, le=300,
        description="how near the tool or a part it holds wakes a pinned part (closest points; "
                    "between two checks at 50 Hz a lifted part moves 2-5 mm, the tool 20 mm at 1 m/s "
                    "in transits above the pile)")
    wake_check_hz: float = Field(50.0, gt=0, le=250, description="how often the tool is looked at")


def _turn_deg(q0: tuple, q1: tuple) -> float:
    """Angle (deg) of the rotation between two unit quaternions."""
    dot = abs(sum(a * b for a, b in zip(q0, q1)))
    return math.degrees(2.0 * math.acos(min(1.0, dot)))


class RestDetector:
    """A world monitor (runs after physics steps) that sends resting parts to sleep.

    `bodies()` returns the body ids to watch (the scene's parts); `held()` the ones the tool
    holds (never put to sleep: they move with the arm).

    A part counts as resting when, for every pose in the last `window_s`, it is now no further
    from it than `floor + rate * age` (rate = max_move_mm / window_s, floor 0.5 mm; the same for
    the angle): creep and contact jitter pass, a part that has just started to tip or slide does
    not (it moved more in the last tenth of a second than that rate allows). All resting parts
    are sent to sleep in the same step: a pile is one simulation island, and bullet sleeps an
    island only when all of its members want to."""

    FLOOR_MM, FLOOR_DEG = 0.5, 0.5

    def __init__(self, client: int, cfg: RestCfg, physics_hz: float, bodies, held,
                 sink=None, freeze=None, hold=None, pin=None, wake=None, near=None) -> None:
        self.client, self.cfg = client, cfg
        # sink(position) -> True inside a `freeze_in` station; freeze(body) makes it a fixed body
        self._sink, self._freeze = sink, freeze
        # hold(position) -> True inside a `hold_in` station; pin(body) makes it a fixed body that
        # the tool wakes; wake() frees the pinned parts near the tool; near(body) -> True when a
        # free part is near the tool (not pinned then: it would be woken again at once)
        self._hold, self._pin, self._wake, self._near = hold, pin, wake, near
        self.every_wake = max(1, int(round(physics_hz / cfg.wake_check_hz)))
        self.every = max(1, int(round(physics_hz / cfg.check_hz)))
        self.dt_check = self.every / physics_hz
        self.samples = max(2, int(round(cfg.window_s / self.dt_check)) + 1)
        self._bodies, self._held = bodies, held
        self._sub = 0
        self._history: dict[int, deque] = {}
        self.slept = 0          # how many times a part was sent to sleep (for benches and tests)
        self.frozen = 0         # how many resting parts were made fixed (`freeze_in`)
        self.pinned = 0         # how many resting parts were made fixed until woken (`hold_in`)

    def _resting(self, hist: deque) -> bool:
        pos, orn = hist[-1]
        n = len(hist)
        move_rate = self.cfg.max_move_mm / 1e3 / self.cfg.window_s
        turn_rate = self.cfg.max_turn_deg / self.cfg.window_s
        for k, (p0, q0) in enumerate(hist):
            age = (n - 1 - k) * self.dt_check
            if math.dist(pos, p0) > self.FLOOR_MM / 1e3 + move_rate * age:
                return False
            if _turn_deg(orn, q0) > self.FLOOR_DEG + turn_rate * age:
                return False
        return True

    def __call__(self, world: Any, dt: float) -> None:
        self._sub += 1
        if self._wake is not None and self._sub % self.every_wake == 0:
            self._wake()
        if self._sub % self.every:
            return
        cid, held = self.client, self._held()
        resting, sunk, pinned = [], [], []
        for body in self._bodies():
            if body in held:
                self._history.pop(body, None)
                continue
            pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            hist = self._history.setdefault(body, deque(maxlen=self.samples))
            hist.append((pos, orn))
            if len(hist) < self.samples:
                continue
            if self._sink is not None and self._sink(pos):
                # done with: resting (awake or asleep) -> a fixed body from now on
                if self._resting(hist):
                    sunk.append(body)
                continue
            if self._hold is not None and self._hold(pos) and self._resting(hist):
                if not self._near(body):
                    pinned.append(body)
                    continue
                # near the tool: it only sleeps, as anywhere else
            lin, ang = p.getBaseVelocity(body, physicsClientId=cid)
            if (any(lin) or any(ang)) and self._resting(hist):
                resting.append(body)   # awake (bullet zeroes a sleeping body's velocity)
        for body in resting:
            p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_SLEEP,
                             physicsClientId=cid)
        self.slept += len(resting)
        for body in sunk:
            self._history.pop(body, None)
            self._freeze(body)
        self.frozen += len(sunk)
        for body in pinned:
            self._history.pop(body, None)
            self._pin(body)
        self.pinned += len(pinned)

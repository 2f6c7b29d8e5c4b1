"""Simulated wrist force/torque sensor (ATI Gamma-like) on the arm's `ft_joint`.

The physical signal is pybullet's joint reaction at the fixed joint between flange and sensor
body (`enableJointForceTorqueSensor`). Nothing is subtracted: the tool's weight, a held part's
weight (with its powder) and inertial loads are in the reading, as on a real sensor.

Sign convention (tool frame, +z out of the flange): the reading is the load the tool puts on the
sensor, i.e. minus pybullet's reaction on the child. A hanging tool reads +m*g along the axis
that points down; pressing the cup onto a surface makes Fz go negative.

Signal chain per physics step: reaction -> first-order low-pass (the sensor's own filter) ->
+ slow bias drift (Gaussian random walk) + white Gaussian noise -> buffered with its stamp
(computed lazily when read, bit-identical to doing it every step: see WristSensor).
`tare()` stores the current mean as the zero. Faults (world.faults): `ft_dropout` (True: no new
samples; `wrench()` raises DeviceTimeout once the latest sample is older than 50 ms),
`ft_offset` (6-vector added, e.g. a knocked sensor).
"""
from __future__ import annotations

import math
import threading
from collections import deque

import numpy as np
import pybullet as p
from pydantic import Field

from drivers.errors import DeviceTimeout
from drivers.interfaces import DeviceOptions, ForceTorque
from drivers.types import Wrench

from ..world import SimWorld, world_from_resources


class WristSensor:
    """The sensor model, shared by the F/T adapter and the arm's force loops (one per world).

    Evaluated lazily: each physics step only records pybullet's joint reaction and the fault
    state (a few microseconds); the filter, the drift random walk, the white noise and the buffer
    are computed for all pending steps when something reads the sensor (`latest`,
    `latest_stamp`, `buffer`, `filtered`, `bias`), with one random draw of (steps x 12) normals.
    The draws are the same numbers in the same order as one-step-at-a-time sampling (walk 6,
    noise 6 per step), and the recursions run in the same order, so the samples are bit-identical
    to sampling every step (tests/test_sim_devices.py checks it); only the Python cost per
    physics step goes (~25 us -> ~3 us)."""

    BUFFER_S = 2.0

    def __init__(self, world: SimWorld):
        self.world = world
        n = world.config.noise
        self.rng = world.child_rng("ft")
        self.sigma = np.array([n.ft_force_sigma] * 3 + [n.ft_torque_sigma] * 3)
        self.walk = np.array([n.ft_bias_walk_force] * 3 + [n.ft_bias_walk_torque] * 3)
        self.alpha = 1.0 - math.exp(-2 * math.pi * n.ft_filter_hz * world.dt_phys)
        self._walk_l, self._sigma_l = self.walk.tolist(), self.sigma.tolist()
        self._bias = np.zeros(6)
        self._filtered: np.ndarray | None = None
        self._latest = np.zeros(6)  # noisy sample, untared
        self._latest_stamp = -1.0
        self._buffer: deque[tuple[float, np.ndarray]] = deque(
            maxlen=int(self.BUFFER_S * world.physics_hz))
        # physics steps not yet turned into samples: (time, dt, reaction, offset, dropout)
        self._pending: list[tuple[float, float, tuple, object, bool]] = []
        self._lock = threading.Lock()  # HIL emulators read from their server threads
        world.add_monitor(self._sample)

    def true_wrench(self) -> np.ndarray:
        """Noise-free load on the sensor, tool frame (ground truth, for tests and the arm's
        safety monitor)."""
        raw = p.getJointState(self.world.arm_body, self.world.ft_joint,
                              physicsClientId=self.world.client)[2]
        return -np.asarray(raw, dtype=float)

    def _sample(self, world: SimWorld, dt: float) -> None:
        """Per physics step: record the reaction (and the faults as they are now)."""
        faults = world.faults
        self._pending.append((world.time, dt,
                              p.getJointState(world.arm_body, world.ft_joint,
                                              physicsClientId=world.client)[2],
                              faults.get("ft_offset"), bool(faults.get("ft_dropout"))))
        if len(self._pending) >= 250:  # bound the backlog when nobody reads for a while
            self._flush()

    def _flush(self) -> None:
        """Turn the pending steps into samples. Plain floats, component by component: each
        value goes through the same IEEE operations in the same order as the numpy form of one
        step at a time (bias_i = bias_{i-1} + (walk sqrt(dt)) n_i, f_i = f + alpha (x_i - f),
        sample = (f_i + bias_i) + sigma n'_i (+ offset)), so the samples are bit-identical
        (tests/test_sim_devices.py); the arm's force loops read the sensor every control cycle,
        so a flush mostly covers one or two steps and numpy's per-call cost on 6-vectors was
        most of it."""
        with self._lock:
            pending = self._pending
            if not pending:
                return
            self._pending = []
            k = len(pending)
            draws = self.rng.standard_normal((k, 12)).tolist()  # = k x (walk 6, noise 6), same stream
            walk, sigma, alpha = self._walk_l, self._sigma_l, self.alpha
            b0, b1, b2, b3, b4, b5 = self._bias.tolist()
            f = None if self._filtered is None else self._filtered.tolist()
            buf = self._buffer
            latest = None
            sqrt_dt, last_dt = 0.0, None
            for (t, dt, raw, offset, dropout), d in zip(pending, draws):
                if dt != last_dt:
                    sqrt_dt, last_dt = math.sqrt(dt), dt
                b0 += walk[0] * sqrt_dt * d[0]
                b1 += walk[1] * sqrt_dt * d[1]
                b2 += walk[2] * sqrt_dt * d[2]
                b3 += walk[3] * sqrt_dt * d[3]
                b4 += walk[4] * sqrt_dt * d[4]
                b5 += walk[5] * sqrt_dt * d[5]
                x = [-v for v in raw]
                if f is None:
                    f = x
                else:
                    f = [fj + alpha * (xj - fj) for fj, xj in zip(f, x)]
                noisy = [f[0] + b0 + sigma[0] * d[6], f[1] + b1 + sigma[1] * d[7],
                         f[2] + b2 + sigma[2] * d[8], f[3] + b3 + sigma[3] * d[9],
                         f[4] + b4 + sigma[4] * d[10], f[5] + b5 + sigma[5] * d[11]]
                if offset is not None:
                    noisy = [a + float(o) for a, o in zip(noisy, offset)]
                if dropout:
                    continue
                latest = np.array(noisy)
                buf.append((t, latest))
                self._latest_stamp = t
            if latest is not None:
                self._latest = latest
            self._filtered = np.array(f, dtype=float)
            self._bias = np.array((b0, b1, b2, b3, b4, b5))

    # what readers see: always up to the last physics step
    @property
    def latest(self) -> np.ndarray:
        self._flush()
        return self._latest

    @property
    def latest_stamp(self) -> float:
        self._flush()
        return self._latest_stamp

    @property
    def buffer(self) -> deque:
        self._flush()
        return self._buffer

    @property
    def filtered(self) -> np.ndarray | None:
        self._flush()
        return self._filtered

    @property
    def bias(self) -> np.ndarray:
        self._flush()
        return self._bias

    def world_force(self, sample: np.ndarray) -> np.ndarray:
        """A sample's force rotated into the world frame (using the measured flange pose)."""
        R = self.world.tcp_pose()[:3, :3]
        return R @ sample[:3]


def wrist_sensor(world: SimWorld) -> WristSensor:
    sensor = getattr(world, "_wrist_sensor", None)
    if sensor is None:
        sensor = WristSensor(world)
        world._wrist_sensor = sensor
    return sensor


class SimForceTorque(ForceTorque):
    """`sim.ft`: the wrist sensor as the ForceTorque interface (tared samples, tool frame)."""

    class Options(DeviceOptions):
        tare_samples: int = Field(25, ge=1, le=1000)  # samples averaged by tare()
        max_age_s: float = Field(0.05, gt=0)  # older latest sample = sensor timeout

    def __init__(self, name: str, options: "SimForceTorque.Options", resources):
        super().__init__(name)
        self.options = options
        self.world = world_from_resources(resources)
        self.sensor = wrist_sensor(self.world)
        self.zero = np.zeros(6)

    def connect(self) -> None:
        self.connected = True

    def _check(self) -> None:
        if self.world.time - self.sensor.latest_stamp > self.options.max_age_s:
            raise DeviceTimeout(f"no F/T sample for {self.world.time - self.sensor.latest_stamp:.3f} s",
                                device=self.name)

    def wrench(self) -> Wrench:
        self._check()
        return Wrench.from_array(self.sensor.latest - self.zero, stamp=self.sensor.latest_stamp)

    def samples_since(self, t: float) -> list[Wrench]:
        return [Wrench.from_array(s - self.zero, stamp=ts) for ts, s in self.sensor.buffer if ts > t]

    def tare(self) -> None:
        self._check()
        recent = list(self.sensor.buffer)[-self.options.tare_samples:]
        self.zero = np.mean([s for _, s in recent], axis=0)

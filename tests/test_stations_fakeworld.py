"""Not tests: a minimal stand-in for sim_drivers.world.SimWorld (client, rng, controllers, time) used by the
scene/camera/powder tests so they do not depend on the arm model."""
from __future__ import annotations

import zlib

import numpy as np
import pybullet as p


class FakeWorld:
    def __init__(self, seed: int = 0, physics_hz: float = 240.0):
        self.client = p.connect(p.DIRECT)
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.dt_phys = 1.0 / physics_hz
        self.time = 0.0
        self.substeps = 0
        self.bodies: dict = {}
        self.attached: dict = {}
        self.faults: dict = {}
        self.scene = None
        self.stations: dict = {}
        self._controllers: list = []
        self._monitors: list = []
        p.setGravity(0, 0, -9.81, physicsClientId=self.client)
        p.setPhysicsEngineParameter(fixedTimeStep=self.dt_phys, numSolverIterations=50,
                                    deterministicOverlappingPairs=1, physicsClientId=self.client)

    def child_rng(self, name: str) -> np.random.Generator:
        return np.random.default_rng([self.seed, zlib.crc32(name.encode())])

    def add_controller(self, fn) -> None:
        self._controllers.append(fn)

    def add_monitor(self, fn) -> None:
        self._monitors.append(fn)

    def remove_controller(self, fn) -> None:
        for lst in (self._controllers, self._monitors):
            if fn in lst:
                lst.remove(fn)

    def substep(self) -> None:
        for fn in list(self._controllers):
            fn(self, self.dt_phys)
        p.stepSimulation(physicsClientId=self.client)
        self.substeps += 1
        self.time = self.substeps * self.dt_phys
        for fn in list(self._monitors):
            fn(self, self.dt_phys)

    def run(self, seconds: float) -> None:
        for _ in range(int(round(seconds / self.dt_phys))):
            self.substep()

    def close(self) -> None:
        p.disconnect(self.client)

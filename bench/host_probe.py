"""How fast this host runs right now: a fixed physics and Python workload, timed.

Why: on this shared 2-core host the same decaking job ran at 7.5x and at 12.4x real time within
one session (session 11), so a real-time factor says little without the host's speed in the same
minutes. `probe()` times (1) 600 steps of a fixed pybullet scene (a stack of 27 boxes settling on
a plane, 50 solver iterations, its own DIRECT client) and (2) 100 000 rounds of small numpy and
Python work, the two halves of the job's cost. The decaking benches print it before and after a
run; factors from runs whose probes differ are not comparable.

    python bench/host_probe.py          # prints the probe, three times
"""
from __future__ import annotations

import time

import numpy as np
import pybullet as p


def _physics_ms() -> float:
    cid = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=1 / 250, numSolverIterations=50,
                                    deterministicOverlappingPairs=1, physicsClientId=cid)
        p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid),
                          physicsClientId=cid)
        box = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.02, 0.02, 0.02], physicsClientId=cid)
        for i in range(27):
            x, y, z = i % 3, (i // 3) % 3, i // 9
            p.createMultiBody(0.05, box, basePosition=[0.041 * x, 0.041 * y, 0.021 + 0.041 * z],
                              physicsClientId=cid)
        t = time.perf_counter()
        for _ in range(600):
            p.stepSimulation(physicsClientId=cid)
        return (time.perf_counter() - t) * 1e3
    finally:
        p.disconnect(cid)


def _python_ms() -> float:
    a, b = np.eye(4), np.arange(16.0).reshape(4, 4)
    t = time.perf_counter()
    acc = 0.0
    for i in range(100000):
        c = a @ b
        acc += float(c[0, 3]) + i * 1e-9
    return (time.perf_counter() - t) * 1e3


def probe() -> dict[str, float]:
    """{'physics_ms': ..., 'python_ms': ...} for the fixed workloads (lower is faster)."""
    return {"physics_ms": round(_physics_ms(), 1), "python_ms": round(_python_ms(), 1)}


if __name__ == "__main__":
    for _ in range(3):
        print(probe())

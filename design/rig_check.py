"""Static checks of the grasp rig's collision model (no dynamics): does the pad fit where it was
designed to fit?

`seat_gaps`: the part at its planned pose, the palm at the planned grasp, both slides at a
closure q; the smallest signed distance between part and fingers that pybullet reports
(< 0: overlap). The designed closure q_d puts the pads' back faces at the planned width, where
an exact model touches with zero gap. A collision model that overlaps the part before q_d
stops the fingers early and off their seat.

    .venv/bin/python -m design.rig_check [--config design/configs/cube.yaml]
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import pybullet as pb

from . import config, grasp_test as gt, pipeline
from .parts import MM


def designed_closure(res, pose: int = 0) -> float:
    """Slide travel [m] at which the pads' back faces are at the planned width."""
    pair = res.poses[pose].kept[res.best.choice[pose]]
    return res.cfg.gripper.opening_mm * MM / 2 - pair.width / 2


def seat_gaps(plan: gt.Plan, rig: gt.RigSpec, closures: list[float]) -> list[float]:
    """The part-finger gap [m] at each slide closure [m] (part and palm as planned)."""
    sim = gt.Sim(plan, rig)
    try:
        sim.place_part(0.0, np.zeros(3))
        pb.resetBasePositionAndOrientation(
            sim.gripper, (plan.centre + [0, 0, rig.palm_height]).tolist(), sim.palm_orn,
            physicsClientId=sim.cid)
        out = []
        for q in closures:
            sim.set_closure(q)
            out.append(sim.finger_gap())
        return out
    finally:
        sim.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="design/configs/cube.yaml")
    ap.add_argument("--methods", default="planes,octree")
    args = ap.parse_args(argv)
    cfg = config.load(args.config)
    cfg.output.renders = False
    res = pipeline.run(cfg, write=False)
    qd = designed_closure(res)
    offsets = [-0.5, -0.2, -0.1, 0.0, 0.1]
    print(f"designed closure {qd * 1e3:.2f} mm; gap [mm] at q_d + offset [mm], margin 0.01 mm")
    print(f"{'fingers':8s} {'model':8s} " + " ".join(f"{o:+7.1f}" for o in offsets))
    for flat in (True, False):
        plan = gt.plan_from_result(res, 0, flat)
        for method in args.methods.split(","):
            g = seat_gaps(plan, gt.RigSpec(margin=1e-5, collision=method),
                          [qd + o * MM for o in offsets])
            print(f"{'flat' if flat else 'fcso':8s} {method:8s} "
                  + " ".join(f"{x * 1e3:+7.3f}" for x in g))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Flip success rate of the passive flipping station (thesis Fig 3.6).

Drops an insole at the station's drop pose many times with seeded perturbations (position, yaw,
tilt, release speed, friction), runs physics until it comes to rest, and counts a success when the
part rests in the pick-up tray upside down (part z axis pointing down).

    .venv/bin/python bench/flip.py                 # 40 trials, merges flip_* keys into simcell.json
    .venv/bin/python bench/flip.py --trials 100 --seed 3

The flipper is the one of the cell config (`--cell`, default cells/sim.yaml: its world scene's
`flipper` entry), `--cell none` for the station's defaults. Besides the flip rate:
`flip_clear_of_chute_rate`, the share of drops after which the whole part (its centre of mass
half an insole, 125 mm, or more beyond the upper chute's end) rests where the camera sees it.

Writes `flip_success_rate` (and details) into bench/results/simcell.json, keeping other keys.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pybullet as p

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from drivers.types import Pose  # noqa: E402
from sim_drivers import stations as st  # noqa: E402
from sim_drivers.rest import RestCfg, RestDetector  # noqa: E402
from sim_drivers.scene import part_body  # noqa: E402


def flip_trial(seed: int, prm: st.FlipperParams | None = None, part: str = "insole",
               mass_kg: float | None = 0.048, perturb: bool = True, max_s: float = 6.0,
               physics_hz: float = 240.0, rest: bool = True) -> dict:
    """One drop into a fresh flipper in a private DIRECT client. Returns the outcome.
    `rest`: with the decaking cell's rest detector (sim_drivers/rest.py) watching the part, as
    in the cell (a part sliding down the chutes must never be put to sleep)."""
    import workpieces

    prm = prm or st.FlipperParams()
    rng = np.random.default_rng(seed)
    cid = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=1 / physics_hz, numSolverIterations=50,
                                    deterministicOverlappingPairs=1, physicsClientId=cid)
        st.table(cid, Pose((0.0, 0.0, 0.0)))
        if perturb:
            prm = replace(prm, friction=float(prm.friction * rng.uniform(0.8, 1.2)))
        info = st.flipping_station(cid, Pose((0.0, 0.0, 0.0)), prm)
        model = workpieces.get(part)
        drop = info.poses["drop"]
        au = math.radians(prm.upper_angle_deg)
        dx, dy, dyaw, droll, dpitch = ((rng.uniform(-0.02, 0.02), rng.uniform(-0.012, 0.012),
                                        math.radians(rng.uniform(-8, 8)), math.radians(rng.uniform(-4, 4)),
                                        math.radians(rng.uniform(-4, 4))) if perturb else (0, 0, 0, 0, 0))
        # the part's long axis along the chute, centred at the drop point, top side up. A suction
        # cup releases it anywhere between level (tool straight down) and parallel to the chute,
        # toe or heel first (perception does not tell them apart reliably).
        pitch = rng.uniform(0.0, au) if perturb else au
        yaw = (math.pi if (perturb and rng.random() < 0.5) else 0.0) + dyaw
        c = np.asarray(drop.position) + [dx, dy, 0.0]
        # station yaw is 0 here; pitch about the chute's cross axis tilts the part down-slope
        rot = Pose.from_xyz_rpy(0, 0, 0, droll, pitch + dpitch, 0).as_matrix() @ \
            Pose.from_xyz_rpy(0, 0, 0, 0, 0, yaw).as_matrix()
        rot[:3, 3] = c
        pose = Pose.from_matrix(rot)
        if perturb and mass_kg is not None:
            # after brushing side one a caked insole weighs between its clean and caked mass
            mass_kg = float(mass_kg * rng.uniform(0.7, 1.05))
        body = part_body(cid, model, pose, mass=mass_kg, friction=0.5)
        if perturb:
            v0 = rng.uniform(0.0, 0.15)
            p.resetBaseVelocity(body, [v0 * math.cos(au), 0, -v0 * math.sin(au)], [0, 0, 0],
                                physicsClientId=cid)
        n = int(max_s * physics_hz)
        rest_t = None
        detector = (RestDetector(cid, RestCfg(), physics_hz, lambda: [body], dict) if rest
                    else None)
        for i in range(n):
            p.stepSimulation(physicsClientId=cid)
            if detector is not None:
                detector(None, 1 / physics_hz)
            if i % 24 == 23 and i > physics_hz * 0.5:
                lv, av = p.getBaseVelocity(body, physicsClientId=cid)
                if np.linalg.norm(lv) < 0.005 and np.linalg.norm(av) < 0.05:
                    rest_t = (i + 1) / physics_hz
                    break
        pos, q = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        zaxis = np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)[:, 2]
        in_tray = info.regions["area"].contains(pos, margin=0.01)
        flipped = bool(zaxis[2] < -0.8)
        through = through_wall(cid, body, info)
        return {"seed": seed, "success": bool(in_tray and flipped and not through["through_wall"]),
                "in_tray": bool(in_tray), **through,
                "release_pitch_deg": math.degrees(pitch), "heel_first": bool(abs(yaw) > math.pi / 2),
                "mass_kg": mass_kg,
                "flipped": flipped, "z_axis_z": float(zaxis[2]), "rest_time_s": rest_t,
                "final_position": [float(v) for v in pos]}
    finally:
        p.disconnect(cid)


def through_wall(cid: int, body: int, info: st.StationInfo, depth_m: float = 0.003) -> dict:
    """Whether the resting part is stuck in the station's walls or plates (a fast part can tunnel
    into a thin box in one physics step): the deepest penetration of any station body. A part
    that went right through a side wall ends outside the tray (`in_tray` is False then)."""
    deepest = 0.0
    for sb in info.bodies:
        for c in p.getClosestPoints(body, sb, 0.0, physicsClientId=cid):
            deepest = min(deepest, c[8])
    return {"through_wall": bool(deepest < -depth_m), "penetration_mm": round(-deepest * 1000, 1)}


def _rate(rs: list[dict]) -> float | None:
    return sum(r["success"] for r in rs) / len(rs) if rs else None


def run(trials: int, seed: int, prm: st.FlipperParams | None = None) -> dict:
    t0 = time.perf_counter()
    res = [flip_trial(seed * 100_000 + i, prm) for i in range(trials)]
    wall = time.perf_counter() - t0
    ok = sum(r["success"] for r in res)
    rest = [r["rest_time_s"] for r in res if r["rest_time_s"] is not None]
    prm = prm or st.FlipperParams()
    # station frame: the upper chute covers x from its top end (-upper_length cos) to the lip (0);
    # the tray runs from under it towards -x to the end stop
    chute_end = -prm.upper_length * math.cos(math.radians(prm.upper_angle_deg))
    stop = prm.mouth_gap - prm.lower_length * math.cos(math.radians(prm.lower_angle_deg)) - prm.tray_length
    xs = [r["final_position"][0] for r in res if r["success"]]
    return {
        "flip_success_rate": ok / trials,
        "flip_trials": trials,
        "flip_seed": seed,
        "flip_in_tray_rate": sum(r["in_tray"] for r in res) / trials,
        "flip_flipped_rate": sum(r["flipped"] for r in res) / trials,
        "flip_through_wall_rate": sum(r["through_wall"] for r in res) / trials,
        "flip_time_to_rest_mean_s": float(np.mean(rest)) if rest else None,
        "flip_clear_of_chute_rate": sum(r["success"] and r["final_position"][0] < chute_end - 0.125
                                        for r in res) / trials,
        "flip_rest_from_end_stop_median_m": float(np.median(np.asarray(xs) - stop)) if xs else None,
        "flip_params": {k: getattr(prm, k) for k in prm.__dataclass_fields__},
        "flip_wall_s": wall,
        "flip_success_rate_toe_first": _rate([r for r in res if not r["heel_first"]]),
        "flip_success_rate_heel_first": _rate([r for r in res if r["heel_first"]]),
        "flip_success_rate_release_level_half": _rate([r for r in res if r["release_pitch_deg"] < prm.upper_angle_deg / 2]),
        "flip_failures": [r for r in res if not r["success"]][:10],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cell", default=str(ROOT / "cells" / "sim.yaml"),
                    help="cell config whose flipper to drop into ('none': the station's defaults)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "simcell.json"),
                    help="figures file to merge the flip_* keys into (other keys are kept)")
    a = ap.parse_args(argv)
    prm = None
    if a.cell != "none":
        import yaml
        from sim_drivers.scene import FlipperCfg
        entry = yaml.safe_load(Path(a.cell).read_text())["world"]["scene"]["stations"]["flipper"]
        prm = FlipperCfg(**entry).params()
    figs = run(a.trials, a.seed, prm)
    cell = Path(a.cell).resolve() if a.cell != "none" else None
    figs["flip_cell"] = ("none" if cell is None else
                         str(cell.relative_to(ROOT)) if cell.is_relative_to(ROOT) else str(cell))
    figs["flip_command"] = "nice -n 10 .venv/bin/python bench/flip.py " + " ".join(argv or sys.argv[1:])
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    data = json.loads(out.read_text()) if out.exists() else {}
    data.update(figs)
    out.write_text(json.dumps(data, indent=1))
    # our own copy, so the figure survives whoever rewrites simcell.json
    (out.parent / "flip.json").write_text(json.dumps(figs, indent=1))
    print(f"flip_success_rate = {figs['flip_success_rate']:.3f} over {a.trials} drops "
          f"(in tray {figs['flip_in_tray_rate']:.2f}, flipped {figs['flip_flipped_rate']:.2f}, "
          f"whole part clear of the upper chute {figs['flip_clear_of_chute_rate']:.2f}, "
          f"rest after {figs['flip_time_to_rest_mean_s']} s; wall {figs['flip_wall_s']:.1f} s) -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

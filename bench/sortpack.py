"""Sort-and-pack benchmark: thesis chapter 6 (section 6.3) reproduced in simulation.

    nice -n 10 .venv/bin/python bench/sortpack.py [--trials 100] [--seed 0] [--quick]

Writes bench/results/sortpack.json. Measures:
1. Library generation (1095 patterns, thesis defaults): time, min dispersion.
2. Identification of every library pattern from a simulated imprint (random in-sensor shift and
   rotation, sensor noise), and of 30 random patterns all grasped at the same place (6.3.2).
3. Refinement accuracy for known in-hand Y offsets -3..3 mm (Table 6.3).
4. Insertion success with and without refinement, `trials` per hole: the gripper is perturbed
   by X, Y in [-2.5, 2.5] mm and theta_z in [-3, 3] deg; two pybullet finger boxes close on the
   30.2 mm cube resting on the table (the cube slides and turns until flush with the pads), the
   in-hand pose that physics produced is read back, the tactile imprint of the cube's pattern is
   rendered from it and identified + refined, then the cube, held through a force-limited
   constraint (the compliance of grasp and arm), descends with a force guard into a shadow-box
   hole (31.6 mm and 30.7 mm, no chamfer) placed with or without the Y_ref correction.
   This is our own pybullet rig (finger boxes + cube + box with a hole), not the full cell: the
   shared scene with shadow boxes had not landed when this was written (docs/sortpack.md).
5. Identify + refine time per imprint (mask -> id -> registration), on this machine.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.types import Pose  # noqa: E402
from tactile import gelsight_sim as gs  # noqa: E402
from tactile.augment import Placement, placement  # noqa: E402
from tactile.identify import Identifier, imprint_mask  # noqa: E402
from tactile.patterns import PatternLibrary, PatternParams, generate  # noqa: E402
from tactile.refine import part_in_gripper, refine  # noqa: E402

CUBE = 0.0302
PAD_BELOW_TOP = 0.004     # the pad centre is 4 mm below the cube's top edge (grasp height)
PENETRATION_MM = 0.4
SS = 4                    # depth-map supersampling for the synthetic imprints


# --- geometry shared with the behaviours -----------------------------------------------------------
def cube_mesh():
    import trimesh

    m = trimesh.creation.box((CUBE,) * 3)
    m.apply_translation((0, 0, CUBE / 2))
    return m


def sensor_in_gripper(object_width: float, penetration_mm: float = PENETRATION_MM) -> Pose:
    """Sensor frame in the gripper frame: the gel of the -x_G finger, its undeformed surface
    `penetration` behind the object's face; x_s = y_G, y_s = z_G, z_s = x_G."""
    r = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=float)
    m = np.eye(4)
    m[:3, :3] = r
    m[:3, 3] = (-object_width / 2 - penetration_mm * 1e-3, 0.0, 0.0)
    return Pose.from_matrix(m)


def imprint_in_sensor(t_gp: np.ndarray, pl: Placement, sensor: Pose, size_mm: float = 5.0
                      ) -> tuple[tuple[float, float], float, float]:
    """Where the pattern appears on the sensor for a part at pose `t_gp` (gripper <- part):
    (centre x_s, y_s mm), in-plane angle (rad), and the face's top edge y_s (mm)."""
    t_sg = np.linalg.inv(sensor.as_matrix())
    pm = pl.matrix()
    c_part = pm @ np.array([size_mm / 2, size_mm / 2, 0.0, 1.0])
    c_s = t_sg @ t_gp @ c_part
    u_s = t_sg[:3, :3] @ t_gp[:3, :3] @ np.asarray(pl.u)
    top_part = pm @ np.array([size_mm / 2, -1.0, 0.0, 1.0])   # 1 mm above the grid square
    top_s = t_sg @ t_gp @ top_part
    return (c_s[0] * 1e3, c_s[1] * 1e3), math.atan2(u_s[1], u_s[0]), top_s[1] * 1e3


def capture(lib: PatternLibrary, pid: int, centre_mm, angle, top_mm, rng, pen=PENETRATION_MM):
    d = gs.pattern_face_depth(lib.triangles_mm(pid), centre_mm, angle, top_mm,
                              shape=(gs.HEIGHT_PX * SS, gs.WIDTH_PX * SS),
                              mm_per_pixel=gs.MM_PER_PIXEL / SS)
    return gs.simulate_capture(d, rng, penetration_mm=pen, supersample=SS)


def gripper_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    """World <- gripper for a top-down grasp: z_G down, x_G = (cos yaw, sin yaw, 0)."""
    xg = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    zg = np.array([0.0, 0.0, -1.0])
    yg = np.cross(zg, xg)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = xg, yg, zg, (x, y, z)
    return m


# --- pybullet rig -----------------------------------------------------------------------------------
class Rig:
    """Table, the cube, two finger boxes and a shadow box with a square hole (own DIRECT client)."""

    def __init__(self, physics_hz: float = 500.0, friction_table: float = 0.4,
                 friction_finger: float = 1.0, grip_force: float = 185.0):
        import pybullet as p

        self.p = p
        self.cid = p.connect(p.DIRECT)
        self.dt = 1.0 / physics_hz
        p.setPhysicsEngineParameter(fixedTimeStep=self.dt, numSolverIterations=80,
                                    deterministicOverlappingPairs=1, physicsClientId=self.cid)
        p.setGravity(0, 0, -9.81, physicsClientId=self.cid)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=self.cid)
        self.table = p.createMultiBody(0, plane, physicsClientId=self.cid)
        p.changeDynamics(self.table, -1, lateralFriction=friction_table, physicsClientId=self.cid)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[CUBE / 2] * 3, physicsClientId=self.cid)
        # PA12 ~1.0 g/cm^3: 27.5 cm^3 -> 28 g
        self.cube = p.createMultiBody(0.028, col, basePosition=(0, 0, CUBE / 2),
                                      physicsClientId=self.cid)
        p.changeDynamics(self.cube, -1, lateralFriction=friction_table, physicsClientId=self.cid)
        self.friction_finger = friction_finger
        self.grip_force = grip_force
        self.squeeze = 0.0001  # pads pressed 0.1 mm into the part's faces (rubber/gel compliance)
        self.box_bodies: list[int] = []
        self.hole: float | None = None

    def close(self) -> None:
        self.p.disconnect(self.cid)

    def _step(self, n: int) -> None:
        for _ in range(n):
            self.p.stepSimulation(physicsClientId=self.cid)

    # grasp ------------------------------------------------------------------------------------
    def grasp(self, dx: float, dy: float, dyaw: float) -> np.ndarray:
        """Close two fingers on the cube (resting at the origin, yaw 0) with the gripper perturbed
        by (dx, dy, dyaw). Returns gripper <- cube (4x4) once the grasp has settled."""
        p, cid = self.p, self.cid
        p.resetBasePositionAndOrientation(self.cube, (0, 0, CUBE / 2), (0, 0, 0, 1),
                                          physicsClientId=cid)
        p.resetBaseVelocity(self.cube, (0, 0, 0), (0, 0, 0), physicsClientId=cid)
        z_pad = CUBE - PAD_BELOW_TOP
        t_wg = gripper_matrix(dx, dy, z_pad, dyaw)
        half = [0.004, 0.010, 0.0075]   # pad: 8 mm thick, 20 x 15 mm face (the Mini's gel)
        fingers, cons = [], []
        open_half = 0.022
        orn = Pose.from_matrix(t_wg).quaternion
        for side in (-1, 1):
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
            pos = t_wg @ np.array([side * (open_half + half[0]), 0, 0, 1])
            f = p.createMultiBody(0.05, col, basePosition=pos[:3], baseOrientation=orn,
                                  physicsClientId=cid)
            p.changeDynamics(f, -1, lateralFriction=self.friction_finger, physicsClientId=cid)
            c = p.createConstraint(f, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos[:3],
                                   childFrameOrientation=orn, physicsClientId=cid)
            fingers.append(f)
            cons.append((c, side))
        self._step(20)
        # close at 50 mm/s each side. The Hand-E's fingers are coupled by a rack and pinion, so
        # they stay symmetric about the gripper centre: each finger is position-controlled (stiff
        # constraint) on a common opening that stops when the pads meet the part, and the grip
        # force then only sets the squeeze (`squeeze`, the pads' compliance).
        speed = 0.05
        g = open_half
        settle = int(0.3 / self.dt)
        stalled = 0
        for k in range(int(0.5 / self.dt) + settle):
            touching = [len(p.getContactPoints(f, self.cube, physicsClientId=cid)) > 0
                        for f in fingers]
            if all(touching):
                stalled += 1
            if stalled == 0 or stalled < 5:
                g = max(CUBE / 2 - self.squeeze, g - speed * self.dt)
            for c, side in cons:
                pos = t_wg @ np.array([side * (g + half[0]), 0, 0, 1])
                p.changeConstraint(c, jointChildPivot=pos[:3], jointChildFrameOrientation=orn,
                                   maxForce=self.grip_force, physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            if stalled > settle:
                break
        pos, q = p.getBasePositionAndOrientation(self.cube, physicsClientId=cid)
        t_wc = Pose(pos, q).as_matrix()
        t_wc[:3, 3] -= t_wc[:3, :3] @ np.array([0, 0, CUBE / 2])   # body centre -> part origin
        for c, _ in cons:
            p.removeConstraint(c, physicsClientId=cid)
        for f in fingers:
            p.removeBody(f, physicsClientId=cid)
        return np.linalg.inv(t_wg) @ t_wc

    # shadow box -------------------------------------------------------------------------------
    def build_box(self, hole: float, depth: float = 0.03, wall: float = 0.02,
                  at: tuple[float, float] = (0.2, 0.0), friction: float = 0.4) -> None:
        p, cid = self.p, self.cid
        for b in self.box_bodies:
            p.removeBody(b, physicsClientId=cid)
        self.box_bodies, self.hole, self.box_at, self.box_top = [], hole, at, depth
        h, t = hole / 2, wall
        parts = [((-h - t / 2, 0), (t / 2, h + t)), ((h + t / 2, 0), (t / 2, h + t)),
                 ((0, -h - t / 2), (h, t / 2)), ((0, h + t / 2), (h, t / 2))]
        for (cx, cy), (hx, hy) in parts:
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[hx, hy, depth / 2],
                                         physicsClientId=cid)
            b = p.createMultiBody(0, col, basePosition=(at[0] + cx, at[1] + cy, depth / 2),
                                  physicsClientId=cid)
            p.changeDynamics(b, -1, lateralFriction=friction, physicsClientId=cid)
            self.box_bodies.append(b)

    def insert(self, t_gp_true: np.ndarray, y_ref: float, speed: float = 0.02,
               guard_force: float = 10.0, hold_force: float = 40.0, target_depth: float = 0.015,
               time_limit: float = 3.0) -> dict:
        """Place the gripper so that the cube, were it at (0, y_ref) in the hand, would be centred
        over the hole, yaw aligned; then descend with a force guard. The cube really sits at
        `t_gp_true` in the hand and is held through a constraint limited to `hold_force`."""
        p, cid = self.p, self.cid
        hx, hy = self.box_at
        clearance_z = 0.005
        # commanded gripper: part origin expected at (0, y_ref, z) in the gripper frame
        t_gp_assumed = np.eye(4)
        t_gp_assumed[:3, :3] = np.diag([1.0, -1.0, -1.0])     # part z up = -z_G, x = x_G
        t_gp_assumed[:3, 3] = (0.0, y_ref, CUBE - PAD_BELOW_TOP)
        t_wp_goal = np.eye(4)
        t_wp_goal[:3, 3] = (hx, hy, self.box_top + clearance_z)
        t_wg = t_wp_goal @ np.linalg.inv(t_gp_assumed)
        t_wc = t_wg @ t_gp_true
        centre = t_wc @ np.array([0, 0, CUBE / 2, 1])
        q = Pose.from_matrix(t_wc).quaternion
        p.resetBasePositionAndOrientation(self.cube, centre[:3], q, physicsClientId=cid)
        p.resetBaseVelocity(self.cube, (0, 0, 0), (0, 0, 0), physicsClientId=cid)
        con = p.createConstraint(self.cube, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                 centre[:3], childFrameOrientation=q, physicsClientId=cid)
        start_z = centre[2]
        z_goal = start_z - clearance_z - target_depth
        jam, peak, t = False, 0.0, 0.0
        cmd_z = start_z
        while t < time_limit:
            cmd_z = max(z_goal, cmd_z - speed * self.dt)
            p.changeConstraint(con, jointChildPivot=(centre[0], centre[1], cmd_z),
                               jointChildFrameOrientation=q, maxForce=hold_force,
                               physicsClientId=cid)
            p.stepSimulation(physicsClientId=cid)
            t += self.dt
            f = sum(c[9] for b in self.box_bodies
                    for c in p.getContactPoints(self.cube, b, physicsClientId=cid))
            peak = max(peak, f)
            if f > guard_force:          # force guard: a jam, the arm stops
                jam = True
                break
            z_now = p.getBasePositionAndOrientation(self.cube, physicsClientId=cid)[0][2]
            if cmd_z <= z_goal and abs(z_now - z_goal) < 1e-3:
                break
        z_now = p.getBasePositionAndOrientation(self.cube, physicsClientId=cid)[0][2]
        p.removeConstraint(con, physicsClientId=cid)
        inserted = (start_z - clearance_z - z_now) > target_depth - 0.002
        return {"success": bool(inserted and not jam), "jam": jam, "peak_force_n": peak,
                "depth_mm": (start_z - clearance_z - z_now) * 1e3}


# --- benchmark parts -----------------------------------------------------------------------------
def bench_identification(lib, ident, ids, rng, fixed_grasp=False):
    ref = gs.reference_image()
    ok, losses, margins, times = 0, [], [], []
    for pid in ids:
        if fixed_grasp:
            centre, angle = (0.0, 0.0), 0.0
        else:
            centre = (rng.uniform(-3.0, 3.0), rng.uniform(-0.8, 0.8))
            angle = math.radians(rng.uniform(-3.0, 3.0))
        img, h = capture(lib, int(pid), centre, angle, centre[1] - 3.5, rng)
        t0 = time.perf_counter()
        m = ident.identify(imprint_mask(img, ref))
        times.append(time.perf_counter() - t0)
        ok += m.pattern_id == pid
        losses.append(m.loss)
        margins.append(m.margin)
    return ok, losses, margins, times


def estimate_y_ref(lib, ident, pid, t_gp, pl, width, rng, ref):
    sensor = sensor_in_gripper(width)
    centre, angle, top = imprint_in_sensor(t_gp, pl, sensor)
    img, h = capture(lib, pid, centre, angle, top, rng)
    t0, c0 = time.perf_counter(), time.process_time()
    mask = imprint_mask(img, ref)
    match = ident.identify(mask)
    reg = refine(mask, h, match, lib, gs.MM_PER_PIXEL)
    est = part_in_gripper(reg, pl, sensor)
    return est, match.pattern_id, (time.perf_counter() - t0, time.process_time() - c0)


def nominal_t_gp(y: float, yaw: float = 0.0) -> np.ndarray:
    t = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    t[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ rz
    t[:3, 3] = (0.0, y, CUBE - PAD_BELOW_TOP)
    return t


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=100, help="insertion trials per hole")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="smaller run (CI smoke)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "sortpack.json"))
    ap.add_argument("--cell", action="store_true",
                    help="only run the tree on the full simulated cell (cell_e2e), print, exit")
    ap.add_argument("--cube-mass", type=float, default=0.3, help="cube mass for --cell (kg)")
    ap.add_argument("--supersample", type=int, default=4,
                    help="depth-map supersampling of the synthetic imprints (4: anti-aliased)")
    args = ap.parse_args(argv)
    if args.cell:
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            for refined in (True, False):
                r = cell_e2e(Path(d) / str(refined), refined, seed=args.seed,
                             cube_mass=args.cube_mass)
                print(json.dumps({"use_refinement": refined, **r}))
        return 0
    global SS
    SS = args.supersample
    rng = np.random.default_rng(args.seed)
    res: dict = {"supersample": SS, "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                             "load_avg_1min_at_start": os.getloadavg()[0]}}

    size = 200 if args.quick else 1095
    t0 = time.perf_counter()
    lib = generate(PatternParams(size=size), seed=args.seed)
    res["library_size"] = len(lib)
    res["library_generation_s"] = round(time.perf_counter() - t0, 3)
    res["library_min_dispersion"] = round(lib.min_dispersion(), 4)
    print(f"library: {len(lib)} patterns in {res['library_generation_s']} s, "
          f"min dispersion {res['library_min_dispersion']}")
    t0 = time.perf_counter()
    ident = Identifier(lib)
    res["identifier_prepare_s"] = round(time.perf_counter() - t0, 3)

    # 1. identification over the whole library, then 30 random at one grasp position (6.3.2)
    ids = np.arange(len(lib)) if not args.quick else rng.choice(len(lib), 60, replace=False)
    ok, losses, margins, times = bench_identification(lib, ident, ids, rng)
    res["identification_trials"] = int(len(ids))
    res["identification_rate"] = ok / len(ids)
    res["identification_loss_mean"] = float(np.mean(losses))
    res["identification_margin_min"] = float(np.min(margins))
    res["identify_time_s_mean"] = float(np.mean(times))
    ok30, *_ = bench_identification(lib, ident, rng.choice(len(lib), 30, replace=False), rng,
                                    fixed_grasp=True)
    res["identification_30_random"] = f"{ok30}/30"
    print(f"identification: {ok}/{len(ids)} (loss mean {np.mean(losses):.3f}, min margin "
          f"{np.min(margins):.3f}), 30 random at one grasp: {ok30}/30")

    # 2. refinement accuracy for known Y offsets (Table 6.3)
    cube = cube_mesh()
    pl = placement(cube, "-x")
    ref = gs.reference_image()
    table = []
    for y_mm in (-3.0, -2.0, -1.0, 1.0, 2.0, 3.0):
        pid = int(rng.integers(len(lib)))
        est, got, _ = estimate_y_ref(lib, ident, pid, nominal_t_gp(y_mm * 1e-3), pl, CUBE, rng, ref)
        table.append({"y_offset_mm": y_mm, "compensation_mm": round(est.y_ref * 1e3, 4),
                      "error_mm": round((est.y_ref - y_mm * 1e-3) * 1e3, 4),
                      "identified": got == pid})
    res["table_6_3"] = table
    print("Table 6.3:", [(r["y_offset_mm"], r["error_mm"]) for r in table])

    # 3. insertion: physical grasp with perturbation, tactile estimate, compliant insertion
    rig = Rig()
    n = args.trials if not args.quick else min(args.trials, 20)
    grasps, errors, times_ir = [], [], []
    for k in range(n):
        dx, dy = rng.uniform(-2.5e-3, 2.5e-3, 2)
        dyaw = math.radians(rng.uniform(-3.0, 3.0))
        t_gp = rig.grasp(dx, dy, dyaw)
        pid = int(rng.integers(len(lib)))
        est, got, dt = estimate_y_ref(lib, ident, pid, t_gp, pl, CUBE, rng, ref)
        y_true = float(t_gp[1, 3])
        errors.append(est.y_ref - y_true)
        times_ir.append(dt)
        grasps.append({"dx_mm": dx * 1e3, "dy_mm": dy * 1e3, "dyaw_deg": math.degrees(dyaw),
                       "y_in_hand_mm": y_true * 1e3, "x_in_hand_mm": float(t_gp[0, 3]) * 1e3,
                       "yaw_in_hand_deg": math.degrees(math.atan2(-t_gp[1, 0], t_gp[0, 0])),
                       "roll_in_hand_deg": math.degrees(math.atan2(-t_gp[2, 1], -t_gp[1, 1])),
                       "y_ref_mm": est.y_ref * 1e3, "identified": got == pid, "t_gp": t_gp})
    for hole in (0.0316, 0.0307):
        rig.build_box(hole)
        key = f"{hole * 1e3:.1f}".replace(".", "p")
        for mode in ("refined", "unrefined"):
            succ = 0
            for g in grasps:
                r = rig.insert(g["t_gp"], g["y_ref_mm"] * 1e-3 if mode == "refined" else 0.0)
                succ += r["success"]
            res[f"insertion_success_{mode}_{key}"] = succ / len(grasps)
        print(f"hole {hole * 1e3:.1f} mm: refined {res[f'insertion_success_refined_{key}']:.2f}, "
              f"unrefined {res[f'insertion_success_unrefined_{key}']:.2f}")
    rig.close()
    res["trials_per_hole"] = len(grasps)
    err_all = np.abs(np.concatenate([[r["error_mm"] for r in table],
                                     np.asarray(errors) * 1e3]))
    res["refinement_error_mean_mm"] = float(err_all.mean())
    res["refinement_error_max_mm"] = float(err_all.max())
    wall = np.array([t[0] for t in times_ir])
    cpu = np.array([t[1] for t in times_ir])
    res["identify_refine_time_s"] = float(np.mean(wall))
    res["identify_refine_time_s_max"] = float(np.max(wall))
    res["identify_refine_cpu_s"] = float(np.mean(cpu))
    res["in_hand_y_mm_range"] = [float(min(g["y_in_hand_mm"] for g in grasps)),
                                 float(max(g["y_in_hand_mm"] for g in grasps))]
    res["grasp_identified"] = int(sum(g["identified"] for g in grasps))
    res["grasps"] = [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in g.items()
                      if k != "t_gp"} for g in grasps]
    res["load_avg_1min_at_end"] = os.getloadavg()[0]
    print(f"refinement error mean {res['refinement_error_mean_mm']:.4f} mm, max "
          f"{res['refinement_error_max_mm']:.4f} mm; identify+refine "
          f"{res['identify_refine_time_s']:.3f} s per imprint")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())


# --- the job on the full simulated cell -------------------------------------------------------------
def cell_e2e(workdir: Path, use_refinement: bool, seed: int = 0, hole: float = 0.0316,
             pattern_id: int = 7, max_sim_s: float = 120.0, cube_mass: float = 0.3) -> dict:
    """Run trees/sort_pack.yaml on cells/sortpack_sim.yaml (UR5e-like arm, Hand-E-like gripper,
    sim.tactile) for one pattern-augmented cube. The cell's scene has no pattern-augmented parts
    yet, so this hook adds them before the first tick: a pedestal at `pick_area` with the cube on
    it (pattern on its -x face, visual mesh = the augmented STL) and a box with a square hole at
    `shadow_box`. Everything else is the executive, the behaviours and the simulated devices.

    `cube_mass` is 0.3 kg, not the real 28 g: sim.gripper's position-controlled fingers (60 N)
    push through a light dynamic box in pybullet (at 0.3 kg they sink 1.3 mm into it, at 2 kg they
    stop on its faces). See docs/sortpack.md for what this run shows and what still fails."""
    import pybullet as p
    import trimesh

    from cell.runner import run_tree
    from tactile.augment import augment, write_labels

    workdir.mkdir(parents=True, exist_ok=True)
    lib = generate(PatternParams(), seed=seed)
    lib_path = lib.save(workdir / "library.json")
    cube = cube_mesh()
    aug, pl = augment(cube, lib.triangles_mm(pattern_id), face="-x")
    labels = write_labels(workdir / "labels.json", [{"pattern_id": pattern_id, "part": "cube",
                                                     "placement": pl.to_dict()}])
    info: dict = {}

    def on_run(run) -> None:
        w = run.context.devices["tactile"].world
        cid = w.client
        st = run.context.stations
        px, py, pz = st["pick_area"]["position"] if isinstance(st["pick_area"], dict) else \
            st["pick_area"].position
        bx, by, bz = st["shadow_box"]["position"] if isinstance(st["shadow_box"], dict) else \
            st["shadow_box"].position
        ped = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.03, 0.03, pz / 2], physicsClientId=cid)
        p.createMultiBody(0, ped, basePosition=(px, py, pz / 2), physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_MESH, vertices=(aug.vertices - [0, 0, CUBE / 2]).tolist(),
                                  indices=aug.faces.ravel().tolist(), physicsClientId=cid)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[CUBE / 2] * 3, physicsClientId=cid)
        body = p.createMultiBody(cube_mass, col, vis, basePosition=(px, py, pz + CUBE / 2),
                                 physicsClientId=cid)
        p.changeDynamics(body, -1, lateralFriction=0.5, physicsClientId=cid)
        h, t = hole / 2, 0.02
        for (cx, cy), (hx, hy) in [((-h - t / 2, 0), (t / 2, h + t)), ((h + t / 2, 0), (t / 2, h + t)),
                                   ((0, -h - t / 2), (h, t / 2)), ((0, h + t / 2), (h, t / 2))]:
            c = p.createCollisionShape(p.GEOM_BOX, halfExtents=[hx, hy, bz / 2], physicsClientId=cid)
            p.createMultiBody(0, c, basePosition=(bx + cx, by + cy, bz / 2), physicsClientId=cid)
        info["cube"], info["world"], info["box"] = body, w, (bx, by, bz)

    def track(run) -> None:  # the world closes with the run: record the cube every tick
        if "world" in info:
            w = info["world"]
            info["pos"] = p.getBasePositionAndOrientation(info["cube"], physicsClientId=w.client)[0]
            info["time"] = w.time

    t0 = time.perf_counter()
    res = run_tree(str(ROOT / "trees" / "sort_pack.yaml"), str(ROOT / "cells" / "sortpack_sim.yaml"),
                   seed=seed, params={"parts": "1", "library": str(lib_path), "labels": str(labels),
                                      "use_refinement": str(use_refinement).lower()},
                   journal_path=workdir / f"journal_{int(use_refinement)}.db", on_run=on_run,
                   max_sim_s=max_sim_s, tick_hooks=[track], cycles=1)
    out = {"exit_code": res.exit_code, "exit_reason": res.exit_reason,
           "wall_s": round(time.perf_counter() - t0, 1)}
    if "pos" in info:
        pos = info["pos"]
        bx, by, bz = info["box"]
        out["cube_final_mm"] = [round((pos[0] - bx) * 1e3, 2), round((pos[1] - by) * 1e3, 2),
                                round((pos[2] - CUBE / 2 - bz) * 1e3, 2)]
        out["inserted"] = bool(pos[2] - CUBE / 2 < bz - 0.005 and abs(pos[0] - bx) < hole / 2
                               and abs(pos[1] - by) < hole / 2)
        out["sim_time_s"] = round(info["time"], 2)
    return out

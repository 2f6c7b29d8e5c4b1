"""Sort-and-pack benchmark: thesis chapter 6 (section 6.3) reproduced in simulation.

    nice -n 10 .venv/bin/python bench/sortpack.py [--trials 100] [--seed 0] [--quick]

Writes bench/results/sortpack.json. Measures:
1. Library generation (1095 patterns, thesis defaults): time, min dispersion.
2. Identification of every library pattern from a simulated imprint (random in-sensor shift and
   rotation, sensor noise), and of 30 random patterns all grasped at the same place (6.3.2).
3. Refinement accuracy for known in-hand Y offsets -3..3 mm (Table 6.3).
4. Insertion success with and without refinement, `trials` per hole, on the cell's own simulated
   devices (CellRig: the world of cells/sortpack_sim.yaml with sim.arm, sim.gripper, sim.tactile):
   the gripper is perturbed by X, Y in [-2.5, 2.5] mm and theta_z in [-3, 3] deg; the Hand-E-like
   gripper closes on a 28 g pattern-augmented 30.2 mm cube on a pedestal (it centres and turns
   it); sim.tactile renders the imprint from that physical grasp; identification + refinement
   give Y_ref; the arm brings the part over the 31.6 mm and the 30.7 mm shadow boxes (workpieces
   models, no chamfer) with and without Y_ref and runs the Insert behaviour's guarded descent
   (jam -> one search round). Each grasp is tried in both holes, both ways.
5. Identify + refine time per imprint (mask -> id -> registration), on this machine.

`--camera --seeds ...` (bench_camera): the depth camera's estimate of the parts before the grasp
(EstimatePartPose's algorithm, perception/sortpack_pose.py) on the scene of
cells/sortpack_sim.yaml for each seed (the seed moves and turns the parts), against the
simulator's truth. `--cell --seeds ...` (bench_cell): the whole tree on the full cell; it reports
the same estimate errors from the runs' `part_estimated` events.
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
# tool <- part rotation of the nominal grasp is R_TOOL_PART (behaviors/sortpack.py); its inverse
R_PART_TOOL = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]).T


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


# --- the cell's own simulated devices ------------------------------------------------------------
@dataclass
class Descent:
    ok: bool
    jam: bool
    travelled_mm: float
    force_n: float


class CellRig:
    """The insertion trials on the devices the cell uses: the world of cells/sortpack_sim.yaml
    (UR5e-like `sim.arm`, Hand-E-like `sim.gripper`, `sim.tactile`) without its random table
    scene, plus a pedestal at the pick station carrying a 28 g pattern-augmented cube, and the two
    shadow boxes of Tables 6.1 / 6.2 (31.6 and 30.7 mm square holes, the workpieces models the
    scene uses). Moves, grasp, imprint, identification, refinement and the insertion (guarded
    descent, jam, one search round) use the behaviours' own functions and parameters."""

    PICK = (-0.45, -0.15, 0.05)
    BOXES = {0.0316: ("shadow_box_cube", (-0.45, 0.12, 0.0)),
             0.0307: ("shadow_box_cube_tight", (-0.45, 0.26, 0.0))}

    def __init__(self, lib: PatternLibrary, seed: int = 0, cube_mass: float = 0.028):
        import pybullet as p
        import yaml

        from behaviors.sortpack import GraspParams, InsertParams
        from cell.clock import SimClock
        from drivers.registry import CellResources, create_device
        from sim_drivers import stations as st

        self.p, self.lib = p, lib
        cell = yaml.safe_load((ROOT / "cells" / "sortpack_sim.yaml").read_text())
        world = dict(cell["world"], scene=None)
        cfg = {"tick_hz": cell["tick_hz"], "seed": seed, "world": world, "safety": cell["safety"]}
        self.clock = SimClock()
        self.dt = 1.0 / cell["tick_hz"]
        self.res = CellResources(self.clock, cfg, seed)
        dev = cell["devices"]
        self.arm = create_device("arm", dev["arm"]["driver"], {}, self.res)
        self.grip = create_device("gripper", dev["gripper"]["driver"], {}, self.res)
        self.tactile = create_device("tactile", dev["tactile"]["driver"], {}, self.res)
        self.world = self.res.get("sim_world")
        cid = self.cid = self.world.client
        px, py, pz = self.PICK
        ped = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.03, 0.03, pz / 2], physicsClientId=cid)
        p.createMultiBody(0, ped, basePosition=(px, py, pz / 2), physicsClientId=cid)
        self.holes: dict[float, Pose] = {}
        for hole, (model, pos) in self.BOXES.items():
            info = st.shadow_box(cid, Pose(pos, (0, 0, 0, 1)), model)
            # pybullet gives convex mesh shapes a 1 mm collision margin that grows them outwards:
            # the 31.6 mm hole would be 29.4 mm wide, narrower than the 30.2 mm cube (measured
            # with getClosestPoints; docs/sortpack.md). The boxes here are the exact geometry.
            for b in info.bodies:
                p.changeDynamics(b, -1, collisionMargin=0.0, physicsClientId=cid)
            self.holes[hole] = info.poses["hole"]          # hole centre at the box top
        self.gp, self.ip = GraspParams(), InsertParams()
        self.cube_mass = cube_mass
        self.cube: int | None = None
        self.box_top = {h: float(pose.position[2]) for h, pose in self.holes.items()}

    def close(self) -> None:
        self.res.close()

    # --- plumbing --------------------------------------------------------------------------------
    def wait(self, job, t_max: float = 30.0):
        from drivers.types import JobState

        t0 = self.clock.now()
        while job.poll() is JobState.RUNNING:
            if self.clock.now() - t0 > t_max:
                job.cancel()
                raise RuntimeError(f"{job} did not finish in {t_max} s")
            self.clock.wait_tick(self.dt)
        if job.state is not JobState.SUCCEEDED:
            raise RuntimeError(f"{job}: {job.error}")
        return job.result

    def move_above(self, target: Pose, height: float) -> None:
        """Straight up, a joint move over `target` at `height` above it, straight down to it (the
        no-planning transit of behaviors/motion.py, with the behaviours' speeds)."""
        gp, arm = self.gp, self.arm
        st = arm.state().tcp_pose
        top = max(st.position[2], target.position[2] + height)
        if top - st.position[2] > 1e-3:
            self.wait(arm.move_linear(Pose((*st.position[:2], top), st.quaternion),
                                      gp.transit_speed, gp.transit_accel))
        over = Pose((*target.position[:2], top), target.quaternion)
        q = arm.inverse_kinematics(over, seed=arm.state().joint_positions)
        if q is None:
            raise RuntimeError(f"no IK above {target.position}")
        self.wait(arm.move_joints(q, gp.joint_speed, gp.joint_accel))
        self.wait(arm.move_linear(target, gp.near_speed, gp.transit_accel))

    def part_in_tool(self) -> np.ndarray:
        """Ground truth: tool <- part (base centre), 4x4."""
        p = self.p
        pos, q = p.getBasePositionAndOrientation(self.cube, physicsClientId=self.cid)
        t = Pose(pos, q).as_matrix()
        t[:3, 3] -= t[:3, :3] @ np.array([0, 0, CUBE / 2])
        return np.linalg.inv(self.world.tcp_pose()) @ t

    # --- a trial ---------------------------------------------------------------------------------
    def reference(self) -> np.ndarray:
        self.wait(self.grip.move_to(self.gp.open_width, 0.15, 20.0))
        frames = [self.wait(self.tactile.capture()).image.astype(float) for _ in range(3)]
        return np.clip(np.rint(np.mean(frames, axis=0)), 0, 255).astype(np.uint8)

    def spawn(self, pid: int) -> Placement:
        from tactile.augment import augment

        p, cid = self.p, self.cid
        if self.cube is not None:
            p.removeBody(self.cube, physicsClientId=cid)
        aug, pl = augment(cube_mesh(), self.lib.triangles_mm(pid), face="-x")
        vis = p.createVisualShape(p.GEOM_MESH, vertices=(aug.vertices - [0, 0, CUBE / 2]).tolist(),
                                  indices=aug.faces.ravel().tolist(), physicsClientId=cid)
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[CUBE / 2] * 3, physicsClientId=cid)
        px, py, pz = self.PICK
        self.cube = p.createMultiBody(self.cube_mass, col, vis, basePosition=(px, py, pz + CUBE / 2),
                                      physicsClientId=cid)
        p.changeDynamics(self.cube, -1, lateralFriction=0.5, physicsClientId=cid)
        return pl

    def grasp(self, dx: float, dy: float, dyaw: float):
        from behaviors.sortpack import grasp_pose

        gp = self.gp
        target = Pose(self.PICK, (0, 0, 0, 1))
        pose = grasp_pose(target, gp.part_height, gp.pad_below_top, dx, dy, dyaw)
        self.wait(self.grip.move_to(gp.open_width, gp.grip_speed, gp.grip_force))
        self.move_above(pose.translated(dz=gp.approach), 0.05)
        self.wait(self.arm.move_linear(pose, gp.near_speed, gp.transit_accel))
        state = self.wait(self.grip.move_to(0.0, gp.grip_speed, gp.grip_force))
        return state

    def estimate(self, ident: Identifier, ref: np.ndarray, pl: Placement, width: float):
        """Capture, mask, eq 6.1, ICP, in-hand pose: what TactileIdentify + Refine compute."""
        from behaviors.sortpack import _sensor_for_part

        self.last_contact_n = self.tactile.contact_force()
        d = self.tactile.depth_from_finger_mm()
        self.last_face_seen = float(np.isfinite(d).mean())
        frame = self.wait(self.tactile.capture())
        t0, c0 = time.perf_counter(), time.process_time()
        mask = imprint_mask(frame.image, ref)
        match = ident.identify(mask)
        reg = refine(mask, frame.height_map, match, self.lib, frame.mm_per_pixel)
        est = part_in_gripper(reg, pl, _sensor_for_part(width))
        return est, match, reg, (time.perf_counter() - t0, time.process_time() - c0)

    def descend(self) -> Descent:
        ip = self.ip
        travel = ip.clearance + ip.depth
        r = self.wait(self.arm.guarded_move((0.0, 0.0, -1.0), ip.speed, travel, ip.jam_force))
        return Descent(r.travelled >= travel - ip.tolerance, bool(r.contact),
                       r.travelled * 1e3, r.wrench.force_norm())

    def insert(self, hole: float, y_ref: float) -> dict:
        """MoveToShadowBox + Insert: over the hole (Y_ref compensated), guarded descent; a jam
        lifts and retries once on the search circle. Then the part is lifted out again."""
        from behaviors.sortpack import insert_start_pose

        gp, ip = self.gp, self.ip
        start = insert_start_pose(self.holes[hole], y_ref, gp.part_height, gp.pad_below_top,
                                  ip.clearance)
        self.move_above(start, 0.03)
        t_before = self.part_in_tool()
        first = self.descend()
        d = first
        tries = 0
        if not first.ok:
            tries = 1
            for k in range(ip.search_points):
                a = 2 * math.pi * k / ip.search_points
                self.wait(self.arm.move_linear(start, 0.02, 0.5))
                self.wait(self.arm.move_linear(start.translated(ip.search_radius * math.cos(a),
                                                                ip.search_radius * math.sin(a)),
                                               0.01, 0.5))
                d = self.descend()
                if d.ok:
                    break
        # ground truth: the part's bottom in the hole
        pos = self.p.getBasePositionAndOrientation(self.cube, physicsClientId=self.cid)[0]
        below_top = self.box_top[hole] - (pos[2] - CUBE / 2)
        held = self.grip.state().object_detected
        out = {"first_ok": bool(first.ok and below_top > ip.depth - ip.tolerance),
               "ok": bool(d.ok and below_top > ip.depth - ip.tolerance and held),
               "first_jam": first.jam, "first_force_n": round(first.force_n, 2),
               "first_travelled_mm": round(first.travelled_mm, 2), "search": tries,
               "depth_mm": round(below_top * 1e3, 2), "held": held,
               "in_hand_shift_mm": 0.0}
        self.wait(self.arm.move_linear(start.translated(dz=0.03), gp.near_speed, gp.transit_accel))
        t_after = self.part_in_tool()
        out["in_hand_shift_mm"] = round(float(np.linalg.norm(t_after[:3, 3] - t_before[:3, 3])) * 1e3, 3)
        return out

    def release(self) -> None:
        gp = self.gp
        self.move_above(Pose((*self.PICK[:2], self.PICK[2] + CUBE + 0.02),
                             self.arm.state().tcp_pose.quaternion), 0.03)
        self.wait(self.grip.move_to(gp.open_width, 0.15, 20.0))


def in_hand_summary(t_tp: np.ndarray) -> dict:
    """Ground-truth in-hand pose (tool <- part): Y (along the pad, x_tool), the closing-axis
    offset (y_tool), the yaw about the tool axis and the roll about the closing axis."""
    r = t_tp[:3, :3] @ R_PART_TOOL
    return {"y_in_hand_mm": float(t_tp[0, 3]) * 1e3, "closing_offset_mm": float(t_tp[1, 3]) * 1e3,
            "yaw_in_hand_deg": math.degrees(math.atan2(r[1, 0], r[0, 0])),
            "roll_in_hand_deg": math.degrees(math.atan2(r[0, 2], r[2, 2]))}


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
                    help="only run the tree on the full simulated cell (cell_e2e) for --seeds, "
                    "merge the figures into --out under `full_cell`, exit")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2],
                    help="seeds for --cell and --camera")
    ap.add_argument("--camera", action="store_true",
                    help="only the camera estimate against the truth for --seeds (bench_camera), "
                    "merged into --out under `camera_estimate`, exit")
    ap.add_argument("--cell-unrefined", action="store_true",
                    help="--cell also without Y_ref (use_refinement false)")
    ap.add_argument("--insertion-only", action="store_true",
                    help="keep the identification sweep of the existing --out file (same code), "
                    "rerun Table 6.3 and the insertion trials, and rewrite it")
    ap.add_argument("--supersample", type=int, default=4,
                    help="depth-map supersampling of the synthetic imprints (4: anti-aliased)")
    args = ap.parse_args(argv)
    if args.camera:
        bench_camera(args.seeds, Path(args.out))
        return 0
    if args.cell:
        bench_cell(args.seeds, Path(args.out), refined_only=not args.cell_unrefined)
        return 0
    global SS
    SS = args.supersample
    rng = np.random.default_rng(args.seed)
    res: dict = {"run_started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                 "supersample": SS, "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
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
    if args.insertion_only:
        prev = json.loads(Path(args.out).read_text())
        keep = ("identification_trials", "identification_rate", "identification_loss_mean",
                "identification_margin_min", "identify_time_s_mean", "identification_30_random")
        res.update({k: prev[k] for k in keep})
        # the run that measured them: an --insertion-only run keeps its source's label (its own
        # run_started is only when the insertion trials were re-run)
        res["identification_from"] = (prev.get("identification_from")
                                      or prev.get("run_started", "an earlier run") + " (same code)")
        rng = np.random.default_rng(args.seed + 1)     # fresh draws for the new trials
    ids = (np.arange(0) if args.insertion_only else np.arange(len(lib)) if not args.quick
           else rng.choice(len(lib), 60, replace=False))
    ok, losses, margins, times = bench_identification(lib, ident, ids, rng)
    if not args.insertion_only:
        res["identification_trials"] = int(len(ids))
        res["identification_rate"] = ok / len(ids)
        res["identification_loss_mean"] = float(np.mean(losses))
        res["identification_margin_min"] = float(np.min(margins))
        res["identify_time_s_mean"] = float(np.mean(times))
        ok30, *_ = bench_identification(lib, ident, rng.choice(len(lib), 30, replace=False), rng,
                                        fixed_grasp=True)
        res["identification_30_random"] = f"{ok30}/30"
    print(f"identification: {res['identification_rate']:.3f} of {res['identification_trials']} "
          f"(loss mean {res['identification_loss_mean']:.3f}, min margin "
          f"{res['identification_margin_min']:.3f}), 30 random at one grasp: "
          f"{res['identification_30_random']}")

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

    # 3. insertion on the cell's simulated devices: perturbed physical grasp, the imprint from
    # sim.tactile, identification + refinement, MoveToShadowBox + Insert (with its search retry)
    n = args.trials if not args.quick else min(args.trials, 4)
    rig = CellRig(lib, seed=args.seed)
    ref_frame = rig.reference()
    grasps, errors, times_ir = [], [], []
    results = {(h, m): [] for h in CellRig.BOXES for m in ("refined", "unrefined")}
    t_ins = time.perf_counter()
    for k in range(n):
        dx, dy = rng.uniform(-2.5e-3, 2.5e-3, 2)
        dyaw = math.radians(rng.uniform(-3.0, 3.0))
        pid = int(rng.integers(len(lib)))
        pl_k = rig.spawn(pid)
        state = rig.grasp(dx, dy, dyaw)
        truth = in_hand_summary(rig.part_in_tool())
        rig.last_contact_n = rig.last_face_seen = None
        g = {"trial": k, "pattern": pid, "dx_mm": dx * 1e3, "dy_mm": dy * 1e3,
             "dyaw_deg": math.degrees(dyaw), "width_mm": state.width * 1e3,
             "object_detected": bool(state.object_detected), **truth}
        try:
            est, match, reg, dt = rig.estimate(ident, ref_frame, pl_k, state.width)
            g.update(identified=match.pattern_id == pid, y_ref_mm=est.y_ref * 1e3,
                     rmse_mm=reg.rmse_mm, roll_measured_deg=math.degrees(est.roll_measured))
            y_ref = est.y_ref
            errors.append(est.y_ref * 1e3 - truth["y_in_hand_mm"])
            times_ir.append(dt)
        except ValueError as e:          # no imprint: the job would regrasp; counted as failures
            g.update(identified=False, y_ref_mm=None, error=str(e))
            y_ref = None
        g.update(gel_contact_force_n=rig.last_contact_n, gel_face_seen=rig.last_face_seen)
        for hole in CellRig.BOXES:
            key = f"{hole * 1e3:.1f}".replace(".", "p")
            for mode in ("refined", "unrefined"):
                if y_ref is None or not g["identified"]:
                    r = {"ok": False, "first_ok": False, "reason": "not identified"}
                else:
                    r = rig.insert(hole, y_ref if mode == "refined" else 0.0)
                results[(hole, mode)].append(r)
                g[f"{mode}_{key}"] = r
        rig.release()
        grasps.append(g)
        print(f"trial {k}: pattern {pid} id={g['identified']} Y {truth['y_in_hand_mm']:+.3f} mm "
              f"Y_ref {g.get('y_ref_mm') or float('nan'):+.3f} mm; " + ", ".join(
                  f"{m[0]}{h * 1e3:.1f}={'ok' if results[(h, m)][-1]['ok'] else 'MISS'}"
                  f"{'' if results[(h, m)][-1].get('first_ok', False) else '(retry)' if results[(h, m)][-1]['ok'] else ''}"
                  for h in CellRig.BOXES for m in ("refined", "unrefined")), flush=True)
    rig.close()
    res["insertion_wall_s"] = round(time.perf_counter() - t_ins, 1)
    res["insertion_rig"] = ("cells/sortpack_sim.yaml devices (sim.arm UR5e-like, sim.gripper "
                            "Hand-E-like, sim.tactile), scene replaced by a pedestal, a 28 g "
                            "pattern-augmented cube and the workpieces shadow boxes")
    for (hole, mode), rs in results.items():
        key = f"{hole * 1e3:.1f}".replace(".", "p")
        res[f"insertion_success_{mode}_{key}"] = sum(r["ok"] for r in rs) / len(rs)
        res[f"insertion_first_attempt_{mode}_{key}"] = sum(r.get("first_ok", False) for r in rs) / len(rs)
    for hole in CellRig.BOXES:
        key = f"{hole * 1e3:.1f}".replace(".", "p")
        print(f"hole {hole * 1e3:.1f} mm: refined {res[f'insertion_success_refined_{key}']:.2f} "
              f"(first attempt {res[f'insertion_first_attempt_refined_{key}']:.2f}), unrefined "
              f"{res[f'insertion_success_unrefined_{key}']:.2f} "
              f"(first attempt {res[f'insertion_first_attempt_unrefined_{key}']:.2f})")
    res["trials_per_hole"] = len(grasps)
    err_all = np.abs(np.concatenate([[r["error_mm"] for r in table], np.asarray(errors)]))
    res["refinement_error_mean_mm"] = float(err_all.mean())
    res["refinement_error_max_mm"] = float(err_all.max())
    res["refinement_error_physical_grasps_mean_mm"] = float(np.mean(np.abs(errors))) if errors else None
    res["refinement_error_physical_grasps_max_mm"] = float(np.max(np.abs(errors))) if errors else None
    wall = np.array([t[0] for t in times_ir])
    cpu = np.array([t[1] for t in times_ir])
    res["identify_refine_time_s"] = float(np.mean(wall))
    res["identify_refine_time_s_max"] = float(np.max(wall))
    res["identify_refine_cpu_s"] = float(np.mean(cpu))
    for q in ("y_in_hand_mm", "closing_offset_mm", "yaw_in_hand_deg", "roll_in_hand_deg"):
        v = [g[q] for g in grasps]
        res[f"{q}_range"] = [float(min(v)), float(max(v))]
    res["grasp_identified"] = int(sum(bool(g["identified"]) for g in grasps))
    res["grasps"] = [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in g.items()}
                     for g in grasps]
    res["load_avg_1min_at_end"] = os.getloadavg()[0]
    print(f"refinement error mean {res['refinement_error_mean_mm']:.4f} mm, max "
          f"{res['refinement_error_max_mm']:.4f} mm; identify+refine "
          f"{res['identify_refine_time_s']:.3f} s per imprint")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():       # the full-cell figures (--cell) are another run's: keep them
        prev = json.loads(out.read_text())
        for k, v in prev.items():       # and so are the camera estimate's (--camera)
            if k == "full_cell" or k.startswith("camera_estimate"):
                res[k] = v
    out.write_text(json.dumps(res, indent=1))
    print(f"-> {out}")
    return 0



# --- the job on the full simulated cell -------------------------------------------------------------
def cell_e2e(workdir: Path, use_refinement: bool = True, seed: int = 0, max_sim_s: float = 240.0,
             parts: int | None = None, cell: Path | None = None) -> dict:
    """`cell run trees/sort_pack.yaml --cell cells/sortpack_sim.yaml` through cell.runner.run_tree
    with no hook: the scene spawns the patterned cube, cylinder and stairs at their pick stations
    and writes the label file; the tree picks each station in turn, identifies the part by touch,
    refines, inserts it into that part's box and releases. Where each part ends is the scene's
    ground truth (`scene.locate`, read every tick: the world closes with the run); a part is
    packed when it ends in its own box (`box_<part>`) and no longer in the hand."""
    from cell.runner import run_tree

    workdir.mkdir(parents=True, exist_ok=True)
    info: dict = {"places": {}}

    def grab(run) -> None:
        w = run.context.devices["tactile"].world
        info.update(world=w, scene=w.scene)

    def track(run) -> None:
        sc = info.get("scene")
        if sc is not None:
            info["places"] = sc.locations()
            info["time"] = info["world"].time
            info.setdefault("truth", []).append(
                (info["world"].time, {pid: _planar(pt.pose()) for pid, pt in sc.parts.items()}))

    params = {"use_refinement": str(use_refinement).lower()}
    if parts is not None:
        params["parts"] = str(parts)
    t0 = time.perf_counter()
    res = run_tree(str(ROOT / "trees" / "sort_pack.yaml"),
                   str(cell or ROOT / "cells" / "sortpack_sim.yaml"), seed=seed, params=params,
                   journal_path=workdir / f"journal_{seed}_{int(use_refinement)}.db", on_run=grab,
                   max_sim_s=max_sim_s, tick_hooks=[track])
    # what the journal says: identifications (and failed ones: regrasps), insertions and whether
    # the first guarded descent went in, the parts the tree released in their box
    import sqlite3

    con = sqlite3.connect(str(workdir / f"journal_{seed}_{int(use_refinement)}.db"))
    rows = list(con.execute("select kind, data, sim_t from events where run = "
                            "(select max(run) from events) order by rowid"))
    ev = [(k, json.loads(d)) for k, d, _ in rows]
    ev_t = [t for _, _, t in rows]
    con.close()
    identified = [d["label"] for k, d in ev if k == "identified"]
    inserted = [d for k, d in ev if k == "inserted"]
    released = {d.get("part") for k, d in ev if k == "part_packed"}
    sc = info.get("scene")
    # the camera estimates against the truth at that tick (parts do not move before their grasp)
    est_err = []
    for t_ev, d in [(t, d) for (k, d), t in zip(ev, ev_t) if k == "part_estimated"]:
        truth = [tr for tt, tr in info.get("truth", []) if tt <= t_ev + 1e-9]
        if truth:
            est_err.append(_estimate_error(d, truth[-1], sc))
    per_part = {}
    for pid, place in info["places"].items():
        name = sc.parts[pid].model.name
        # packed: in its own box by ground truth and inserted + released there by the tree (a
        # part whose insertion failed stays in the fingers over the box, and the next cycle's
        # opening drops it: in the box, but not packed)
        in_box = place == f"box_{name}"
        per_part[pid] = {"place": place, "packed": in_box and name in released,
                         "dropped_in_box": in_box and name not in released}
    return {"seed": seed, "use_refinement": use_refinement, "exit_code": res.exit_code,
            "exit_reason": res.exit_reason, "outcomes": list(res.outcomes),
            "wall_s": round(time.perf_counter() - t0, 1),
            "sim_time_s": round(info.get("time", 0.0), 2), "parts": per_part,
            "packed": sum(v["packed"] for v in per_part.values()), "attempted": len(per_part),
            "identified": identified,
            "imprint_failures": sum(1 for k, d in ev if k == "failure" and "imprint" in d.get("reason", "")),
            "inserted_first_attempt": sum(1 for d in inserted if d.get("retries") == 0),
            "inserted_after_search": sum(1 for d in inserted if d.get("retries", 0) > 0),
            "jams": sum(1 for k, _ in ev if k == "jam"),
            "dropped_in_box": sum(v["dropped_in_box"] for v in per_part.values()),
            "estimates": est_err}


def _planar(pose: Pose) -> tuple[float, float, float]:
    r = pose.rotation_matrix()
    return (float(pose.position[0]), float(pose.position[1]), math.atan2(r[1, 0], r[0, 0]))


def _estimate_error(d: dict, truth: dict, scene) -> dict:
    """One `part_estimated` event (or the same fields) against the truth {part id: (x, y, yaw)}:
    the nearest part; position error of the part frame (mm), yaw error (deg, plain difference
    wrapped to +-180: a wrong pick among symmetric yaws shows as ~90 deg), shape right or not."""
    x, y = d["x_mm"] / 1e3, d["y_mm"] / 1e3
    pid = min(truth, key=lambda k: math.hypot(truth[k][0] - x, truth[k][1] - y))
    tx, ty, tyaw = truth[pid]
    name = scene.parts[pid].model.name
    dyaw = math.degrees(math.remainder(math.radians(d["yaw_deg"]) - tyaw, 2 * math.pi))
    return {"part": pid, "shape": d["part"], "shape_right": d["part"] == name,
            "dx_mm": round((x - tx) * 1e3, 3), "dy_mm": round((y - ty) * 1e3, 3),
            "error_mm": round(math.hypot(x - tx, y - ty) * 1e3, 3),
            "yaw_observable": bool(d["yaw_observable"]), "yaw_error_deg": round(dyaw, 3)}


def estimate_summary(errs: list[dict]) -> dict:
    """Mean / max of the estimate errors; yaw over the parts whose yaw the camera sees (the
    cylinder's is the feeding convention's, listed apart)."""
    if not errs:
        return {}
    pos = np.array([e["error_mm"] for e in errs])
    yaw = np.array([abs(e["yaw_error_deg"]) for e in errs if e["yaw_observable"]])
    blind = np.array([abs(e["yaw_error_deg"]) for e in errs if not e["yaw_observable"]])
    out = {"camera_estimates": len(errs),
           "camera_estimate_shape_right": int(sum(e["shape_right"] for e in errs)),
           "camera_estimate_error_mean_mm": round(float(pos.mean()), 3),
           "camera_estimate_error_max_mm": round(float(pos.max()), 3),
           "camera_estimate_dx_mean_mm": round(float(np.mean([e["dx_mm"] for e in errs])), 3),
           "camera_estimate_dy_mean_mm": round(float(np.mean([e["dy_mm"] for e in errs])), 3)}
    if yaw.size:
        out.update(camera_estimate_yaw_error_mean_deg=round(float(yaw.mean()), 3),
                   camera_estimate_yaw_error_max_deg=round(float(yaw.max()), 3))
    if blind.size:
        out["camera_yaw_unobservable_error_mean_deg"] = round(float(blind.mean()), 3)
    by: dict = {}
    for e in errs:
        b = by.setdefault(e["part"].rsplit("_", 1)[0], {"n": 0, "pos": [], "yaw": []})
        b["n"] += 1
        b["pos"].append(e["error_mm"])
        b["yaw"].append(abs(e["yaw_error_deg"]))
    out["camera_estimate_by_part"] = {
        k: {"n": v["n"], "error_mean_mm": round(float(np.mean(v["pos"])), 3),
            "error_max_mm": round(float(np.max(v["pos"])), 3),
            "yaw_error_mean_deg": round(float(np.mean(v["yaw"])), 3),
            "yaw_error_max_deg": round(float(np.max(v["yaw"])), 3)} for k, v in by.items()}
    return out


def _arm_to(world, station: dict) -> None:
    """Put the simulated arm at a station (tool down), as EstimatePartPose's `clear_station`
    move leaves it before the capture."""
    import pybullet as pb

    from behaviors.common import tool_down

    yaw = math.radians((station.get("rpy_deg") or (0, 0, 0))[2])
    q = world.kinematics.ik(tool_down(station["position"], yaw).as_matrix(), world.home)
    if q is None:
        raise RuntimeError(f"no IK solution for the station {station}")
    for jid, qi in zip(world.arm_joints, q):
        pb.resetJointState(world.arm_body, jid, float(qi), physicsClientId=world.client)
    world.set_joint_targets(q, np.zeros(len(q)))


def bench_camera(seeds: list[int], out: Path | None = None) -> dict:
    """The camera estimate on the scene of cells/sortpack_sim.yaml for each seed: the cell's
    camera (sim.camera with the cell's options, its noise model), EstimatePartPose's defaults and
    algorithm, every part on the pick table against the simulator's truth. Merged into `out`."""
    import tempfile

    import yaml

    from behaviors.sortpack import EstimatePoseParams
    from cell.clock import SimClock
    from perception import sortpack_pose as spp
    from sim_drivers.devices.camera import SimDepthCamera
    from sim_drivers.world import SimWorld
    from tactile.augment import read_labels

    cell = yaml.safe_load((ROOT / "cells" / "sortpack_sim.yaml").read_text())
    bp = EstimatePoseParams(clear_station="camera_clear")     # as the tree
    ep = spp.EstimateParams(min_height=bp.min_height_mm / 1e3, max_height=bp.max_height_mm / 1e3,
                            max_score=bp.max_score)
    st = cell["stations"][bp.area]
    lo = (st["position"][0] - st["size"][0] / 2, st["position"][1] - st["size"][1] / 2,
          st["position"][2])
    hi = (st["position"][0] + st["size"][0] / 2, st["position"][1] + st["size"][1] / 2,
          st["position"][2] + st["size"][2])
    errs, times, failures = [], [], []
    with tempfile.TemporaryDirectory() as d:
        for seed in seeds:
            wc = dict(cell["world"])
            scn = dict(wc["scene"])
            scn["patterned"] = dict(scn["patterned"], labels_file=str(Path(d) / "labels.json"))
            wc["scene"] = scn
            w = SimWorld(wc, SimClock(), seed=seed, stations=cell["stations"])
            try:
                _arm_to(w, cell["stations"][bp.clear_station or "camera_clear"])
                cam = SimDepthCamera.on_world(
                    w, SimDepthCamera.Options(**cell["devices"]["camera"]["options"]))
                cat = spp.catalogue_from_labels(list(read_labels(str(Path(d) / "labels.json")).values()))
                frame = cam.render()
                t0 = time.process_time()
                try:
                    found, _ = spp.estimate_parts(frame, lo, hi, list(cat.shapes), cat.grasp_heading(),
                                                  math.radians(bp.pattern_heading_deg), ep)
                except spp.EstimateError as e:
                    failures.append({"seed": seed, "kind": e.kind, "reason": str(e)})
                    continue
                times.append(time.process_time() - t0)
                truth = {pid: _planar(pt.pose()) for pid, pt in w.scene.parts.items()}
                for e in found:
                    x, y, _ = e.pose.position
                    errs.append(dict(_estimate_error(
                        {"x_mm": x * 1e3, "y_mm": y * 1e3, "yaw_deg": math.degrees(e.yaw),
                         "part": e.part, "yaw_observable": e.yaw_observable}, truth, w.scene),
                        seed=seed))
                missed = set(truth) - {e["part"] for e in errs if e["seed"] == seed}
                if missed:
                    failures.append({"seed": seed, "kind": "not_seen", "parts": sorted(missed)})
            finally:
                w.close()
    cam_o = cell["devices"]["camera"]["options"]
    fig = {"run_started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
           "command": "python bench/sortpack.py --camera --seeds " + " ".join(map(str, seeds)),
           "seeds": len(seeds), "arm_at": bp.clear_station, "camera": "sim.camera (Ensenso N35-like, 640 x 512, fx = fy = "
           "754.7 px, stereo depth noise)", "camera_options": cam_o,
           "scene_jitter": [{k: it.get(k) for k in ("part", "jitter_mm", "jitter_deg")}
                            for it in cell["world"]["scene"]["patterned"]["parts"]],
           **estimate_summary(errs),
           "estimate_cpu_s_mean": round(float(np.mean(times)), 3) if times else None,
           "failures": failures, "errors": errs}
    if out is not None:
        prev = json.loads(out.read_text()) if out.exists() else {}
        prev["camera_estimate"] = fig
        for k, v in fig.items():      # the headline figures also at the top level
            if k.startswith("camera_estimate_") and not isinstance(v, dict):
                prev[k] = v
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(prev, indent=1))
    print(json.dumps({k: v for k, v in fig.items() if k not in ("errors",)}, indent=1))
    return fig


def bench_cell(seeds: list[int], out: Path, refined_only: bool = True) -> dict:
    """Full-cell runs over seeds (each: every part of the scene once); merged into `out` under
    `full_cell` (the other figures of the file are kept)."""
    import tempfile

    runs = []
    modes = (True,) if refined_only else (True, False)
    with tempfile.TemporaryDirectory() as d:
        for seed in seeds:
            for refined in modes:
                r = cell_e2e(Path(d), refined, seed=seed)
                runs.append(r)
                print(json.dumps(r), flush=True)
    fig: dict = {"run_started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
                 "command": "python bench/sortpack.py --cell --seeds " + " ".join(map(str, seeds))
                 + ("" if refined_only else " --cell-unrefined"),
                 "tree": "trees/sort_pack.yaml", "cell": "cells/sortpack_sim.yaml",
                 "load_avg_1min_at_end": os.getloadavg()[0]}
    for refined in modes:
        rs = [r for r in runs if r["use_refinement"] is refined]
        key = "refined" if refined else "unrefined"
        by_part: dict = {}
        for r in rs:
            for pid, v in r["parts"].items():
                b = by_part.setdefault(pid, {"packed": 0, "attempted": 0, "places": []})
                b["packed"] += int(v["packed"])
                b["attempted"] += 1
                b["places"].append(v["place"])
        fig[f"{key}_packed"] = sum(r["packed"] for r in rs)
        fig[f"{key}_attempted"] = sum(r["attempted"] for r in rs)
        fig[f"{key}_by_part"] = by_part
        fig[f"{key}_first_attempt"] = sum(r["inserted_first_attempt"] for r in rs)
        fig[f"{key}_after_search"] = sum(r["inserted_after_search"] for r in rs)
        fig[f"{key}_imprint_failures"] = sum(r["imprint_failures"] for r in rs)
        fig[f"{key}_dropped_in_box"] = sum(r["dropped_in_box"] for r in rs)
        fig[f"{key}_camera"] = estimate_summary([e for r in rs for e in r["estimates"]])
        fig[f"{key}_runs"] = [{k: r[k] for k in ("seed", "exit_code", "exit_reason", "outcomes",
                                                 "packed", "attempted", "identified",
                                                 "imprint_failures", "inserted_first_attempt",
                                                 "inserted_after_search", "jams",
                                                 "dropped_in_box", "wall_s",
                                                 "sim_time_s", "estimates")}
                              for r in rs]
    prev = json.loads(out.read_text()) if out.exists() else {}
    prev["full_cell"] = fig
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(prev, indent=1))
    print(f"full cell: refined {fig['refined_packed']}/{fig['refined_attempted']} packed"
          + ("" if refined_only else f", unrefined {fig['unrefined_packed']}/"
             f"{fig['unrefined_attempted']}") + f" -> {out}")
    return fig


if __name__ == "__main__":
    sys.exit(main())

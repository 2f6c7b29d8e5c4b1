"""Realtime factor of the simulated decaking cell (headless), on a scripted decaking-like sequence.

Sequence (thesis ch. 3, one part, both sides): home -> above the part in the origin bin ->
guarded approach -> suction on -> lift -> brush station -> guarded approach -> 20 s spiral force
path -> flipping station entry -> release -> flip exit -> guarded pick -> 20 s brushing ->
destination bin -> release -> home. Every motion runs through the sim.arm / sim.vacuum / sim.ft
adapters built from cells/sim.yaml, in lock step with a 50 Hz SimClock, exactly as a tree would
drive them. When sim_drivers.scene exists, its scene is built too (cells/sim.yaml `scene:`);
otherwise a proxy part (insole-sized plate, 48 g) and a proxy brush block stand in.

realtime_factor = simulated seconds / wall seconds for the whole sequence (physics, controllers,
sensors, adapters; no rendering: the camera is not captured here).

Run: .venv/bin/python bench/simcell.py [--cell cells/sim.yaml] [--repeats 1]
     (figures under scripted_sequence_* and, with --no-scene, arm_tool_*)

The issue's figure is the decaking *job* (the tree of `cell demo`, perception and planning
included), measured by

     nice -n 15 .venv/bin/python bench/simcell.py --decaking --parts 3

realtime_factor = simulated s / wall s of the job, realtime_factor_cpu = simulated s / CPU s
of this process (less sensitive to the other agents sharing the 2 cores), with the load average
before and after and where the CPU went (pybullet's stepSimulation, camera renders, the rest).
Writes bench/results/simcell.json (keeps keys other benchmarks wrote, e.g. flip_success_rate).

     .venv/bin/python bench/simcell.py --decaking --parts 3 --against COMMIT

runs the same job in this tree and in a git worktree of COMMIT at the same time (one process
each, so both see the same load), compares their journals (node status and events without the
measured compute times) and their CPU: the before/after check for a speed change that must not
change the simulation (ab_* keys; exit 1 when the journals differ). `--split` adds the CPU of
every world controller/monitor and of the tree tick (realtime_factor_split_s).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

# bench/drivers.py (another benchmark) would shadow the `drivers` package when this file is run
# as a script from bench/: put the repository root first instead
_HERE = Path(__file__).resolve().parent
sys.path[:] = [str(_HERE.parent)] + [s for s in sys.path if Path(s or ".").resolve() != _HERE]

import numpy as np
import pybullet as p

from cell.cellconfig import build_cell, close_cell, load_cell_config
from cell.clock import SimClock
from drivers.types import JobState, Pose

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "simcell.json"


def spiral(cx: float, cy: float, r_max: float = 0.025, pitch: float = 0.006, step: float = 0.004):
    pts, th = [], 0.0
    while True:
        r = pitch * th / (2 * math.pi)
        if r > r_max:
            break
        pts.append((cx + r * math.cos(th), cy + r * math.sin(th)))
        th += step / max(r, step)
    for k in range(1, 200):  # keep circling the outer ring (the thesis' spiral)
        a = th + k * step / r_max
        pts.append((cx + r_max * math.cos(a), cy + r_max * math.sin(a)))
    return np.array(pts)


class Runner:
    def __init__(self, clock: SimClock, tick: float):
        self.clock, self.tick = clock, tick
        self.log: list[tuple[str, str, float]] = []

    def run(self, name: str, job, t_max: float = 60.0):
        t0 = self.clock.now()
        while job.poll() is JobState.RUNNING and self.clock.now() - t0 < t_max:
            self.clock.wait_tick(self.tick)
        note = "" if job.error is None else str(job.error)
        res = job.result
        if hasattr(res, "contact"):
            note = f"contact={res.contact} after {res.travelled * 1000:.0f} mm"
        self.log.append((name, job.state.value, round(self.clock.now() - t0, 3), note))
        return job

    def wait(self, seconds: float) -> None:
        for _ in range(int(round(seconds / self.tick))):
            self.clock.wait_tick(self.tick)


def decaking_sequence(cell_path: Path, seed: int = 1, scene: bool = True) -> dict:
    cfg = load_cell_config(cell_path)
    if not scene and cfg.world is not None:
        cfg.world["scene"] = None  # arm + tool only, with proxy part and brush
    clock = SimClock()
    t_build = time.perf_counter()
    devices, res = build_cell(cfg, clock, seed=seed)
    build_s = time.perf_counter() - t_build
    try:
        arm, vac = devices["arm"], devices["vacuum"]
        world = res.get("sim_world")
        # station poses: the cell config's, replaced by where the scene built them (if it did)
        from cell.cellconfig import Station

        st = {k: Station(position=v["position"], rpy_deg=v.get("rpy_deg", (0, 0, 0))).pose()
              for k, v in world.stations.items() if isinstance(v, dict) and "position" in v}
        st = {**{k: v.pose() for k, v in cfg.stations.items()}, **st}
        down = st["home"].quaternion
        if world.scene is None:  # proxies where the scene would put its content
            ob, br = st["origin_bin"].position, st["brush"].position
            plate = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.125, 0.045, 0.002],
                                           physicsClientId=world.client)
            table = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.5, 0.7, 0.01],
                                           physicsClientId=world.client)
            p.createMultiBody(0, table, basePosition=[0.3, 0.0, -0.01], physicsClientId=world.client)
            p.createMultiBody(0.048, plate, basePosition=[ob[0], ob[1], 0.003],
                              physicsClientId=world.client)
            brush = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.08, 0.08, br[2] / 2],
                                           physicsClientId=world.client)
            bid = p.createMultiBody(0, brush, basePosition=[br[0], br[1], br[2] / 2],
                                    physicsClientId=world.client)
            p.changeDynamics(bid, -1, contactStiffness=3000.0, contactDamping=60.0,
                             lateralFriction=0.5, physicsClientId=world.client)
        r = Runner(clock, 1.0 / cfg.tick_hz)
        r.wait(0.2)

        def above(name: str, dz: float = 0.08) -> Pose:
            x, y, z = st[name].position
            return Pose((x, y, z + dz), down)

        def go(name: str, dz: float = 0.08):
            q = arm.inverse_kinematics(above(name, dz))
            return r.run(f"move to {name}", arm.move_joints(q, 2.0, 6.0))

        def approach(what: str, dist: float = 0.12, thr: float = 5.0):
            return r.run(f"guarded {what}", arm.guarded_move([0, 0, -1], 0.03, dist, thr))

        def lift(dz: float = 0.10):
            here = arm.state().tcp_pose
            return r.run("lift", arm.move_linear(here.translated(dz=dz), 0.25, 1.5))

        def brush_side(seconds: float = 20.0):
            transfer("brush", st["brush"].position, 0.08)
            approach("brush", 0.12, 4.0)
            x, y, _ = st["brush"].position
            r.run("brush spiral", arm.force_path(spiral(x, y), 6.0, 0.05, seconds, 0.03), seconds + 5)
            lift()

        scene = world.scene

        def top_part() -> int | None:
            """Ground truth stands in for perception here: the highest part in the origin bin."""
            if scene is None:
                return None
            best, best_z = None, -1.0
            for part in scene.parts.values():
                pos, _ = p.getBasePositionAndOrientation(part.body, physicsClientId=world.client)
                if scene.locate(part) == "origin_bin" and pos[2] > best_z:
                    best, best_z = part.body, pos[2]
            return best

        def go_xyz(name: str, xyz, dz: float = 0.08):
            q = arm.inverse_kinematics(Pose((xyz[0], xyz[1], xyz[2] + dz), down))
            return r.run(f"move to {name}", arm.move_joints(q, 2.0, 6.0))

        def pick(name: str, body: int | None, station: str) -> None:
            if body is None:
                transfer(name, st[station].position, 0.08)
            else:
                pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=world.client)
                transfer(name, pos, 0.06)
            approach(name, 0.095)
            vac.set_vacuum(True)
            r.wait(0.5)
            lift()

        def climb(z: float):
            here = arm.state().tcp_pose
            return r.run("climb", arm.move_linear(
                Pose((here.position[0], here.position[1], z), down), 0.25, 1.5))

        def station_xyz(*names: str, pose: str | None = None):
            """First of `names` the scene built (optionally one of its named poses), else the
            cell config's station of that name."""
            for n in names:
                if scene is not None and n in scene.stations:
                    info = scene.stations[n]
                    return (info.poses[pose] if pose and pose in info.poses else info.pose).position
            for n in names:
                if n in st:
                    return st[n].position
            raise KeyError(f"none of the stations {names} in the cell config or scene")

        def transfer(name: str, xyz, dz: float, z_safe: float = 0.35):
            """Up to a safe height, sweep at a small radius (clear of the stations), then over."""
            z = max(z_safe, xyz[2] + dz)
            climb(z)
            u = np.asarray(xyz[:2], dtype=float)
            u = 0.22 * u / max(np.linalg.norm(u), 1e-6)
            go_xyz("via", (u[0], u[1], z), 0.0)
            go_xyz(name, (xyz[0], xyz[1], z), 0.0)
            if z > xyz[2] + dz + 1e-3:
                r.run(f"down to {name}", arm.move_linear(Pose((xyz[0], xyz[1], xyz[2] + dz), down),
                                                         0.25, 1.5))

        def flip_drop():
            drop = station_xyz("flipper", "flipper_entrance", "flip_entry", pose="drop")
            transfer("flipper drop", drop, -0.01, z_safe=drop[2] - 0.01)

        def stow():
            transfer("destination bin", station_xyz("destination_bin", "dest_bin"), 0.2)

        go("home", 0.0)
        part = top_part()
        pick("part", part, "origin_bin")
        brush_side()
        flip_drop()
        vac.set_vacuum(False)
        r.wait(1.5)  # the part slides and flips (sim B's station)
        pick("flipped part", part, "flipper_exit" if "flipper_exit" in st else "flip_exit")
        brush_side()
        stow()
        vac.set_vacuum(False)
        r.wait(0.5)
        transfer("home", st["home"].position, 0.0)
        return {"sim_s": clock.now(), "steps": world.substeps, "log": r.log, "build_s": build_s,
                "scene": world.scene is not None}
    finally:
        close_cell(devices, res)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cell", default=str(ROOT / "cells" / "sim.yaml"))
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-scene", action="store_true",
                    help="do not build sim_drivers.scene (proxy part and brush instead)")
    ap.add_argument("--decaking", action="store_true",
                    help="time the decaking job of `cell demo` instead of the scripted sequence")
    ap.add_argument("--parts", type=int, default=3, help="--decaking: insoles in the pile")
    ap.add_argument("--segmenter", choices=("maskrcnn", "classical"), default=None,
                    help="--decaking: Localize's segmenter (default: the tree's, maskrcnn)")
    ap.add_argument("--job-seed", type=int, default=None,
                    help="--decaking: the pile's seed (default: the cell's, 1); a run with it is "
                    "recorded under realtime_factor_by_seed, the headline is left as it was")
    ap.add_argument("--split", action="store_true",
                    help="--decaking: also time every world controller/monitor and the tree tick "
                    "(adds ~2 %% CPU of timer calls: the headline factor is from a run without it)")
    ap.add_argument("--against", metavar="COMMIT", default=None,
                    help="--decaking: run the job in this tree and in a git worktree of COMMIT at "
                    "the same time (one process each), compare their journals and CPU")
    args = ap.parse_args(argv)
    if args.decaking and args.against:
        return decaking_against(args, argv)
    if args.decaking:
        return decaking_job(args, argv)
    factors, cpu_factors, sims = [], [], []
    last = None
    for k in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        last = decaking_sequence(Path(args.cell), seed=args.seed + k, scene=not args.no_scene)
        wall = time.perf_counter() - t0 - last["build_s"]
        cpu = time.process_time() - c0
        factors.append(last["sim_s"] / wall)
        cpu_factors.append(last["sim_s"] / cpu)
        sims.append(last["sim_s"])
    for name, state, dt, err in last["log"]:
        print(f"  {name:<20} {state:<10} {dt:7.2f} s sim  {err}")
    rtf = float(np.median(factors))
    print(f"decaking sequence: {np.mean(sims):.1f} s simulated, realtime factor {rtf:.1f}x wall "
          f"({np.median(cpu_factors):.1f}x per CPU second; median of {len(factors)}; "
          f"scene built: {last['scene']})")
    data = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    for stale in ("realtime_factor_command", "realtime_factor_host"):  # earlier key names
        data.pop(stale, None)
    figures = {
        "realtime_factor": round(rtf, 2),
        "realtime_factor_runs": [round(f, 2) for f in factors],
        "realtime_factor_cpu": round(float(np.median(cpu_factors)), 2),
        "decaking_sim_seconds": round(float(np.mean(sims)), 2),
        "physics_steps": last["steps"],
        "all_jobs_succeeded": all(s == "succeeded" for _, s, _, _ in last["log"]),
        "first_failure": next((f"{n}: {e}" for n, s, _, e in last["log"] if s != "succeeded"), None),
        "command": "nice -n 10 .venv/bin/python bench/simcell.py " + " ".join(argv or sys.argv[1:]),
        "host": f"{platform.node()} {platform.machine()}, 2 cores shared with other agents "
                f"(load average {os.getloadavg()[0]:.1f} at the end)",
    }
    # the realtime_factor is the decaking job's (--decaking); this sequence keeps its own
    # names. Keys it wrote under the plain names before are dropped when they are not the job's.
    if "decaking_job" not in str(data.get("realtime_factor_source", "")):
        data.pop("realtime_factor", None)
    for stale in ("realtime_factor_runs", "decaking_sim_seconds", "physics_steps", "scene_built",
                  "all_jobs_succeeded", "first_failure", "command", "host"):
        data.pop(stale, None)
    if not data.get("realtime_factor_cpu_source"):
        data.pop("realtime_factor_cpu", None)
    if last["scene"] and not args.no_scene:
        data.update({f"scripted_sequence_{k}": v for k, v in figures.items()})
        data["scripted_sequence_scene_built"] = last["scene"]
    if args.no_scene or not last["scene"]:
        data.update({f"arm_tool_{k}": v for k, v in figures.items()})
    data["scripted_sequence_note"] = (
        "scripted_sequence_*: simulated s per wall s of the scripted decaking-like sequence on "
        "cells/sim.yaml (no perception, no planning); *_cpu: per CPU second of this process; "
        "arm_tool_*: the same sequence with --no-scene (arm, suction, F/T only, proxy part/brush)")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


def decaking_job(args: argparse.Namespace, argv: list[str] | None) -> int:
    """The decaking job of `cell demo` (tree, perception, planning, physics), timed by wall and by
    this process' CPU, with the CPU split into pybullet's stepSimulation, camera renders and the
    rest (Python: tree, behaviours, device models, perception, planning)."""
    from cell.demo import run_demo

    split = {"physics": 0.0, "physics_steps": 0, "render": 0.0, "renders": 0}
    step0, render0 = p.stepSimulation, p.getCameraImage

    def step(*a, **k):
        c = time.process_time()
        try:
            return step0(*a, **k)
        finally:
            split["physics"] += time.process_time() - c
            split["physics_steps"] += 1

    def render(*a, **k):
        c = time.process_time()
        try:
            return render0(*a, **k)
        finally:
            split["render"] += time.process_time() - c
            split["renders"] += 1

    import cell.runner

    run_tree0 = cell.runner.run_tree
    cpu_box = [0.0]

    def run_tree(*a, **k):  # the CPU of what run_demo's wall time covers (not its report/plot)
        c = time.process_time()
        try:
            return run_tree0(*a, **k)
        finally:
            cpu_box[0] = time.process_time() - c

    detail: dict[str, list] = {}    # --split: name -> [CPU s, calls]
    undo = []
    if getattr(args, "split", False):
        import drivers.safety
        import sim_drivers.world

        def timed(name, fn):
            acc = detail.setdefault(name, [0.0, 0])

            def w(*a, **k):
                c = time.process_time()
                try:
                    return fn(*a, **k)
                finally:
                    acc[0] += time.process_time() - c
                    acc[1] += 1
            return w

        def hook(cls, attr, prefix):
            orig = getattr(cls, attr)
            setattr(cls, attr, lambda self, fn: orig(self, timed(
                prefix + getattr(fn, "__qualname__", repr(fn)), fn)))
            undo.append((cls, attr, orig))

        hook(sim_drivers.world.SimWorld, "add_controller", "world controller: ")
        hook(sim_drivers.world.SimWorld, "add_monitor", "world monitor: ")
        for cls, attr, name in ((cell.runner.Run, "tick", "executive tick (tree, behaviours, "
                                 "perception, safety)"),
                                (drivers.safety.SafetySupervisor, "pre_tick", "  of which safety pre_tick"),
                                (drivers.safety.SafetySupervisor, "post_tick", "  of which safety post_tick")):
            orig = getattr(cls, attr)
            setattr(cls, attr, timed(name, orig))
            undo.append((cls, attr, orig))
    from bench.host_probe import probe   # the host's speed in these minutes
    probe0 = probe()
    load0 = os.getloadavg()
    p.stepSimulation, p.getCameraImage, cell.runner.run_tree = step, render, run_tree
    try:
        rep = run_demo(args.parts, 20.0, args.job_seed, ROOT / "runs" / "bench_simcell_decaking",
                       rerun=False, quiet=True, segmenter=getattr(args, "segmenter", None))
    finally:
        p.stepSimulation, p.getCameraImage, cell.runner.run_tree = step0, render0, run_tree0
        for cls, attr, orig in undo:
            setattr(cls, attr, orig)
    cpu = cpu_box[0]
    load1 = os.getloadavg()
    probe1 = probe()
    sim, wall = float(rep["sim_time_s"]), float(rep["wall_time_s"])
    rtf, rtf_cpu = sim / wall, sim / cpu
    other = cpu - split["physics"] - split["render"]
    print(f"decaking job, {args.parts} parts ({rep['parts_stowed']} stowed): {sim:.1f} s simulated "
          f"in {wall:.1f} s wall ({rtf:.2f}x) and {cpu:.1f} s CPU ({rtf_cpu:.2f}x per CPU second); "
          f"load average {load0[0]:.1f} -> {load1[0]:.1f}")
    print(f"  CPU: physics {split['physics']:.1f} s ({split['physics_steps']} steps, "
          f"{1e3 * split['physics'] / max(split['physics_steps'], 1):.3f} ms/step), camera "
          f"{split['render']:.1f} s ({split['renders']} renders), the rest {other:.1f} s")
    print(f"  host probe (bench/host_probe.py, lower is faster): physics {probe0['physics_ms']} -> "
          f"{probe1['physics_ms']} ms, python {probe0['python_ms']} -> {probe1['python_ms']} ms")
    if detail:
        print("  CPU by part (--split; the camera monitor includes the renders, the tick includes "
              "Localize's perception):")
        for name, (c, n) in sorted(detail.items(), key=lambda kv: -kv[1][0]):
            print(f"    {c:6.2f} s  {n:6d} calls  {1e6 * c / max(n, 1):7.1f} us/call  {name}")
    data = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    if detail:   # a --split run records its split only: its factor carries the timers' cost
        data["realtime_factor_split_s"] = {
            name: {"cpu_s": round(c, 2), "calls": n} for name, (c, n) in detail.items()}
        data["realtime_factor_split_source"] = (
            f"--split run: {sim:.1f} s simulated, {cpu:.1f} s CPU ({rtf_cpu:.2f}x per CPU s with the "
            f"timers), physics {split['physics']:.1f} s, camera {split['render']:.1f} s, "
            f"load {load0[0]:.1f} -> {load1[0]:.1f}")
        RESULTS.write_text(json.dumps(data, indent=2) + "\n")
        print(f"wrote the split to {RESULTS.relative_to(ROOT)} (headline factor left as it was)")
        return 0
    cmd = "nice -n 15 .venv/bin/python bench/simcell.py " + " ".join(argv or sys.argv[1:])
    # a run of another pile or of the classical segmenter goes beside the headline, not over it
    side = ({"realtime_factor": round(rtf, 3), "realtime_factor_cpu": round(rtf_cpu, 3),
             "sim_s": round(sim, 1), "wall_s": round(wall, 1), "cpu_s": round(cpu, 1),
             "physics_s": round(split["physics"], 2), "camera_render_s": round(split["render"], 2),
             "parts_stowed": rep["parts_stowed"], "command": cmd,
             "load": f"{load0[0]:.1f} -> {load1[0]:.1f}",
             "host_probe": {"before": probe0, "after": probe1}})
    if args.job_seed is not None:
        data.setdefault("realtime_factor_by_seed", {})[str(args.job_seed)] = side
        where = f"realtime_factor_by_seed[{args.job_seed}]"
    elif args.segmenter == "classical":
        data["realtime_factor_classical"] = side
        where = "realtime_factor_classical"
    if args.job_seed is not None or args.segmenter == "classical":
        RESULTS.write_text(json.dumps(data, indent=2) + "\n")
        print(f"wrote {where} to {RESULTS.relative_to(ROOT)}")
        return 0
    data.update({
        "realtime_factor_segmenter": args.segmenter or "maskrcnn (the tree's default)",
        "realtime_factor": round(rtf, 3),
        "realtime_factor_cpu": round(rtf_cpu, 3),
        "realtime_factor_source": (f"decaking_job: {args.parts} parts ({rep['parts_stowed']} stowed), "
                                   f"{sim:.1f} s simulated in {wall:.1f} s wall, {cpu:.1f} s CPU"),
        "realtime_factor_cpu_source": "simulated s per CPU s of the benchmark process",
        "realtime_factor_command": cmd,
        "realtime_factor_load": (f"load average {load0[0]:.1f} before, {load1[0]:.1f} after "
                                 f"({os.cpu_count()} cores shared with other agents)"),
        "realtime_factor_cpu_split_s": {"physics": round(split["physics"], 2),
                                        "camera_render": round(split["render"], 2),
                                        "rest": round(other, 2)},
        "realtime_factor_physics_steps": split["physics_steps"],
        "realtime_factor_host_probe": {"before": probe0, "after": probe1,
                                       "note": "bench/host_probe.py: ms for a fixed physics and Python "
                                               "workload in the same minutes (lower is faster)"},
    })
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


# one seeded decaking job in a fresh process (cwd = the tree to run): its journal without the
# measured compute times (as tests/test_decaking.py compares two runs) and its CPU
_AB_RUN = r"""
import json, os, sqlite3, sys, time
from pathlib import Path
sys.path.insert(0, os.getcwd())
from cell.demo import TREE, derived_cell
from cell.runner import run_tree
out, parts = Path(sys.argv[1]), int(sys.argv[2])
out.mkdir(parents=True, exist_ok=True)
cell = derived_cell(parts, out)
c0 = time.process_time()
run_tree(TREE, cell, params={"brush_time_s": 20.0, "operator_timeout_s": 10.0},
         journal_path=out / "j.sqlite", params_from_cli=False, max_sim_s=120.0 * parts + 60.0)
cpu = time.process_time() - c0
db = sqlite3.connect(out / "j.sqlite")
status = list(db.execute("SELECT tick, sim_t, path, old, new FROM node_status ORDER BY rowid"))
events = [(t, k, n, {a: b for a, b in json.loads(d).items() if a not in ("compute_s", "plan_ms")})
          for t, k, n, d in db.execute("SELECT sim_t, kind, node, data FROM events ORDER BY rowid")]
sim = db.execute("SELECT max(sim_t) FROM events").fetchone()[0]
states = {}
for t, k, n, d in events:
    if k == "part_state":
        states[d["part"]] = d["state"]
(out / "journal.json").write_text(json.dumps({"status": status, "events": events}))
print(json.dumps({"cpu_s": cpu, "sim_s": sim, "states": states}))
"""


def decaking_against(args: argparse.Namespace, argv: list[str] | None) -> int:
    """Before/after check of a speed change: the decaking job (seed of cells/sim.yaml, the
    same parameters as --decaking) in this tree and in a git worktree of `--against`, started
    together so that both see the same load, then their journals (node status and events,
    compute times left out) compared. The figures go to simcell.json under `ab_*`; exit 1 when
    the journals differ."""
    import shutil
    import subprocess
    import tempfile

    base = tempfile.mkdtemp(prefix="simcell_ab_")
    tree = Path(base) / "tree"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), args.against],
                   check=True, capture_output=True)
    try:
        if (ROOT / "data").exists() and not (tree / "data").exists():
            (tree / "data").symlink_to(ROOT / "data")   # git-ignored models and caches
        outs = {"base": Path(base) / "out_base", "this": Path(base) / "out_this"}
        procs = {k: subprocess.Popen([sys.executable, "-c", _AB_RUN, str(outs[k]), str(args.parts)],
                                     cwd=str(tree if k == "base" else ROOT), stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
                 for k in ("base", "this")}
        load0 = os.getloadavg()
        res = {}
        for k, pr in procs.items():
            so, se = pr.communicate()
            if pr.returncode != 0:
                print(f"{k} run failed:\n{se[-3000:]}", file=sys.stderr)
                return 2
            res[k] = json.loads(so.strip().splitlines()[-1])
        load1 = os.getloadavg()
        same = (outs["base"] / "journal.json").read_bytes() == (outs["this"] / "journal.json").read_bytes()
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)],
                       capture_output=True)
        shutil.rmtree(base, ignore_errors=True)
    b, t = res["base"], res["this"]
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip() != ""
    print(f"{args.against} (base): {b['sim_s']:.1f} s simulated, {b['cpu_s']:.1f} s CPU "
          f"({b['sim_s'] / b['cpu_s']:.2f}x per CPU s), parts {b['states']}")
    print(f"this tree ({head}{'+changes' if dirty else ''}): {t['sim_s']:.1f} s simulated, "
          f"{t['cpu_s']:.1f} s CPU ({t['sim_s'] / t['cpu_s']:.2f}x per CPU s), parts {t['states']}")
    print(f"journals {'IDENTICAL' if same else 'DIFFER'}; CPU {100 * (t['cpu_s'] / b['cpu_s'] - 1):+.1f} %; "
          f"load average {load0[0]:.1f} -> {load1[0]:.1f}")
    data = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    data.update({
        "ab_base": args.against, "ab_this": head + ("+changes" if dirty else ""),
        "ab_journals_identical": same,
        "ab_cpu_s": {"base": round(b["cpu_s"], 2), "this": round(t["cpu_s"], 2)},
        "ab_realtime_factor_cpu": {"base": round(b["sim_s"] / b["cpu_s"], 3),
                                   "this": round(t["sim_s"] / t["cpu_s"], 3)},
        "ab_sim_s": round(t["sim_s"], 2),
        "ab_load": f"load average {load0[0]:.1f} at the start, {load1[0]:.1f} at the end",
        "ab_command": "nice -n 10 .venv/bin/python bench/simcell.py " + " ".join(argv or sys.argv[1:]),
    })
    RESULTS.write_text(json.dumps(data, indent=2) + "\n")
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())

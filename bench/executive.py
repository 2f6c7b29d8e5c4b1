"""Executive benchmarks -> bench/results/executive.json

1. validate_500_nodes_s: load + validate (YAML parse with positions, ${} substitution, pydantic
   checks of every node, dataflow) of a generated 500-node tree; median of repeats.
2. tick_overhead_ratio: a decaking-sized tree (~40 nodes) ticked through our layer (YAML -> builder
   -> Run.tick with status tracking and the SQLite journal on) vs the same tree built directly
   with py_trees classes and plain py_trees leaves, ticked with `root.tick_once()`. Same clock
   (SimClock), same tick count, in interleaved chunks in one process, timed as process CPU time
   (the machine is shared: wall time would mostly measure the neighbours); ratio of the sums.

Run: .venv/bin/python bench/executive.py [--quick]
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import py_trees
from py_trees.common import Access, Status

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cell.builder import build  # noqa: E402
from cell.cellconfig import load_cell_config  # noqa: E402
from cell.clock import SimClock  # noqa: E402
from cell.context import RunContext  # noqa: E402
from cell.journal import Journal  # noqa: E402
from cell.runner import Run  # noqa: E402
from cell.treeload import load_tree  # noqa: E402

# ------------------------------------------------------------------------------------------------
# 1. a generated 500-node tree


def gen_tree(n_target: int = 500) -> tuple[str, int]:
    """Nested groups: sequence > [retry > sequence > leaves..., timeout > Wait, selector > ...]."""
    lines = ["params:", "  t: {type: float, default: 0.1}", "  n: {type: int, default: 3}",
             "root:", "  sequence:", "    name: main", "    children:"]
    count = 1
    g = 0
    while count < n_target:
        g += 1
        ind = "      "
        lines += [f"{ind}- retry:", f"{ind}    name: r{g}", f"{ind}    attempts: \"${{n}}\"",
                  f"{ind}    child:", f"{ind}      sequence:", f"{ind}        name: s{g}",
                  f"{ind}        children:"]
        count += 2
        k = ind + "          "
        lines += [f"{k}- SetBlackboard: {{name: set{g}, key: /k{g}, value: {g}}}",
                  f"{k}- CheckBlackboard: {{name: chk{g}, key: /k{g}, op: '>=', value: 0}}",
                  f"{k}- timeout: {{name: to{g}, seconds: 5, child: {{Wait: {{name: w{g}, seconds: \"${{t}}\"}}}}}}",
                  f"{k}- selector:",
                  f"{k}    name: sel{g}",
                  f"{k}    children:",
                  f"{k}      - Counter: {{name: c{g}, fail_at: 100, ports: {{count: /c{g}}}}}",
                  f"{k}      - Log: {{name: log{g}, message: 'group {g}'}}",
                  f"{k}- guard: {{name: g{g}, key: /k{g}, op: exists, child: {{Succeed: {{name: ok{g}}}}}}}"]
        count += 9
    return "\n".join(lines) + "\n", count


def bench_validate(reps: int) -> dict:
    text, n = gen_tree(500)
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "big.yaml"
        p.write_text(text)
        spec = load_tree(p)  # warm up (imports, registry)
        assert not spec.problems, spec.problems.format()
        nodes = spec.root.count()
        times, walls = [], []
        for _ in range(reps):
            w0, t0 = time.perf_counter(), time.process_time()
            spec = load_tree(p)
            times.append(time.process_time() - t0)
            walls.append(time.perf_counter() - w0)
    return {"nodes": nodes, "median_s": statistics.median(times), "min_s": min(times), "reps": reps,
            "median_wall_s": statistics.median(walls), "timer": "process CPU time"}


# ------------------------------------------------------------------------------------------------
# 2. tick overhead: the same ~40-node tree through our layer and directly in py_trees

DECAKE_YAML = """
params:
  brush_s: {type: float, default: 0.6}
blackboard:
  /estop: false
root:
  guard:
    key: /estop
    op: "=="
    value: false
    child:
      sequence:
        name: cycle
        children:
          - retry:
              attempts: 3
              child:
                sequence:
                  name: localize
                  children:
                    - Wait: {name: capture, seconds: 0.1}
                    - SetBlackboard: {name: seg, key: /part, value: 1}
                    - CheckBlackboard: {name: found, key: /part, op: exists}
          - sequence:
              name: pick
              children:
                - Wait: {name: approach, seconds: 0.2}
                - Wait: {name: descend, seconds: 0.1}
                - SetBlackboard: {name: vac_on, key: /vac, value: true}
                - CheckBlackboard: {name: sealed, key: /vac, value: true}
                - Wait: {name: lift, seconds: 0.1}
          - timeout:
              seconds: 10
              child:
                sequence:
                  name: brush_bottom
                  children:
                    - Wait: {name: to_brush, seconds: 0.2}
                    - Wait: {name: spiral, seconds: "${brush_s}"}
                    - Counter: {name: strokes, fail_at: 1000000, ports: {count: /strokes}}
          - sequence:
              name: flip
              children:
                - Wait: {name: to_flip, seconds: 0.2}
                - SetBlackboard: {name: vac_off, key: /vac, value: false}
                - Wait: {name: settle, seconds: 0.1}
          - selector:
              name: relocalize
              children:
                - CheckBlackboard: {name: known, key: /part, op: exists}
                - Wait: {name: recapture, seconds: 0.1}
          - timeout:
              seconds: 10
              child:
                sequence:
                  name: brush_top
                  children:
                    - Wait: {name: to_brush2, seconds: 0.2}
                    - Wait: {name: spiral2, seconds: "${brush_s}"}
          - parallel:
              success: all
              name: stow
              children:
                - Wait: {name: to_bin, seconds: 0.3}
                - Counter: {name: parts, fail_at: 1000000, ports: {count: /parts}}
          - inverter:
              child:
                CheckBlackboard: {name: estop_check, key: /estop, value: true}
"""


class BClock:
    """Shared clock holder so the bare leaves read the same SimClock."""
    clock = SimClock()


class BWait(py_trees.behaviour.Behaviour):
    def __init__(self, name: str, seconds: float):
        super().__init__(name)
        self.seconds = seconds

    def initialise(self) -> None:
        self.until = BClock.clock.now() + self.seconds

    def update(self) -> Status:
        return Status.SUCCESS if BClock.clock.now() >= self.until - 1e-9 else Status.RUNNING


class BSet(py_trees.behaviour.Behaviour):
    def __init__(self, name: str, key: str, value):
        super().__init__(name)
        self.key, self.value = key, value
        self.bb = self.attach_blackboard_client(name)
        self.bb.register_key(key=key, access=Access.WRITE)

    def update(self) -> Status:
        self.bb.set(self.key, self.value, overwrite=True)
        return Status.SUCCESS


class BCheck(py_trees.behaviour.Behaviour):
    def __init__(self, name: str, key: str, value=None, exists: bool = False):
        super().__init__(name)
        self.key, self.value, self.exists = key, value, exists
        self.bb = self.attach_blackboard_client(name)
        self.bb.register_key(key=key, access=Access.READ)

    def update(self) -> Status:
        try:
            v = self.bb.get(self.key)
        except KeyError:
            return Status.FAILURE
        return Status.SUCCESS if self.exists or v == self.value else Status.FAILURE


class BCounter(py_trees.behaviour.Behaviour):
    def __init__(self, name: str, key: str):
        super().__init__(name)
        self.key = key
        self.bb = self.attach_blackboard_client(name)
        self.bb.register_key(key=key, access=Access.WRITE)
        self.bb.register_key(key=key, access=Access.READ)

    def update(self) -> Status:
        try:
            c = self.bb.get(self.key)
        except KeyError:
            c = 0
        self.bb.set(self.key, c + 1, overwrite=True)
        return Status.SUCCESS


def bare_tree(brush_s: float = 0.6) -> py_trees.behaviour.Behaviour:
    """The same tree as DECAKE_YAML, with py_trees classes only."""
    C, D = py_trees.composites, py_trees.decorators
    seq = lambda name, kids: C.Sequence(name, memory=True, children=kids)  # noqa: E731
    localize = D.Retry("retry", seq("localize", [BWait("capture", 0.1), BSet("seg", "/part", 1),
                                                 BCheck("found", "/part", exists=True)]), 3)
    pick = seq("pick", [BWait("approach", 0.2), BWait("descend", 0.1), BSet("vac_on", "/vac", True),
                        BCheck("sealed", "/vac", True), BWait("lift", 0.1)])
    brush1 = D.Timeout("timeout", seq("brush_bottom", [BWait("to_brush", 0.2), BWait("spiral", brush_s),
                                                      BCounter("strokes", "/strokes")]), 10.0)
    flip = seq("flip", [BWait("to_flip", 0.2), BSet("vac_off", "/vac", False), BWait("settle", 0.1)])
    reloc = C.Selector("relocalize", memory=True, children=[BCheck("known", "/part", exists=True),
                                                           BWait("recapture", 0.1)])
    brush2 = D.Timeout("timeout", seq("brush_top", [BWait("to_brush2", 0.2), BWait("spiral2", brush_s)]), 10.0)
    stow = C.Parallel("stow", policy=py_trees.common.ParallelPolicy.SuccessOnAll(synchronise=True),
                      children=[BWait("to_bin", 0.3), BCounter("parts", "/parts")])
    estop = D.Inverter("inverter", BCheck("estop_check", "/estop", True))
    cycle = seq("cycle", [localize, pick, brush1, flip, reloc, brush2, stow, estop])
    return D.EternalGuard("guard", cycle, condition=lambda: not py_trees.blackboard.Blackboard.get("/estop"))


def _cpu() -> float:
    """CPU time of this process: on a shared machine, wall time mostly measures the neighbours."""
    return time.process_time()


class BareRunner:
    """The tree built directly in py_trees, ticked with tick_once() on its own SimClock."""

    def __init__(self) -> None:
        py_trees.blackboard.Blackboard.set("/estop", False)
        BClock.clock = self.clock = SimClock()
        self.root = bare_tree()

    def ticks(self, n: int) -> float:
        BClock.clock = self.clock
        root, clock = self.root, self.clock
        t0 = _cpu()
        for _ in range(n):
            root.tick_once()
            clock.wait_tick(0.02)
        return _cpu() - t0


class OurRunner:
    """The YAML tree through our loader/builder, ticked by Run.tick (status tracking, journal on)."""

    def __init__(self, tree_path: Path, cell, journal_path: Path) -> None:
        spec = load_tree(tree_path)
        assert not spec.problems, spec.problems.format()
        self.clock = SimClock()
        self.journal = Journal(journal_path)
        self.journal.start_run(tree_file="bench", tree_hash="", tree_content="", config_file="",
                               config_hash="", config_content="", seed=0, params={})
        ctx = RunContext({}, self.clock, config=cell, event_sink=self.journal.event)
        for k, v in spec.blackboard.items():
            py_trees.blackboard.Blackboard.set(k, v)
        self.run = Run(spec, cell, self.clock, ctx, self.journal, tree_path=str(tree_path), params={})
        self.cycles = 0

    def ticks(self, n: int) -> float:
        run, clock, period = self.run, self.clock, self.run.period
        t0 = _cpu()
        for _ in range(n):
            st = run.tick()
            if st is Status.SUCCESS or st is Status.FAILURE:
                run.end_cycle(st)
                self.cycles += 1
            clock.wait_tick(period)
        return _cpu() - t0

    def close(self) -> int:
        self.journal.end_run(exit_reason="bench", exit_code=0, sim_end=self.clock.now(),
                             ticks=self.run.tick_count, cycles=self.cycles)
        self.journal.close()
        return self.run.journal is not None and self.cycles


class OurTreeOnly:
    """Our built tree ticked with tick_once(): no status tracking, no journal (isolates the runner)."""

    def __init__(self, tree_path: Path) -> None:
        spec = load_tree(tree_path)
        self.clock = SimClock()
        self.root = build(spec.root, RunContext({}, self.clock))

    def ticks(self, n: int) -> float:
        root, clock = self.root, self.clock
        t0 = _cpu()
        for _ in range(n):
            root.tick_once()
            clock.wait_tick(0.02)
        return _cpu() - t0


def bench_ticks(chunk: int, chunks: int) -> dict:
    """Both trees live side by side (blackboard keys are the same, values agree); chunks of
    `chunk` ticks alternate between them so machine load affects both alike."""
    with tempfile.TemporaryDirectory() as d:
        tree = Path(d) / "decake.yaml"
        tree.write_text(DECAKE_YAML)
        cell_p = Path(d) / "cell.yaml"
        cell_p.write_text("name: bench\ntick_hz: 50\nclock: sim\ndevices: {}\n")
        cell = load_cell_config(cell_p)
        py_trees.blackboard.Blackboard.clear()
        ours = OurRunner(tree, cell, Path(d) / "j.db")
        bare = BareRunner()
        tree_only = OurTreeOnly(tree)
        n_nodes = sum(1 for _ in ours.run.root.iterate())
        n_bare = sum(1 for _ in bare.root.iterate())
        bare.ticks(500)
        ours.ticks(500)
        tree_only.ticks(500)
        tb, to, tt = [], [], []
        for i in range(chunks):
            if i % 2:
                tb.append(bare.ticks(chunk))
                to.append(ours.ticks(chunk))
            else:
                to.append(ours.ticks(chunk))
                tb.append(bare.ticks(chunk))
            tt.append(tree_only.ticks(chunk))
        cycles = ours.cycles
        rows = ours.journal.pending
        ours.close()
        db = __import__("sqlite3").connect(str(Path(d) / "j.db"))
        n_status = db.execute("select count(*) from node_status").fetchone()[0]
        db.close()
    per_chunk = sorted(o / b for o, b in zip(to, tb))
    best = {"bare": min(tb) / chunk * 1e6, "ours": min(to) / chunk * 1e6, "ours_tree_only": min(tt) / chunk * 1e6}
    return {"nodes_ours": n_nodes, "nodes_bare": n_bare, "ticks_each": chunk * chunks, "chunks": chunks,
            "cycles": cycles, "journal_status_rows": n_status, "unflushed_at_end": rows,
            "bare_us_per_tick": sum(tb) / (chunk * chunks) * 1e6,
            "ours_us_per_tick": sum(to) / (chunk * chunks) * 1e6,
            "ours_tree_only_us_per_tick": sum(tt) / (chunk * chunks) * 1e6,
            "runner_overhead_ratio": sum(to) / sum(tt),
            "best_chunk_us_per_tick": best, "ratio_best_chunks": best["ours"] / best["bare"],
            "ratio": sum(to) / sum(tb), "ratio_median_chunk": statistics.median(per_chunk),
            "ratio_p10_p90": [per_chunk[len(per_chunk) // 10], per_chunk[(9 * len(per_chunk)) // 10]]}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repeats (smoke run)")
    args = ap.parse_args()
    reps_v, chunks, chunk = (5, 10, 500) if args.quick else (15, 60, 500)
    v = bench_validate(reps_v)
    print(f"validate {v['nodes']}-node tree: median {v['median_s'] * 1e3:.1f} ms CPU (min {v['min_s'] * 1e3:.1f} ms, "
          f"wall median {v['median_wall_s'] * 1e3:.1f} ms, {v['reps']} reps)")
    t = bench_ticks(chunk, chunks)
    print(f"tick, {t['nodes_ours']}-node decaking-shaped tree, {t['ticks_each']} ticks each "
          f"({t['cycles']} cycles, {t['journal_status_rows']} journaled status changes): ours "
          f"{t['ours_us_per_tick']:.1f} us/tick, bare py_trees {t['bare_us_per_tick']:.1f} us/tick "
          f"({t['nodes_bare']} nodes); ratio {t['ratio']:.3f} (median over {t['chunks']} interleaved "
          f"chunks {t['ratio_median_chunk']:.3f}, p10-p90 {t['ratio_p10_p90'][0]:.3f}-{t['ratio_p10_p90'][1]:.3f})")
    print(f"  fastest chunks: ours {t['best_chunk_us_per_tick']['ours']:.1f}, bare {t['best_chunk_us_per_tick']['bare']:.1f}"
          f" us/tick, ratio {t['ratio_best_chunks']:.3f}")
    print(f"  of which the run loop (status tracking + journal) over our tree ticked bare: "
          f"{t['ours_tree_only_us_per_tick']:.1f} -> {t['ours_us_per_tick']:.1f} us/tick, "
          f"x{t['runner_overhead_ratio']:.3f}")
    out = {"validate_500_nodes_s": v["median_s"], "tick_overhead_ratio": t["ratio"],
           "runner_overhead_ratio": t["runner_overhead_ratio"],
           "validate": v, "tick": t, "goals": {"tick_overhead_ratio": 1.1, "validate_500_nodes_s": 0.1},
           "python": platform.python_version(), "machine": platform.machine(),
           "py_trees": __import__("importlib.metadata").metadata.version("py_trees"),
           "command": "nice -n 10 .venv/bin/python bench/executive.py" + (" --quick" if args.quick else "")}
    res = ROOT / "bench" / "results" / "executive.json"
    res.parent.mkdir(parents=True, exist_ok=True)
    res.write_text(json.dumps(out, indent=2) + "\n")
    print(f"wrote {res.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

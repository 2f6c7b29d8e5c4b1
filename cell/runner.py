"""The run loop: validate, build the cell and the tree, tick at tick_hz on the cell's Clock, journal.

Python API (tests, benchmarks, campaigns):

    from cell.runner import run_tree
    result = run_tree("trees/examples/hello.yaml", "cells/sim.yaml", seed=3, cycles=5)
    result.exit_code, result.outcomes, result.run_id

A *cycle* is one completion (SUCCESS or FAILURE) of the root. With `cycles=N` the run ends after N
cycles; with no cycle count it runs until a `StopRun` leaf asks to stop (exit reason 'done' or its
own reason), a limit (`max_ticks`, `max_sim_s`) is reached, or it is interrupted.

Hooks (fault injection builds on these):
- `device_wrappers`: functions `(name, device) -> device` applied to each device after it is
  constructed and before it is connected;
- `pre_tick_hooks` / `tick_hooks`: functions `(run: Run) -> None` called before / after every
  tick (the clock has not advanced yet in either).
"""
from __future__ import annotations

import signal
import sqlite3
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import py_trees
from py_trees.common import Status

from drivers.errors import DriverError

from .builder import build
from .cellconfig import CellConfig, build_cell, close_cell, load_cell_config
from .clock import FollowerClock, SimClock, WallClock
from .context import RunContext
from .diagnostics import Problems, ValidationFailed
from .journal import Journal
from .treeload import TreeSpec, load_tree

RUNNING, SUCCESS, FAILURE, INVALID = Status.RUNNING, Status.SUCCESS, Status.FAILURE, Status.INVALID
_NAME = {s: s.name for s in Status}

# exit codes of `cell run` (and RunResult.exit_code); documented in docs/executive.md
EXIT_OK = 0            # the requested cycles all succeeded, or the tree said it is done (StopRun)
EXIT_CYCLE_FAILED = 1  # the run finished but at least one cycle ended in FAILURE
EXIT_INVALID = 2       # invalid tree / cell config / parameters / command line: nothing moved
EXIT_DEVICE = 3        # a device could not be constructed or connected
EXIT_INTERNAL = 4      # an unexpected exception in a behaviour or the executive (tree halted)
EXIT_LIMIT = 5         # max_ticks / max_sim_s reached before the run ended by itself
EXIT_SIGINT = 130      # Ctrl-C: tree halted, journal closed
EXIT_SIGTERM = 143     # SIGTERM: tree halted, journal closed

EXIT_CODES = {EXIT_OK: "ok", EXIT_CYCLE_FAILED: "cycle failed", EXIT_INVALID: "invalid input",
              EXIT_DEVICE: "device error", EXIT_INTERNAL: "internal error", EXIT_LIMIT: "limit reached",
              EXIT_SIGINT: "interrupted (SIGINT)", EXIT_SIGTERM: "terminated (SIGTERM)"}

DEFAULT_JOURNAL = "runs/journal.db"

Hook = Callable[["Run"], None]


@dataclass
class RunResult:
    exit_code: int
    exit_reason: str
    run_id: int | None = None
    cycles: int = 0
    outcomes: list[str] = field(default_factory=list)
    ticks: int = 0
    sim_time: float = 0.0
    wall_time: float = 0.0
    journal_path: str | None = None
    problems: Problems | None = None
    swaps: int = 0
    accounting: dict | None = None   # cell/accounting.py PartAccounting.finish()

    @property
    def ok(self) -> bool:
        return self.exit_code == EXIT_OK


class Run:
    """One run in progress: the tree, the cell, the clock, the journal, and the tick loop."""

    def __init__(self, spec: TreeSpec, config: CellConfig, clock: Any, context: RunContext,
                 journal: Journal | None, *, tree_path: str, params: dict, watch: bool = False,
                 pre_tick_hooks: Iterable[Hook] = (), tick_hooks: Iterable[Hook] = (),
                 log: Callable[[str], None] | None = None):
        self.spec = spec
        self.config = config
        self.clock = clock
        self.context = context
        self.journal = journal
        self.tree_path = tree_path
        self.params = params
        self.watch = watch
        self.pre_tick_hooks = list(pre_tick_hooks)
        self.tick_hooks = list(tick_hooks)
        self.log = log or (lambda msg: None)
        self.period = 1.0 / config.tick_hz
        self.tick_count = 0
        self.outcomes: list[str] = []
        self.swaps = 0
        self.stop_signal: int | None = None
        self.root = build(spec.root, context)
        self._running: list[Any] = []   # nodes RUNNING after the last tick
        self._steady = False            # last tick: every ticked node was RUNNING
        self._cycle_start_sim = clock.now()
        self._cycle_start_wall = time.time()
        self._mtimes = self._file_mtimes(spec.files)
        self.recorder = context.recorder

    # --- status tracking ------------------------------------------------------------------
    def _record(self, n: Any, old: Status, new: Status, sim_t: float, wall: float) -> None:
        if self.journal is not None:
            self.journal.status(self.tick_count, sim_t, wall, n.cell_path, n.cell_type,
                                _NAME[old], _NAME[new])
        if self.recorder.enabled:
            self.recorder.log_status(n.cell_path, new.name, sim_t)

    def tick(self) -> Status:
        """Tick the tree once and journal what changed. Does not advance the clock.

        Hot path (see bench/executive.py): only nodes ticked this tick, plus those RUNNING after
        the previous tick, are looked at; rows are buffered and committed in batches."""
        if self.pre_tick_hooks:
            for hook in self.pre_tick_hooks:
                hook(self)
        journal = self.journal
        if journal is not None:
            journal.tick = self.tick_count
        ticked = list(self.root.tick())
        # steady state (a motion in progress): the same nodes as last tick, all RUNNING then and
        # now -> nothing changed and nothing was halted. Checked with C-level list operations.
        if self._steady and ticked == self._running:
            statuses = [n.status for n in ticked]
            if statuses.count(RUNNING) == len(statuses):
                return self._end_tick(journal)
        changes = None
        running = []
        for n in ticked:
            new = n.status
            old = n._jstat
            if old is not RUNNING or new is not RUNNING:
                # entry (old not RUNNING: a new activation, logged from INVALID) or exit
                if changes is None:
                    changes = []
                changes.append((n, INVALID if old is not RUNNING else RUNNING, new))
                n._jstat = new
            if new is RUNNING:
                running.append(n)
        for n in self._running:  # RUNNING last tick, not ticked now: halted from above
            if n._jstat is RUNNING and n.status is not RUNNING:
                if changes is None:
                    changes = []
                changes.append((n, RUNNING, n.status))
                n._jstat = n.status
        self._steady = len(running) == len(ticked)
        self._running = running
        if changes is not None:
            sim_t, wall = self.clock.now(), time.time()
            for n, old, new in changes:
                self._record(n, old, new, sim_t, wall)
        return self._end_tick(journal)

    def _end_tick(self, journal: Journal | None) -> Status:
        if self.tick_hooks:
            for hook in self.tick_hooks:
                hook(self)
        # the flush deadline is looked at every 8th tick only (at 50 Hz: 0.16 s more latency)
        if journal is not None and not self.tick_count & 7 and (journal._status or journal._events):
            journal.maybe_flush()
        self.tick_count += 1
        return self.root.status

    def halt(self) -> int:
        """Halt the whole tree (Ctrl-C, errors, end of run); returns how many nodes were halted.

        Looks at every node, not at the root's status: an exception in the middle of a tick can
        leave a child RUNNING (its job started) under a root whose status is still from the
        previous cycle."""
        running = [n for n in self.root.iterate() if n.status is RUNNING]
        if not running:
            return 0
        self.root.stop(INVALID)
        sim_t, wall = self.clock.now(), time.time()
        for n in running:
            if n._jstat is not RUNNING:  # entered in the tick that raised: journal its start too
                self._record(n, INVALID, RUNNING, sim_t, wall)
            self._record(n, RUNNING, n.status, sim_t, wall)
            n._jstat = n.status
        halted = len(running)
        self._running = []
        self._steady = False
        settle = self._wait_arms_at_rest()
        self.context.emit("halt", nodes=halted, settle_s=round(settle, 3))
        return halted

    def _wait_arms_at_rest(self, limit_s: float = 1.0, speed_eps: float = 1e-3) -> float:
        """The halt contract: the device has stopped before the halt returns. A cancelled motion
        brakes; on a simulated clock nothing moves unless time advances, so advance it (the tree
        stays halted) until every arm reports standstill, at most `limit_s`. On a wall clock the
        arm brakes by itself; wait for its state to say so. Returns the time it took."""
        from drivers.errors import DriverError
        from drivers.interfaces import Arm

        arms = [d for d in self.context.devices.values()
                if isinstance(getattr(d, "_inner", d), Arm) or getattr(d, "kind", "") == "arm"]
        t0 = self.clock.now()
        while arms and self.clock.now() - t0 < limit_s:
            try:
                if all(a.state().tcp_speed < speed_eps and
                       max(map(abs, a.state().joint_velocities), default=0.0) < speed_eps for a in arms):
                    break
            except DriverError:
                break  # a device that cannot report is handled by the safety layer
            self.clock.wait_tick(self.period)
        return self.clock.now() - t0

    # --- cycles and hot reload ------------------------------------------------------------
    def end_cycle(self, status: Status) -> None:
        outcome = status.name
        self.outcomes.append(outcome)
        sim_t, wall = self.clock.now(), time.time()
        if self.journal is not None:
            self.journal.cycle(len(self.outcomes), self._cycle_start_sim, sim_t,
                               self._cycle_start_wall, wall, outcome)
            self.journal.maybe_flush()  # batched: a fast simulated cycle takes milliseconds
        if self.recorder.enabled:
            self.recorder.log_text("cycles", f"cycle {len(self.outcomes)}: {outcome}",
                                   level="info" if outcome == "SUCCESS" else "warn")
        self.log(f"cycle {len(self.outcomes)}: {outcome} in {sim_t - self._cycle_start_sim:.2f} s "
                 f"({'sim' if self.clock.simulated else 'world' if getattr(self.clock, 'following', False) else 'wall'})")
        self._cycle_start_sim, self._cycle_start_wall = sim_t, wall

    @staticmethod
    def _file_mtimes(files: list[str]) -> dict[str, float]:
        out = {}
        for f in files:
            try:
                out[f] = Path(f).stat().st_mtime_ns
            except OSError:
                out[f] = -1
        return out

    def maybe_swap(self) -> bool:
        """At a cycle boundary: if a tree file changed, validate and swap in the new tree."""
        if not self.watch:
            return False
        now = self._file_mtimes(list(self._mtimes))
        if now == self._mtimes:
            return False
        self._mtimes = now
        new = load_tree(self.tree_path, self.params, device_kinds=self.config.device_kinds,
                        cell_file=self.config.file, stations=set(self.config.stations or {}))
        self._mtimes.update(self._file_mtimes(new.files))
        if new.problems:
            self.log(f"--watch: edited tree rejected, the old tree keeps running:\n{new.problems.format()}")
            self.context.emit("tree_rejected", problems=[p.to_dict() for p in new.problems.errors])
            return False
        try:
            root = build(new.root, self.context)
        except Exception as e:  # noqa: BLE001 -- a behaviour constructor failed: keep the old tree
            self.log(f"--watch: edited tree could not be built ({type(e).__name__}: {e}); old tree kept")
            self.context.emit("tree_rejected", problems=[{"message": f"{type(e).__name__}: {e}"}])
            return False
        for key, value in new.blackboard.items():  # only keys the old tree did not have
            if not py_trees.blackboard.Blackboard.exists(key):
                py_trees.blackboard.Blackboard.set(key, value)
        self.root, self.spec = root, new
        self._running = []
        self._steady = False
        self.swaps += 1
        self.context.emit("tree_swap", tree_hash=new.content_hash(), cycle=len(self.outcomes))
        self.log(f"--watch: tree reloaded at cycle boundary {len(self.outcomes)}")
        return True


def _fail(code: int, reason: str, problems: Problems | None = None) -> RunResult:
    return RunResult(exit_code=code, exit_reason=reason, problems=problems)


def run_tree(tree_path: str | Path, cell_path: str | Path, seed: int | None = None,
             cycles: int | None = None, params: dict[str, Any] | None = None, *,
             realtime: bool = False, journal_path: str | Path | None = DEFAULT_JOURNAL,
             rerun_path: str | Path | None = None, watch: bool = False,
             pre_tick_hooks: Iterable[Hook] = (), tick_hooks: Iterable[Hook] = (),
             device_wrappers: Iterable[Callable[[str, Any], Any]] = (),
             max_ticks: int | None = None, max_sim_s: float | None = None,
             handle_signals: bool = False, stop_event: threading.Event | None = None,
             log: Callable[[str], None] | None = None, params_from_cli: bool = True,
             on_run: Callable[[Run], None] | None = None) -> RunResult:
    """Validate and run a tree on a cell; never raises for bad input (see RunResult.exit_code)."""
    t_wall0 = time.monotonic()
    say = log or (lambda msg: None)
    params = dict(params or {})
    try:
        config = load_cell_config(cell_path)
    except ValidationFailed as e:
        return _fail(EXIT_INVALID, f"invalid cell config {cell_path}", e.problems)
    spec = load_tree(tree_path, params, from_cli=params_from_cli, device_kinds=config.device_kinds,
                     cell_file=str(cell_path), stations=set(config.stations or {}))
    if spec.problems:
        return _fail(EXIT_INVALID, f"invalid tree {tree_path}", spec.problems)
    for p in spec.problems.sorted():  # only warnings are left
        say(str(p))
    seed = config.seed if seed is None else int(seed)
    clock = (SimClock(realtime=realtime) if config.clock == "sim"
             else FollowerClock() if config.clock == "world" else WallClock())
    try:
        journal = Journal(journal_path) if journal_path else None
    except (sqlite3.Error, OSError) as e:
        return _fail(EXIT_INVALID, f"cannot open the journal {journal_path}: {e}")
    run_id = None
    if journal is not None:
        run_id = journal.start_run(
            tree_file=str(tree_path), tree_hash=spec.content_hash(), tree_content=spec.content,
            config_file=str(cell_path), config_hash=config.content_hash(),
            config_content=config.text, seed=seed, params=spec.values)
        journal.sim_now = clock.now
    recorder = None
    if rerun_path:
        from .recorder import RerunRecorder
        recorder = RerunRecorder(str(rerun_path), clock, application_id=f"cell-{spec.name}")
    result = RunResult(exit_code=EXIT_INTERNAL, exit_reason="not started", run_id=run_id,
                       journal_path=str(journal_path) if journal_path else None)
    devices: dict[str, Any] = {}
    resources = None
    run: Run | None = None
    old_handlers: dict[int, Any] = {}
    try:
        # driver-layer safety (drivers/safety.py) wraps every device last, outside any fault
        # injection wrapper; part accounting watches every part_state event (cell/accounting.py)
        from drivers.safety import SafetySupervisor
        from .accounting import PartAccounting
        supervisor = SafetySupervisor(config.safety)
        accounting = PartAccounting()
        try:
            devices, resources = build_cell(config, clock, list(device_wrappers) + [accounting.device_wrapper,
                                                                                  supervisor.wrap], seed=seed)
        except ValidationFailed as e:
            result.exit_code, result.exit_reason, result.problems = EXIT_INVALID, "invalid cell config", e.problems
            return result
        except DriverError as e:
            result.exit_code, result.exit_reason = EXIT_DEVICE, f"device error at startup: {e}"
            return result
        except Exception as e:  # noqa: BLE001 -- adapter constructors may raise anything
            result.exit_code = EXIT_DEVICE
            result.exit_reason = f"device setup failed: {type(e).__name__}: {e}"
            return result
        sink = journal.event if journal is not None else None
        if recorder is not None:  # events also go to the recording, as text on events/<kind>
            def sink(kind: str, data: dict, _journal: Journal | None = journal) -> None:
                if _journal is not None:
                    _journal.event(kind, data)
                recorder.log_event(kind, data)
        context = RunContext(devices, clock, stations=dict(config.stations), config=config, seed=seed,
                             event_sink=sink, recorder=recorder)
        # where this run is journaled: an OperatorPause reads the operator's answers from there
        context.journal_path, context.run_id = (str(journal_path) if journal_path else None), run_id
        supervisor.attach(context)
        accounting.attach(context)
        pre_tick_hooks = [supervisor.pre_tick, *pre_tick_hooks]
        tick_hooks = [*tick_hooks, supervisor.post_tick]
        py_trees.blackboard.Blackboard.clear()  # one blackboard per run (runs may share a process)
        for key, value in spec.blackboard.items():
            py_trees.blackboard.Blackboard.set(key, value)
        try:
            run = Run(spec, config, clock, context, journal, tree_path=str(tree_path), params=params,
                      watch=watch, pre_tick_hooks=pre_tick_hooks, tick_hooks=tick_hooks, log=say)
        except Exception as e:  # noqa: BLE001 -- a behaviour constructor failed
            result.exit_code = EXIT_INTERNAL
            result.exit_reason = f"could not build the tree: {type(e).__name__}: {e}"
            return result
        if on_run is not None:
            on_run(run)
        if handle_signals and threading.current_thread() is threading.main_thread():
            def handler(signum: int, frame: Any) -> None:
                run.stop_signal = signum
            for sig in (signal.SIGINT, signal.SIGTERM):
                old_handlers[sig] = signal.signal(sig, handler)
        result.exit_code, result.exit_reason = _loop(run, cycles, max_ticks, max_sim_s, stop_event)
    except KeyboardInterrupt:  # Ctrl-C without our handler (handle_signals=False): same outcome
        result.exit_code, result.exit_reason = EXIT_SIGINT, "interrupted (KeyboardInterrupt)"
    except Exception as e:  # noqa: BLE001 -- a bug in a behaviour or hook: halt, journal, exit 4
        result.exit_code = EXIT_INTERNAL
        tick = run.tick_count if run is not None else -1
        result.exit_reason = f"internal error at tick {tick}: {type(e).__name__}: {e}"
        if journal is not None:
            journal.event("error", {"message": result.exit_reason, "traceback": traceback.format_exc()})
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
        if run is not None:
            try:
                run.halt()
            except Exception as e:  # noqa: BLE001
                result.exit_reason += f"; halt raised {type(e).__name__}: {e}"
                if journal is not None:
                    journal.event("error", {"message": f"halt raised {e}",
                                            "traceback": traceback.format_exc()})
            result.cycles, result.outcomes = len(run.outcomes), list(run.outcomes)
            result.ticks, result.swaps = run.tick_count, run.swaps
            try:
                result.accounting = accounting.finish()
            except Exception as e:  # noqa: BLE001 -- the report must not hide the run's outcome
                if journal is not None:
                    journal.event("error", {"message": f"part accounting failed: {e}",
                                            "traceback": traceback.format_exc()})
        errors = run.context.close_services() if run is not None else []
        errors += close_cell(devices, resources)
        if errors and journal is not None:
            journal.event("error", {"message": "closing devices: " + "; ".join(errors)})
        result.sim_time = clock.now()
        result.wall_time = time.monotonic() - t_wall0
        if recorder is not None:
            recorder.close()
        if journal is not None:
            journal.end_run(exit_reason=result.exit_reason, exit_code=result.exit_code,
                            sim_end=result.sim_time, ticks=result.ticks, cycles=result.cycles)
            journal.close()
    return result


def _loop(run: Run, cycles: int | None, max_ticks: int | None, max_sim_s: float | None,
          stop_event: threading.Event | None) -> tuple[int, str]:
    clock, period, ctx = run.clock, run.period, run.context
    want = cycles if cycles and cycles > 0 else None
    while True:
        if run.stop_signal is not None:
            name = signal.Signals(run.stop_signal).name
            return (EXIT_SIGINT if run.stop_signal == signal.SIGINT else EXIT_SIGTERM), f"interrupted ({name})"
        if stop_event is not None and stop_event.is_set():
            return EXIT_SIGINT, "stopped by caller"
        if max_ticks is not None and run.tick_count >= max_ticks:
            return EXIT_LIMIT, f"tick limit {max_ticks} reached after {len(run.outcomes)} cycles"
        if max_sim_s is not None and clock.now() >= max_sim_s - 1e-9:
            return EXIT_LIMIT, f"time limit {max_sim_s:g} s reached after {len(run.outcomes)} cycles"
        status = run.tick()
        if ctx.stop_reason is not None:  # the tick that stops the run is not a production cycle
            return EXIT_OK, ctx.stop_reason
        if status is SUCCESS or status is FAILURE:
            run.end_cycle(status)
            if want is not None and len(run.outcomes) >= want:
                failed = sum(1 for o in run.outcomes if o == "FAILURE")
                if failed:
                    return EXIT_CYCLE_FAILED, f"{want} cycles, {failed} failed"
                return EXIT_OK, f"{want} cycles completed"
            run.maybe_swap()
        clock.wait_tick(period)


# --------------------------------------------------------------------------------------------
# CLI


def parse_params(items: list[str] | None) -> dict[str, str]:
    """`-p k=v` items to a dict of strings (typed later by the tree's declarations)."""
    out: dict[str, str] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"-p expects NAME=VALUE, got {item!r}")
        out[key.strip()] = value
    return out


def add_subcommand(subparsers: Any) -> None:
    p = subparsers.add_parser("run", help="validate and run a tree on a cell",
                              description="Validate TREE and CELL, then tick the tree on the cell.")
    p.add_argument("tree", help="tree YAML file")
    p.add_argument("--cell", required=True, help="cell config YAML (cells/*.yaml)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: the cell config's)")
    p.add_argument("--cycles", type=int, default=None,
                   help="stop after N root completions (0/absent: until the tree says done)")
    p.add_argument("--realtime", action="store_true", help="pace the simulated clock to wall time")
    p.add_argument("-p", dest="params", action="append", metavar="NAME=VALUE", help="tree parameter")
    p.add_argument("--rerun", metavar="OUT.rrd", help="record tree status and behaviour logs with Rerun")
    p.add_argument("--watch", action="store_true", help="reload the tree when its file changes")
    p.add_argument("--journal", default=DEFAULT_JOURNAL, help=f"SQLite journal (default {DEFAULT_JOURNAL})")
    p.add_argument("--max-ticks", type=int, default=None, help="safety bound on the number of ticks")
    p.add_argument("--max-sim-s", type=float, default=None, help="safety bound on clock time (s)")
    p.add_argument("--quiet", action="store_true", help="print only the final line")
    p.set_defaults(func=cmd_run)


def cmd_run(args: Any) -> int:
    try:
        params = parse_params(args.params)
    except ValueError as e:
        print(f"cell run: {e}", file=sys.stderr)
        return EXIT_INVALID
    if args.cycles is not None and args.cycles < 0:
        print(f"cell run: --cycles must be 0 or more, got {args.cycles}", file=sys.stderr)
        return EXIT_INVALID
    for f, what in ((args.tree, "tree"), (args.cell, "cell config")):
        if not Path(f).is_file():
            print(f"cell run: {what} file not found: {f}", file=sys.stderr)
            return EXIT_INVALID
    log = None if args.quiet else (lambda msg: print(msg, flush=True))
    result = run_tree(args.tree, args.cell, seed=args.seed, cycles=args.cycles, params=params,
                      realtime=args.realtime, journal_path=args.journal, rerun_path=args.rerun,
                      watch=args.watch, max_ticks=args.max_ticks, max_sim_s=args.max_sim_s,
                      handle_signals=True, log=log)
    if result.exit_code == EXIT_INVALID and not result.problems:
        print(f"cell run: {result.exit_reason}", file=sys.stderr)
        return result.exit_code
    if result.problems:
        print(result.problems.format(), file=sys.stderr)
        n = len(result.problems.errors)
        print(f"cell run: {result.exit_reason}: {n} error{'s' if n != 1 else ''}; nothing was started",
              file=sys.stderr)
        return result.exit_code
    ok = ", ".join(f"{o}" for o in result.outcomes[-10:])
    print(f"run {result.run_id}: {result.exit_reason} (exit {result.exit_code}); {result.cycles} cycles"
          f"{' [' + ok + ']' if ok else ''}; {result.ticks} ticks, {result.sim_time:.2f} s clock, "
          f"{result.wall_time:.2f} s wall; journal {result.journal_path}",
          file=sys.stderr if result.exit_code else sys.stdout)
    return result.exit_code

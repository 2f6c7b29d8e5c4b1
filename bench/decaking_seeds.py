"""Decaking robustness over piles: the job of `cell demo` on several seeds (each seed drops a
different pile), figures to bench/results/decaking_seeds.json.

One seed's 10-part run says little about the cell: a pile that the segmenter merges, a part that
slides badly in the flipper, a pick on a seam -- each seed meets different ones. This runs
`--parts` insoles on every seed of `--seeds` (each seed in a fresh process, one after another, each
its own journal: OMPL's random generator can be seeded only once per process, so a second run in
the same process would plan differently from the same seed run alone)
and reports parts by final state, the stowed share, the cycle time of the stowed parts and the
failures by reason (from the journals' failure_detail events).

Run: .venv/bin/python bench/decaking_seeds.py --seeds 1 2 3 4 5 --parts 3
"""
from __future__ import annotations

import argparse
import collections
import json
import re
import sqlite3
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from cell.demo import run_demo  # noqa: E402


def failure_reasons(journal: str, run_id: int) -> list[str]:
    db = sqlite3.connect(journal)
    try:
        rows = db.execute("SELECT data FROM events WHERE run=? AND kind='failure_detail'",
                          (run_id,)).fetchall()
    finally:
        db.close()
    out = []
    for (d,) in rows:
        reason = json.loads(d).get("reason", "?")
        out.append(re.sub(r"[-+]?\d+(\.\d+)?", "#", reason))  # group "force 3.1 N" with "force 2.9 N"
    return out


def _one_seed(parts: int, brush_time: float, seed: int, segmenter: str | None = None) -> dict:
    return run_demo(parts, brush_time, seed, ROOT / "runs" / f"bench_seeds_{seed}", rerun=False,
                    quiet=True, segmenter=segmenter)


def _in_fresh_process(parts: int, brush_time: float, seed: int, segmenter: str | None = None) -> dict:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as ex:
        return ex.submit(_one_seed, parts, brush_time, seed, segmenter).result()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    ap.add_argument("--parts", type=int, default=3)
    ap.add_argument("--brush-time", type=float, default=20.0)
    ap.add_argument("--segmenter", choices=("maskrcnn", "classical"), default=None,
                    help="Localize's instance segmenter (the tree's segmenter parameter; default: "
                         "the tree's, maskrcnn)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "decaking_seeds.json"))
    args = ap.parse_args(argv)
    states: collections.Counter = collections.Counter()
    reasons: collections.Counter = collections.Counter()
    cycles, per_seed = [], []
    t0 = time.monotonic()
    for i, seed in enumerate(args.seeds):
        rep = _in_fresh_process(args.parts, args.brush_time, seed, args.segmenter)
        # every part tag's final state (a part dropped and found again under a new tag once)
        finals = collections.Counter(rep["final_states"])
        # parts the job never picked are still in the origin bin
        finals["in_bin"] += max(0, args.parts - sum(finals.values()))
        states.update(finals)
        why = failure_reasons(rep["journal"], rep["run_id"])
        reasons.update(why)
        stowed = [p["cycle_time_s"] for p in rep["per_part"] if p["state"] == "stowed"]
        cycles += stowed
        per_seed.append({"seed": seed, "states": dict(finals), "exit_reason": rep["exit_reason"],
                         "cycle_times_s": [round(c, 2) for c in stowed], "failures": why})
        print(f"[{i + 1}/{len(args.seeds)}] seed {seed}: {dict(finals)}; "
              f"cycles {[round(c, 1) for c in stowed]}; {rep['exit_reason']} "
              f"({time.monotonic() - t0:.0f} s)", flush=True)
    total = len(args.seeds) * args.parts
    out = {
        "seeds": args.seeds, "parts_per_seed": args.parts, "parts": total,
        "segmenter": args.segmenter or "maskrcnn (the tree's default)",
        "parts_stowed": states.get("stowed", 0),
        "stowed_rate": round(states.get("stowed", 0) / total, 3),
        "final_states": dict(states),
        "cycle_time_mean_s": round(statistics.mean(cycles), 2) if cycles else None,
        "cycle_time_sd_s": round(statistics.stdev(cycles), 2) if len(cycles) > 1 else None,
        "failures_by_reason": dict(reasons.most_common()),
        "per_seed": per_seed,
        "wall_s": round(time.monotonic() - t0, 1),
        "command": "python bench/decaking_seeds.py " + " ".join(argv or sys.argv[1:]),
    }
    print(f"stowed {out['parts_stowed']}/{total} ({out['stowed_rate']:.0%}); final states "
          f"{out['final_states']}; cycle {out['cycle_time_mean_s']} +- {out['cycle_time_sd_s']} s")
    for r, n in reasons.most_common():
        print(f"  {n:3d} x {r}")
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Decaking benchmark: the simulated cell of `cell demo`, figures to bench/results/decaking.json.

    .venv/bin/python bench/decaking.py            # pile of 3 insoles, 20 s brushing per side
    .venv/bin/python bench/decaking.py --parts 10

Keys: parts, parts_stowed, cycle_time_mean_s, cycle_time_sd_s, brushing_time_per_part_s,
powder_removed_mean_pct, realtime_factor, breakdown_mean_s (localize, pick, brush_1, flip,
relocalize, pick_2, brush_2, stow), per_part, motion_limits.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from cell.demo import format_decaking, run_demo  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", type=int, default=3)
    ap.add_argument("--brush-time", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--segmenter", choices=("maskrcnn", "classical"), default=None,
                    help="Localize's instance segmenter (default: the tree's, maskrcnn)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "decaking.json"))
    args = ap.parse_args(argv)
    rep = run_demo(args.parts, args.brush_time, args.seed, ROOT / "runs" / "bench_decaking",
                   rerun=False, quiet=True, segmenter=args.segmenter)
    rep["command"] = "python bench/decaking.py " + " ".join(argv or sys.argv[1:])
    print(format_decaking(rep))
    Path(args.out).write_text(json.dumps(rep, indent=2, default=float))
    print(f"wrote {args.out}")
    # the simulated cell's realtime_factor (simcell.json) comes from bench/simcell.py --decaking,
    # which also gives it per CPU second and with the load; this run's wall figure stays here
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

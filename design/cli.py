"""`cell fcso CONFIG`: design custom fingerpads (also `python -m design.cli CONFIG`)."""
from __future__ import annotations

import argparse
import sys
import time

from .config import ConfigError, load


def _handler(args: argparse.Namespace) -> int:
    from .pipeline import FCSOError, run, table_text  # heavy imports only when used
    try:
        cfg = load(args.config)
    except ConfigError as e:
        print(f"error: invalid FCSO config:\n{e}", file=sys.stderr)
        return 2
    if args.out:
        cfg.output.dir = args.out
        cfg.base_dir = "."
    if args.no_render:
        cfg.output.renders = False
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        if not args.quiet:
            print(f"{time.perf_counter() - t0:7.2f}s {msg}", flush=True)

    try:
        res = run(cfg, progress)
    except FCSOError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(table_text(res))
    for k, v in res.files.items():
        print(f"{k}: {v}")
    bad = [s for s, c in res.checks.items() if not c.ok]
    if bad:
        print("error: a fused finger failed the watertight / single-body check", file=sys.stderr)
        return 1
    return 0


def add_subcommand(subparsers) -> None:
    """Register `fcso` on the `cell` command line."""
    p = subparsers.add_parser("fcso", help="design custom fingerpads (FCSO, thesis ch. 5)",
                              description="Fingerpad customisation with set operators: part "
                                          "STLs + YAML config -> print-ready finger STLs, a "
                                          "grasp-quality table and renders.")
    p.add_argument("config", help="FCSO YAML config (see design/configs/)")
    p.add_argument("--out", help="output folder (overrides output.dir)")
    p.add_argument("--no-render", action="store_true", help="skip the PNG renders")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_handler)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="fcso")
    sub = parser.add_subparsers(dest="cmd", required=True)
    add_subcommand(sub)
    args = parser.parse_args(["fcso"] + list(sys.argv[1:] if argv is None else argv))
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

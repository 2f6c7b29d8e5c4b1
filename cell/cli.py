"""`cell` command line. Subcommands are looked up in SUBCOMMANDS and imported lazily, so that
`cell --help` or `cell validate` never imports torch, pybullet or a vendor SDK.

Another package adds a command by adding one line here: name -> ("module:add_subcommand", help);
`add_subcommand(subparsers)` adds its parser and sets `func=<handler(args) -> int>`.
"""
from __future__ import annotations

import argparse
import importlib
import sys

SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "run": ("cell.runner:add_subcommand", "validate and run a tree on a cell"),
    "validate": ("cell.validate:add_subcommand", "check trees and cell configs, print every problem"),
    "show": ("cell.show:add_subcommand", "print a tree (ASCII) or write it as DOT/SVG/PNG"),
    "behaviors": ("cell.palette:add_subcommand", "list registered behaviours (the palette)"),
    "report": ("cell.report:add_subcommand", "durations, outcomes and failures of a journaled run"),
    "schema": ("cell.schema:add_subcommand", "write a JSON Schema of the tree format (for editors)"),
    "demo": ("cell.demo:add_subcommand", "run the simulated decaking demo"),
    "powder": ("perception.powder_sim:add_subcommand", "add artificial powder to an STL (naive/enhanced)"),
    "synth": ("perception.synth.generate:add_subcommand", "generate synthetic bin scenes + COCO masks"),
    "train": ("perception.train:add_subcommand", "train/resume the Mask R-CNN on synthetic data"),
    "evaluate": ("perception.evaluate:add_subcommand", "mask mAP@0.5 of a segmenter on a test set"),
    "patterns": ("tactile.cli:add_subcommand", "tactile pattern library: generate (SA + Hu dispersion), augment a part"),
    "identify": ("tactile.cli:add_identify_subcommand", "identify a tactile imprint (IoU, eq 6.1) and refine its pose"),
    "fcso": ("design.cli:add_subcommand", "design custom fingerpads"),
    "campaign": ("cell.campaign:add_subcommand", "fault-injection campaign: many simulated runs, one report"),
    "resume": ("cell.resume:add_subcommand", "continue a killed run from what its journal knows"),
    "operator": ("cell.operator:add_subcommand", "show or answer a running cell's operator requests (resume / abort)"),
    "emulate": ("sim_drivers.emulators.cli:add_subcommand", "serve a UR (RTDE/dashboard) or Denso (b-CAP) arm emulator"),
    "probe": ("drivers.probe:add_subcommand", "bring-up: connect one device through its adapter and read it"),
}


def _top_help() -> str:
    width = max(len(n) for n in SUBCOMMANDS)
    lines = ["usage: cell COMMAND [options]   (cell COMMAND --help for details)", "", "commands:"]
    lines += [f"  {name:<{width}}  {hlp}" for name, (_, hlp) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def _load(name: str):
    target, _ = SUBCOMMANDS[name]
    module_name, _, func = target.partition(":")
    module = importlib.import_module(module_name)
    return getattr(module, func)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_top_help())
        return 0 if argv else 2
    name = argv[0]
    if name not in SUBCOMMANDS:
        import difflib
        hint = difflib.get_close_matches(name, list(SUBCOMMANDS), n=1)
        print(f"cell: unknown command {name!r}" + (f" (did you mean {hint[0]!r}?)" if hint else ""),
              file=sys.stderr)
        print(_top_help(), file=sys.stderr)
        return 2
    try:
        add = _load(name)
    except (ImportError, AttributeError) as e:
        print(f"cell {name}: this command is not available ({type(e).__name__}: {e})", file=sys.stderr)
        return 2
    parser = argparse.ArgumentParser(prog="cell")
    sub = parser.add_subparsers(dest="command", required=True)
    add(sub)
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # argparse printed the usage error
        return int(e.code) if isinstance(e.code, int) else 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"cell {name}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())

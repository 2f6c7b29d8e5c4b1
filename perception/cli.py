"""Command line for the perception tools: powder, synth, train, evaluate.

    python -m perception.cli powder part.stl --method enhanced --amount 0.3 -o out.stl
    python -m perception.cli synth data/perception/train_enhanced --n 2000 --pool enhanced
    python -m perception.cli train --data data/perception/train_enhanced --out runs/perception/default
    python -m perception.cli evaluate --model models/maskrcnn_default.pt --data data/perception/test_insole

The same subcommands are reachable as `cell powder|synth|train|evaluate` through cell/cli.py.
"""
from __future__ import annotations

import argparse
import sys


def _modules():
    from perception import evaluate, powder_sim, train
    from perception.synth import generate

    return {"powder": powder_sim, "synth": generate, "train": train, "evaluate": evaluate}


def add_subcommand(subparsers, only: tuple[str, ...] | None = None) -> None:
    """Add the perception subcommands (all, or those named in `only`) to an argparse subparsers."""
    for name, mod in _modules().items():
        if only is None or name in only:
            mod.add_subcommand(subparsers)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="perception", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    add_subcommand(sub)
    args = parser.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

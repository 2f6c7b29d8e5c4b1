"""`cell validate FILE...`: check trees and cell configs with the same machinery; print all
problems (file:line:col: message [path]); exit 1 if any file has an error."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from .cellconfig import check_cell_config
from .diagnostics import Problems
from .treeload import load_tree
from .yamlsrc import load_file

CONFIG_KEYS = {"devices", "tick_hz", "clock", "stations", "world", "safety"}


def kind_of(path: str) -> str:
    """'tree' or 'cell': a mapping with `root` is a tree; one with cell keys is a cell config."""
    doc = load_file(path, Problems())
    if isinstance(doc, dict):
        if "root" in doc:
            return "tree"
        if CONFIG_KEYS & set(doc):
            return "cell"
    return "cell" if Path(path).parent.name == "cells" else "tree"


def validate_files(files: list[str], cell: str | None = None, params: dict | None = None
                   ) -> dict[str, Problems]:
    out: dict[str, Problems] = {}
    kinds = stations = None
    if cell:
        cfg, probs = check_cell_config(cell)
        out[cell] = probs
        kinds = cfg.device_kinds if cfg is not None else None
        stations = set(cfg.stations or {}) if cfg is not None else None
    for f in files:
        if f == cell:
            continue
        if kind_of(f) == "cell":
            _, probs = check_cell_config(f)
        else:
            probs = load_tree(f, params, device_kinds=kinds, cell_file=cell or "cell config",
                              subtree_ok=True, stations=stations).problems
        out[f] = probs
    return out


def add_subcommand(subparsers: Any) -> None:
    p = subparsers.add_parser("validate", help="check trees and cell configs",
                              description="Validate tree and cell config files; print every problem.")
    p.add_argument("files", nargs="+", help="tree or cell config YAML files")
    p.add_argument("--cell", help="also check the trees' device names against this cell config")
    p.add_argument("-p", dest="params", action="append", metavar="NAME=VALUE", help="tree parameter")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_validate)


def cmd_validate(args: Any) -> int:
    from .runner import parse_params
    try:
        params = parse_params(args.params)
    except ValueError as e:
        print(f"cell validate: {e}", file=sys.stderr)
        return 2
    results = validate_files(args.files, args.cell, params)
    n_err = sum(len(p.errors) for p in results.values())
    if args.json:
        print(json.dumps({f: [x.to_dict() for x in p.sorted()] for f, p in results.items()}, indent=2))
    else:
        for f, probs in results.items():
            if probs.items:
                print(probs.format())
            else:
                print(f"{f}: ok")
        if n_err:
            bad = sum(1 for p in results.values() if p.errors)
            print(f"{n_err} error{'s' if n_err != 1 else ''} in {bad} file{'s' if bad != 1 else ''}",
                  file=sys.stderr)
    return 1 if n_err else 0

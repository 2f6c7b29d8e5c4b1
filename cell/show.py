"""`cell show TREE`: the tree as ASCII, and as DOT / SVG / PNG.

DOT is written by us (no graphviz Python package needed). SVG/PNG use graphviz's `dot` program when
it is installed; otherwise PNG/SVG are drawn with matplotlib (a simple layered layout).
"""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

from .treeload import NodeSpec, TreeSpec, load_tree

SYMBOL = {"sequence": "->", "reactive_sequence": "->*", "selector": "?", "fallback": "?",
          "reactive_selector": "?*", "parallel": "=>"}


def label(n: NodeSpec) -> str:
    f = n.fields
    if n.type == "leaf":
        params = n.params.model_dump(exclude_unset=True) if n.params is not None else {}
        ps = ", ".join(f"{k}={v!r}" for k, v in params.items())
        name = n.name if n.name == n.behavior.name else f"{n.name}: {n.behavior.name}"
        return f"{name}({ps})"
    extra = ""
    if f is not None:
        if n.type in ("sequence", "selector", "fallback"):
            extra = "" if f.memory else " reactive"
        elif n.type == "parallel":
            extra = f" success={f.success}"
        elif n.type == "retry":
            extra = f" x{f.attempts}"
        elif n.type in ("timeout", "delay"):
            extra = f" {f.seconds:g} s"
        elif n.type == "repeat":
            extra = " until failure" if f.until_failure else f" x{f.count}"
        elif n.type == "guard":
            from .nodes import describe_condition
            extra = f" [{describe_condition(f.key, f.op, f.value)}, {f.check}]"
        elif n.type == "run_once":
            extra = f" then {f.then}"
    sym = SYMBOL.get(n.type, "")
    head = n.type if n.name == n.type else f"{n.name}: {n.type}"
    return f"{sym + ' ' if sym else ''}{head}{extra}"


def short_label(n: NodeSpec) -> str:
    """Two short lines for drawings: name, and type (or behaviour)."""
    if n.type == "leaf":
        return n.name if n.name == n.behavior.name else f"{n.name}\n{n.behavior.name}"
    full = label(n)
    head = full.split(" [")[0] if n.type == "guard" else full
    return head.replace(": ", "\n", 1)


def ascii_tree(root: NodeSpec) -> str:
    lines: list[str] = []

    def rec(n: NodeSpec, prefix: str, last: bool, top: bool) -> None:
        where = f"  ({Path(n.src.file).name}:{n.src.line})"
        lines.append((prefix + ("`-- " if last else "|-- ") if not top else "") + label(n) + where)
        kid_prefix = prefix + ("    " if last else "|   ") if not top else ""
        for i, c in enumerate(n.children):
            rec(c, kid_prefix, i == len(n.children) - 1, False)

    rec(root, "", True, True)
    return "\n".join(lines)


def _esc(s: str) -> str:
    return s.replace("\\", "\\\\").replace('"', '\\"')


def to_dot(spec: TreeSpec) -> str:
    out = [f'digraph "{_esc(spec.name)}" {{', '  rankdir=TB; node [fontname="Helvetica", fontsize=10];']
    ids: dict[int, str] = {}
    for i, n in enumerate(spec.root.walk()):
        ids[id(n)] = f"n{i}"
        if n.type == "leaf":
            shape, style = "box", 'style="rounded,filled", fillcolor="#e8f0fe"'
        elif n.type in SYMBOL:
            shape, style = "box", 'style=filled, fillcolor="#f1f3f4"'
        else:
            shape, style = "ellipse", 'style=filled, fillcolor="#fef7e0"'
        out.append(f'  n{i} [label="{_esc(label(n))}", shape={shape}, {style}];')
    for n in spec.root.walk():
        for c in n.children:
            out.append(f"  {ids[id(n)]} -> {ids[id(c)]};")
    out.append("}")
    return "\n".join(out) + "\n"


def draw_matplotlib(spec: TreeSpec, out: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos: dict[int, tuple[float, float]] = {}
    next_x = [0.0]

    def place(n: NodeSpec, depth: int) -> float:
        if not n.children:
            x = next_x[0]
            next_x[0] += 1.0
        else:
            xs = [place(c, depth + 1) for c in n.children]
            x = (xs[0] + xs[-1]) / 2
        pos[id(n)] = (x, -depth)
        return x

    place(spec.root, 0)
    nodes = list(spec.root.walk())
    width = max(6.0, next_x[0] * 1.3)
    depth = max(-y for _, y in pos.values()) + 1
    fig, ax = plt.subplots(figsize=(min(width, 60), 1.2 * depth + 1))
    for n in nodes:
        for c in n.children:
            (x0, y0), (x1, y1) = pos[id(n)], pos[id(c)]
            ax.plot([x0, x1], [y0, y1], color="#888", lw=0.8, zorder=1)
    for n in nodes:
        x, y = pos[id(n)]
        color = "#e8f0fe" if n.type == "leaf" else ("#f1f3f4" if n.type in SYMBOL else "#fef7e0")
        ax.text(x, y, short_label(n), ha="center", va="center", fontsize=8, zorder=2,
                bbox=dict(boxstyle="round,pad=0.3", fc=color, ec="#555", lw=0.6))
    ax.set_axis_off()
    ax.set_xlim(-1, next_x[0])
    ax.set_ylim(-depth + 0.5, 0.5)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def render(spec: TreeSpec, out: str, fmt: str) -> str:
    """Write `out` as svg/png; returns which tool drew it."""
    dot = shutil.which("dot")
    if dot:
        proc = subprocess.run([dot, f"-T{fmt}", "-o", out], input=to_dot(spec), text=True,
                              capture_output=True, timeout=60)
        if proc.returncode == 0:
            return "graphviz"
    draw_matplotlib(spec, out)
    return "matplotlib (graphviz 'dot' not found)"


def add_subcommand(subparsers: Any) -> None:
    p = subparsers.add_parser("show", help="print a tree; write DOT/SVG/PNG",
                              description="Print TREE as ASCII and optionally write it as DOT/SVG/PNG.")
    p.add_argument("tree")
    p.add_argument("-p", dest="params", action="append", metavar="NAME=VALUE", help="tree parameter")
    p.add_argument("--dot", metavar="OUT.dot")
    p.add_argument("--svg", metavar="OUT.svg")
    p.add_argument("--png", metavar="OUT.png")
    p.set_defaults(func=cmd_show)


def cmd_show(args: Any) -> int:
    from .runner import parse_params
    try:
        params = parse_params(args.params)
    except ValueError as e:
        print(f"cell show: {e}", file=sys.stderr)
        return 2
    spec = load_tree(args.tree, params, subtree_ok=True)
    if spec.problems or spec.root is None:
        print(spec.problems.format(), file=sys.stderr)
        print("cell show: the tree has errors (see above)", file=sys.stderr)
        return 1
    print(ascii_tree(spec.root))
    print(f"{spec.root.count()} nodes")
    try:
        if args.dot:
            Path(args.dot).write_text(to_dot(spec))
            print(f"wrote {args.dot}")
        for fmt in ("svg", "png"):
            out = getattr(args, fmt)
            if out:
                how = render(spec, out, fmt)
                print(f"wrote {out} ({how})")
    except OSError as e:
        print(f"cell show: cannot write: {e}", file=sys.stderr)
        return 1
    return 0

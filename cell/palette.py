"""`cell behaviors`: the palette of registered behaviours (params, ports, devices, docs)."""
from __future__ import annotations

import json
import sys
from typing import Any

from .behavior import REGISTRY, spec_fields
from . import registry
from .registry import load_behaviors
from .treeload import CONTROL_TYPES


def type_str(ann: Any) -> str:
    """A readable type: float, int | None, one of 'a'/'b', list[float]."""
    import typing
    origin, args = typing.get_origin(ann), typing.get_args(ann)
    if origin is typing.Literal:
        return "one of " + "/".join(repr(a) for a in args)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        return " | ".join("None" if a is type(None) else type_str(a) for a in args)
    if origin is not None:
        inner = ", ".join(type_str(a) for a in args)
        return f"{getattr(origin, '__name__', str(origin))}[{inner}]" if inner else getattr(origin, "__name__", str(origin))
    if ann is typing.Any:
        return "any"
    return getattr(ann, "__name__", str(ann))


def _params(spec: Any) -> list[dict]:
    out = spec_fields(spec)
    for p in out:
        f = spec.params.model_fields[p["name"]]
        p["type"] = type_str(f.annotation)
        if not f.is_required():
            p["default"] = f.get_default(call_default_factory=True)
    return out


def palette() -> list[dict]:
    load_behaviors()
    out = []
    for name in sorted(REGISTRY):
        spec = REGISTRY[name]
        out.append({
            "name": name, "source": spec.source, "module": spec.cls.__module__,
            "doc": spec.doc,
            "params": _params(spec),
            "ports": {p: {"direction": port.direction,
                          "type": getattr(port.type, "__name__", str(port.type)),
                          "required": port.required, "doc": port.doc}
                      for p, port in spec.ports.items()},
            "devices": {r: getattr(t, "__name__", str(t)) for r, t in spec.devices.items()},
        })
    return out


def _range(checks: dict) -> str:
    lo = next((f"{'>=' if k == 'ge' else '>'}{v:g}" for k, v in checks.items() if k in ("ge", "gt")), "")
    hi = next((f"{'<=' if k == 'le' else '<'}{v:g}" for k, v in checks.items() if k in ("le", "lt")), "")
    return " ".join(x for x in (lo, hi) if x)


def format_palette(items: list[dict], controls: bool = True) -> str:
    lines = []
    for b in items:
        lines.append(f"{b['name']}  ({b['module']})")
        if b["doc"]:
            lines.append("    " + " ".join(b["doc"].split("\n\n")[0].split()))
        for p in b["params"]:
            default = "required" if p["required"] else f"default {p['default']!r}"
            unit = f" [{p['unit']}]" if p["unit"] else ""
            rng = _range(p["checks"])
            lines.append(f"    param {p['name']}: {p['type']}{unit} {default}"
                         f"{' range ' + rng if rng else ''}{' - ' + p['doc'] if p['doc'] else ''}")
        for name, port in b["ports"].items():
            req = ", required" if port["required"] and port["direction"] == "in" else ""
            lines.append(f"    port  {name}: {port['direction']} {port['type']}{req}"
                         f"{' - ' + port['doc'] if port['doc'] else ''}")
        for role, iface in b["devices"].items():
            lines.append(f"    device {role}: {iface}")
    if controls:
        lines.append("")
        lines.append("control nodes:")
        for name, ct in CONTROL_TYPES.items():
            fields = [f for f in ct.fields.model_fields if f != "name"]
            lines.append(f"  {name:<18} {ct.doc}" + (f"  (fields: {', '.join(fields)})" if fields else ""))
    for mod, err in registry.load_errors.items():
        lines.append(f"warning: behaviour module {mod} failed to import: {err}")
    return "\n".join(lines)


def add_subcommand(subparsers: Any) -> None:
    p = subparsers.add_parser("behaviors", help="list registered behaviours",
                              description="List every registered behaviour with its parameters "
                                          "(type, unit, range, default, doc), ports and devices.")
    p.add_argument("names", nargs="*", help="only these behaviours")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_behaviors)


def cmd_behaviors(args: Any) -> int:
    items = palette()
    if args.names:
        known = {b["name"] for b in items}
        missing = [n for n in args.names if n not in known]
        if missing:
            from .diagnostics import closest
            for n in missing:
                print(f"cell behaviors: no behaviour {n!r}{closest(n, known)}", file=sys.stderr)
            return 1
        items = [b for b in items if b["name"] in args.names]
    if args.json:
        print(json.dumps(items, indent=2, default=str))
    else:
        print(format_palette(items, controls=not args.names))
    return 0

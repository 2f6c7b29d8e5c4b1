"""`cell schema`: a JSON Schema of the tree format generated from the registry, for editors.

Point an editor's YAML plug-in at it (e.g. VS Code's redhat.vscode-yaml:
`"yaml.schemas": {"tree.schema.json": "trees/*.yaml"}`) to get completion of node types,
behaviour names and parameters with their docs while typing. It is a convenience, not the
validator: `cell validate` checks much more (dataflow, includes, ranges with messages, devices).
"""
from __future__ import annotations

import json
import sys
from typing import Any

from .behavior import REGISTRY
from .registry import load_behaviors
from .treeload import CONTROL_TYPES, PARAM_TYPES

REF_STR = {"type": "string", "pattern": r"\$\{[^}]+\}", "description": "a ${parameter} reference"}


def _wrap_props(schema: dict) -> dict:
    """Let every parameter also be a ${...} string (substituted before validation)."""
    props = {}
    for name, prop in schema.get("properties", {}).items():
        wrapped = {"anyOf": [prop, REF_STR]}
        for k in ("description", "default", "title"):
            if k in prop:
                wrapped[k] = prop[k]
        props[name] = wrapped
    return props


def tree_schema() -> dict:
    load_behaviors()
    defs: dict[str, Any] = {}
    node_refs = []
    bare = []
    node = {"$ref": "#/definitions/node"}
    for ctype, ct in CONTROL_TYPES.items():
        body_schema = ct.fields.model_json_schema(ref_template="#/definitions/{model}")
        defs.update(body_schema.pop("$defs", {}))
        props = _wrap_props(body_schema)
        required = list(body_schema.get("required", []))
        if ct.arity == "children":
            props["children"] = {"type": "array", "items": node, "description": "child nodes"}
            required.append("children")
        elif ct.arity == "child":
            props["child"] = node
            required.append("child")
        body = {"type": "object", "properties": props, "additionalProperties": False,
                "description": ct.doc}
        if required:
            body["required"] = required
        if ctype == "include":
            body = {"anyOf": [body, {"type": "string", "description": "file to include"}]}
        defs[f"n_{ctype}"] = {"type": "object", "properties": {ctype: body}, "required": [ctype],
                              "additionalProperties": False, "description": ct.doc}
        node_refs.append({"$ref": f"#/definitions/n_{ctype}"})
    for name, spec in sorted(REGISTRY.items()):
        ps = spec.params.model_json_schema(ref_template="#/definitions/{model}")
        defs.update(ps.pop("$defs", {}))
        props = _wrap_props(ps)
        props["name"] = {"type": "string", "description": "node name (unique in the file)"}
        if spec.ports:
            props["ports"] = {"type": "object", "additionalProperties": False,
                              "properties": {p: {"type": "string", "description": f"{port.direction}: {port.doc}"}
                                             for p, port in spec.ports.items()},
                              "description": "port -> blackboard key"}
        if spec.devices:
            props["devices"] = {"type": "object", "additionalProperties": False,
                                "properties": {r: {"type": "string", "description": getattr(t, "__name__", str(t))}
                                               for r, t in spec.devices.items()},
                                "description": "role -> device name in the cell config"}
        body = {"type": ["object", "null"], "properties": props, "additionalProperties": False,
                "description": spec.doc}
        if ps.get("required"):
            body["required"] = ps["required"]
        defs[f"b_{name}"] = {"type": "object", "properties": {name: body}, "required": [name],
                             "additionalProperties": False, "description": spec.doc}
        node_refs.append({"$ref": f"#/definitions/b_{name}"})
        if not ps.get("required"):
            bare.append(name)
    node_refs.append({"type": "string", "enum": bare, "description": "a behaviour with default parameters"})
    defs["node"] = {"anyOf": node_refs}
    param_decl = {"anyOf": [
        {"type": "object", "additionalProperties": False,
         "properties": {"type": {"enum": list(PARAM_TYPES)}, "default": {}, "doc": {"type": "string"}}},
        {"type": ["number", "string", "boolean", "array", "null"], "description": "default value"}]}
    return {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": "cell behaviour tree",
        "type": "object",
        "properties": {
            "tree": {"type": "string"}, "doc": {"type": "string"},
            "params": {"type": "object", "additionalProperties": param_decl},
            "blackboard": {"type": "object"},
            "root": node,
        },
        "required": ["root"],
        "additionalProperties": False,
        "definitions": defs,
    }


def add_subcommand(subparsers: Any) -> None:
    p = subparsers.add_parser("schema", help="write a JSON Schema of the tree format (for editors)",
                              description="JSON Schema of trees generated from the registered behaviours.")
    p.add_argument("--out", metavar="FILE", help="write here instead of stdout")
    p.set_defaults(func=cmd_schema)


def cmd_schema(args: Any) -> int:
    text = json.dumps(tree_schema(), indent=1, default=str)
    if args.out:
        try:
            with open(args.out, "w", encoding="utf-8") as f:
                f.write(text + "\n")
        except OSError as e:
            print(f"cell schema: cannot write {args.out}: {e}", file=sys.stderr)
            return 2
        print(f"wrote {args.out}")
    else:
        print(text)
    return 0

"""YAML with source positions: every mapping, list and scalar knows its file, line and column.

We compose the YAML node graph with PyYAML's safe machinery (no tags beyond the core schema, no
object construction) and convert it ourselves into `LMap` / `LList` containers that carry the
position of each key and value. Validation code can then point at the exact line of a bad value.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml
from yaml.constructor import SafeConstructor
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

from .diagnostics import Problems, Src


class LMap(dict):
    """A dict with `src` (where the mapping starts), `key_src[k]` and `val_src[k]`."""

    src: Src
    key_src: dict
    val_src: dict

    def loc(self, key: Any) -> Src:
        return self.val_src.get(key, self.src)

    def kloc(self, key: Any) -> Src:
        return self.key_src.get(key, self.src)


class LList(list):
    """A list with `src` and `item_src[i]`."""

    src: Src
    item_src: list

    def loc(self, i: int) -> Src:
        return self.item_src[i] if 0 <= i < len(self.item_src) else self.src


def _src(node: Node, file: str) -> Src:
    m = node.start_mark
    return Src(file, m.line + 1, m.column + 1)


class _Builder:
    def __init__(self, file: str, problems: Problems):
        self.file = file
        self.problems = problems
        self.constructor = SafeConstructor()
        self.scalar = dict(SafeConstructor.yaml_constructors)

    def build(self, node: Node) -> Any:
        if isinstance(node, ScalarNode):
            make = self.scalar.get(node.tag)
            if make is not None:  # direct call: skips construct_object's bookkeeping
                return make(self.constructor, node)
            return self.constructor.construct_object(node, deep=True)
        if isinstance(node, SequenceNode):
            out = LList(self.build(n) for n in node.value)
            out.src = _src(node, self.file)
            out.item_src = [_src(n, self.file) for n in node.value]
            return out
        if isinstance(node, MappingNode):
            out = LMap()
            out.src = _src(node, self.file)
            out.key_src, out.val_src = {}, {}
            for knode, vnode in node.value:
                if knode.tag == "tag:yaml.org,2002:merge":
                    self.problems.add(_src(knode, self.file), "YAML merge keys (<<) are not supported")
                    continue
                key = self.build(knode)
                if isinstance(key, (LMap, LList)):
                    self.problems.add(_src(knode, self.file), "a mapping key must be a plain value")
                    continue
                if key in out:
                    self.problems.add(_src(knode, self.file),
                                      f"duplicate key {key!r} (first at line "
                                      f"{out.key_src[key].line})")
                    continue
                out[key] = self.build(vnode)
                out.key_src[key] = _src(knode, self.file)
                out.val_src[key] = _src(vnode, self.file)
            return out
        raise TypeError(node)


# libyaml's parser when PyYAML was built with it (about 10x faster than the pure-Python one; the
# node graph and its marks are the same)
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def load_text(text: str, file: str, problems: Problems) -> Any:
    """Parse YAML text; syntax errors go to `problems` (with their line) and return None."""
    try:
        node = yaml.compose(text, Loader=_LOADER)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        src = Src(file, mark.line + 1, mark.column + 1) if mark else Src(file)
        what = " ".join(x for x in (e.context, e.problem) if x)
        problems.add(src, f"YAML syntax error: {what}")
        return None
    except yaml.YAMLError as e:
        problems.add(Src(file), f"YAML error: {e}")
        return None
    if node is None:
        return None
    try:
        return _Builder(file, problems).build(node)
    except yaml.constructor.ConstructorError as e:
        mark = e.problem_mark
        problems.add(Src(file, mark.line + 1, mark.column + 1) if mark else Src(file),
                     f"YAML value error: {e.problem}")
        return None


def load_file(path: str | Path, problems: Problems) -> Any:
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        problems.add(Src(str(path)), "file not found")
        return None
    except (OSError, UnicodeDecodeError) as e:
        problems.add(Src(str(path)), f"cannot read file: {e}")
        return None
    return load_text(text, str(path), problems)


def plain(value: Any) -> Any:
    """Strip positions: LMap/LList -> dict/list (recursively)."""
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [plain(v) for v in value]
    return value


def locate(value: Any, loc: tuple, default: Src) -> Src:
    """The source position of a pydantic error location inside located data."""
    src = getattr(value, "src", default)
    cur = value
    for part in loc:
        if isinstance(cur, LMap) and part in cur:
            src = cur.loc(part)
            cur = cur[part]
        elif isinstance(cur, LList) and isinstance(part, int) and 0 <= part < len(cur):
            src = cur.loc(part)
            cur = cur[part]
        else:
            break
    return src


def type_name(value: Any) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, int):
        return "integer"
    if isinstance(value, float):
        return "number"
    if isinstance(value, str):
        return "string"
    if isinstance(value, dict):
        return "mapping"
    if isinstance(value, list):
        return "list"
    if value is None:
        return "null"
    return type(value).__name__

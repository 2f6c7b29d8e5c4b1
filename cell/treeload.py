"""Load and validate a YAML tree into a `NodeSpec` tree (no devices needed).

A tree file:

    tree: decake            # optional name
    doc: one line
    params:                 # tree-level parameters, referenced below as ${name}
      brush_time_s: {type: float, default: 10.0, doc: "brushing time per side"}
      side: bottom          # shorthand: default value, type inferred
    blackboard:             # initial blackboard values (keys count as written for dataflow)
      /bin/count: 0
    root:
      sequence:
        name: main
        children:
          - Wait: {seconds: "${brush_time_s}"}
          - include: {file: brush_side.yaml, params: {side: top}}

A node is a one-key mapping `{TYPE: BODY}`; TYPE is a control node (sequence, selector, parallel,
retry, timeout, repeat, delay, run_once, inverter, force_success, force_failure, guard, include)
or a registered behaviour name. Every problem found is collected with file:line:col and tree path.
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .behavior import BehaviorParams, BehaviorSpec
from .diagnostics import Problems, Src, ValidationFailed, closest
from . import registry as _registry
from .registry import load_behaviors
from .yamlsrc import LList, LMap, load_file, locate, plain, type_name

# --------------------------------------------------------------------------------------------
# control node schemas (validated with pydantic, like behaviour params)


class _Fields(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: Optional[str] = None


class SequenceFields(_Fields):
    memory: bool = Field(True, description="resume at the RUNNING child (false: re-tick from the first)")


class ReactiveFields(_Fields):
    pass


class ParallelFields(_Fields):
    success: Union[Literal["all", "one"], int] = Field(
        "all", description="'all', 'one' or the number of children that must succeed")


class RetryFields(_Fields):
    attempts: int = Field(..., ge=1, description="tries in all (1 = no retry)")


class TimeoutFields(_Fields):
    seconds: float = Field(..., gt=0, description="halt the child and fail after this time (s)")


class RepeatFields(_Fields):
    count: Optional[int] = Field(None, ge=1, description="successes needed; SUCCESS after that")
    until_failure: bool = Field(False, description="repeat until the child fails (returns FAILURE)")


class DelayFields(_Fields):
    seconds: float = Field(..., ge=0, description="wait this long before ticking the child (s)")


class RunOnceFields(_Fields):
    then: Literal["same", "success"] = Field(
        "same", description="after the first completion return the same status / SUCCESS")


class GuardFields(_Fields):
    key: str = Field(..., min_length=1, description="blackboard key")
    op: Literal["==", "!=", "<", "<=", ">", ">=", "in", "not_in", "exists", "missing",
                "true", "false"] = "=="
    value: Any = None
    check: Literal["entry", "every_tick"] = Field(
        "every_tick", description="check once on entry, or every tick (halting the child)")


class PlainFields(_Fields):
    pass


class IncludeFields(_Fields):
    file: str
    params: dict = Field(default_factory=dict)


@dataclass(frozen=True)
class ControlType:
    fields: type[BaseModel]
    arity: str  # "children" | "child" | "none"
    doc: str


CONTROL_TYPES: dict[str, ControlType] = {
    "sequence": ControlType(SequenceFields, "children", "tick children in order; fail at the first failure"),
    "reactive_sequence": ControlType(ReactiveFields, "children", "sequence that re-ticks earlier children every tick"),
    "selector": ControlType(SequenceFields, "children", "try children in order; succeed at the first success"),
    "fallback": ControlType(SequenceFields, "children", "alias of selector"),
    "reactive_selector": ControlType(ReactiveFields, "children", "selector that re-checks higher priorities every tick"),
    "parallel": ControlType(ParallelFields, "children", "tick all children each tick; success policy"),
    "retry": ControlType(RetryFields, "child", "re-run a failing child up to `attempts` times"),
    "timeout": ControlType(TimeoutFields, "child", "halt the child and fail after `seconds`"),
    "repeat": ControlType(RepeatFields, "child", "run the child `count` times, or until it fails"),
    "delay": ControlType(DelayFields, "child", "wait `seconds` before starting the child"),
    "run_once": ControlType(RunOnceFields, "child", "run the child once per run; afterwards return its result"),
    "inverter": ControlType(PlainFields, "child", "swap SUCCESS and FAILURE"),
    "force_success": ControlType(PlainFields, "child", "FAILURE becomes SUCCESS"),
    "force_failure": ControlType(PlainFields, "child", "SUCCESS becomes FAILURE"),
    "guard": ControlType(GuardFields, "child", "run the child only while a blackboard condition holds"),
    "include": ControlType(IncludeFields, "none", "insert another tree file with its own params"),
}
LEAF_KEYS = ("name", "ports", "devices")
TOP_KEYS = ("tree", "doc", "params", "blackboard", "root")
PARAM_TYPES = {"float": (float, int), "int": (int,), "str": (str,), "bool": (bool,),
               "list": (list,), "dict": (dict,), "any": (object,)}


# --------------------------------------------------------------------------------------------
# result types


@dataclass
class NodeSpec:
    """One validated node. `type` is a control type or 'leaf'."""

    type: str
    name: str
    path: str
    src: Src
    fields: Any = None                     # control fields model instance
    behavior: BehaviorSpec | None = None   # leaves
    params: BehaviorParams | None = None   # leaves
    ports: dict[str, str] = field(default_factory=dict)    # port -> blackboard key
    devices: dict[str, str] = field(default_factory=dict)  # role -> device name
    children: list["NodeSpec"] = field(default_factory=list)

    def walk(self):
        yield self
        for c in self.children:
            yield from c.walk()

    def count(self) -> int:
        return sum(1 for _ in self.walk())


@dataclass
class ParamDecl:
    name: str
    type: str
    default: Any
    required: bool
    doc: str
    src: Src


@dataclass
class TreeSpec:
    name: str
    file: str
    root: NodeSpec | None
    params: dict[str, ParamDecl]
    values: dict[str, Any]          # resolved parameter values of the top file
    blackboard: dict[str, Any]
    files: list[str]                # every file read (top + includes), for --watch and hashing
    problems: Problems
    content: str = ""               # text of the top file

    @property
    def ok(self) -> bool:
        return not self.problems

    def content_hash(self) -> str:
        h = hashlib.sha256()
        for f in self.files:
            try:
                h.update(Path(f).read_bytes())
            except OSError:
                pass
        return h.hexdigest()


def norm_key(key: str) -> str:
    """Blackboard keys are absolute in py_trees ('/target')."""
    key = str(key).strip()
    return key if key.startswith("/") else "/" + key


# --------------------------------------------------------------------------------------------
# parameters and ${...} substitution

_REF = re.compile(r"\$\{([^}]*)\}")


class _Unset:
    """Value of a declared parameter that was not given (already reported once)."""

    def __repr__(self) -> str:
        return "<unset>"


UNSET = _Unset()


def convert_param(text: str, type_: str) -> Any:
    """A CLI string (`-p k=v`) to the declared type; raises ValueError with an explanation."""
    if type_ == "float":
        return float(text)
    if type_ == "int":
        return int(text)
    if type_ == "bool":
        low = text.strip().lower()
        if low in ("true", "yes", "on", "1"):
            return True
        if low in ("false", "no", "off", "0"):
            return False
        raise ValueError(f"expected true/false, got {text!r}")
    if type_ == "str":
        return text
    value = yaml.safe_load(text)
    if type_ == "list" and not isinstance(value, list):
        raise ValueError(f"expected a YAML list like [1, 2], got {text!r}")
    if type_ == "dict" and not isinstance(value, dict):
        raise ValueError(f"expected a YAML mapping like {{a: 1}}, got {text!r}")
    return value


def _type_ok(value: Any, type_: str) -> bool:
    if type_ in ("float", "int") and isinstance(value, bool):
        return False
    return isinstance(value, PARAM_TYPES[type_])


def _infer_type(value: Any) -> str:
    for t in ("bool", "int", "float", "str", "list", "dict"):
        if _type_ok(value, t):
            return t
    return "any"


def substitute(value: Any, values: dict[str, Any], src: Src, problems: Problems, path: str) -> Any:
    """Replace ${name} in every string below `value`, keeping source positions."""
    if isinstance(value, LMap):
        out = LMap()
        out.src, out.key_src, out.val_src = value.src, value.key_src, value.val_src
        for k, v in value.items():
            out[k] = substitute(v, values, value.loc(k), problems, path)
        return out
    if isinstance(value, LList):
        out = LList(substitute(v, values, value.loc(i), problems, path) for i, v in enumerate(value))
        out.src, out.item_src = value.src, value.item_src
        return out
    if isinstance(value, str) and "${" in value:
        whole = _REF.fullmatch(value.strip())
        if whole:  # the whole scalar is one reference: keep the parameter's type
            name = whole.group(1).strip()
            if name in values:
                return value if values[name] is UNSET else values[name]
            problems.add(src, f"undefined parameter ${{{name}}}{closest(name, values)}", path)
            return value

        def rep(m: re.Match) -> str:
            name = m.group(1).strip()
            if name in values:
                return m.group(0) if values[name] is UNSET else str(values[name])
            problems.add(src, f"undefined parameter ${{{name}}}{closest(name, values)}", path)
            return m.group(0)

        return _REF.sub(rep, value)
    return value


def _declare_params(raw: Any, file: str, problems: Problems) -> dict[str, ParamDecl]:
    decls: dict[str, ParamDecl] = {}
    if raw is None:
        return decls
    if not isinstance(raw, LMap):
        problems.add(getattr(raw, "src", Src(file)), "'params' must be a mapping of name: {type, default, doc}")
        return decls
    for name, body in raw.items():
        src = raw.kloc(name)
        if not isinstance(name, str) or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
            problems.add(src, f"parameter name {name!r} must be an identifier")
            continue
        if isinstance(body, LMap) and ("type" in body or "default" in body or "doc" in body):
            unknown = [k for k in body if k not in ("type", "default", "doc")]
            for k in unknown:
                problems.add(body.kloc(k), f"unknown key {k!r} in parameter {name!r} "
                             f"(expected type, default, doc){closest(str(k), ['type', 'default', 'doc'])}")
            has_default = "default" in body
            default = plain(body.get("default"))
            type_ = body.get("type") or (_infer_type(default) if has_default else "any")
            if type_ not in PARAM_TYPES:
                problems.add(body.loc("type"), f"unknown parameter type {type_!r} "
                             f"(expected one of {', '.join(PARAM_TYPES)}){closest(str(type_), PARAM_TYPES)}")
                type_ = "any"
            if has_default and default is not None and not _type_ok(default, type_):
                problems.add(body.loc("default"), f"default of {name!r} should be {type_}, "
                             f"got {type_name(default)} {default!r}")
            decls[name] = ParamDecl(name, type_, default, not has_default, str(body.get("doc", "")), src)
        else:
            value = plain(body)
            decls[name] = ParamDecl(name, _infer_type(value), value, False, "", src)
    return decls


def _resolve_values(decls: dict[str, ParamDecl], given: dict[str, Any], given_src: dict[str, Src],
                    from_cli: bool, where: Src, problems: Problems, path: str,
                    subtree_ok: bool = False) -> dict[str, Any]:
    values = {n: d.default for n, d in decls.items() if not d.required}
    for name, val in given.items():
        src = given_src.get(name, where)
        if name not in decls:
            problems.add(src, f"unknown parameter {name!r}{closest(name, decls)}"
                         + ("" if decls else " (this tree declares no parameters)"), path)
            continue
        d = decls[name]
        if from_cli and isinstance(val, str) and d.type != "str":
            try:
                val = convert_param(val, d.type)
            except (ValueError, yaml.YAMLError) as e:
                problems.add(src, f"parameter {name!r} is {d.type}: {e}", path)
                continue
        if val is not None and not _type_ok(val, d.type):
            problems.add(src, f"parameter {name!r} should be {d.type}, got {type_name(val)} {val!r}", path)
            continue
        values[name] = val
    for name, d in decls.items():
        if d.required and name not in values:
            if subtree_ok:
                problems.add(d.src, f"parameter {name!r} has no default: an include or -p must give it",
                             path, severity="warning")
            else:
                problems.add(where, f"parameter {name!r} has no default and was not given"
                             f" (declared at line {d.src.line})", path)
            values[name] = UNSET
    return values


# --------------------------------------------------------------------------------------------
# the loader


class _Loader:
    def __init__(self, problems: Problems, registry: dict[str, BehaviorSpec], subtree_ok: bool = False):
        self.problems = problems
        self.subtree_ok = subtree_ok
        self.registry = registry
        self.files: list[str] = []
        self.stack: list[Path] = []
        self.bb_all: dict[str, Any] = {}  # initial blackboard of the top file and every include
        self.tree_name: str | None = None

    # one file (top level or included)
    def load_file(self, path: Path, given: dict, given_src: dict, from_cli: bool, where: Src,
                  tree_path: str, name_override: str | None = None
                  ) -> tuple[NodeSpec | None, dict, dict, dict, str]:
        p = path.resolve()
        if p in self.stack:
            chain = " -> ".join(s.name for s in self.stack + [p])
            self.problems.add(where, f"include cycle: {chain}", tree_path)
            return None, {}, {}, {}, ""
        self.stack.append(p)
        try:
            if str(path) not in self.files:
                self.files.append(str(path))
            doc = load_file(path, self.problems)
            file = str(path)
            if doc is None:
                if not self.problems.errors or all(e.src.file != file for e in self.problems.errors):
                    self.problems.add(Src(file), "empty tree file (expected a mapping with 'root')")
                return None, {}, {}, {}, ""
            if not isinstance(doc, LMap):
                self.problems.add(getattr(doc, "src", Src(file)),
                                  "a tree file must be a mapping with 'root' (and optional tree, doc, params, blackboard)")
                return None, {}, {}, {}, ""
            for k in doc:
                if k not in TOP_KEYS:
                    self.problems.add(doc.kloc(k), f"unknown top-level key {k!r}{closest(str(k), TOP_KEYS)}"
                                      f" (expected {', '.join(TOP_KEYS)})")
            if len(self.stack) == 1 and isinstance(doc.get("tree"), str):
                self.tree_name = doc["tree"]
            decls = _declare_params(doc.get("params"), file, self.problems)
            values = _resolve_values(decls, given, given_src, from_cli, where, self.problems, tree_path,
                                     subtree_ok=self.subtree_ok and not self.stack[:-1])
            bb_raw = doc.get("blackboard") or {}
            blackboard: dict[str, Any] = {}
            if not isinstance(bb_raw, dict):
                self.problems.add(doc.loc("blackboard"), "'blackboard' must be a mapping key: value")
            else:
                bb = substitute(bb_raw, values, doc.loc("blackboard"), self.problems, tree_path)
                blackboard = {norm_key(k): plain(v) for k, v in bb.items()}
                self.bb_all.update(blackboard)
            if "root" not in doc:
                self.problems.add(doc.src, "missing 'root' (the tree's top node)")
                return None, decls, values, blackboard, ""
            root_raw = substitute(doc["root"], values, doc.loc("root"), self.problems, tree_path)
            names: dict[str, Src] = {}
            root = self.node(root_raw, doc.loc("root"), tree_path, names, name_override)
            return root, decls, values, blackboard, file
        finally:
            self.stack.pop()

    def node(self, raw: Any, src: Src, parent_path: str, names: dict[str, Src],
             name_override: str | None = None, sibling_names: dict | None = None) -> NodeSpec | None:
        if isinstance(raw, str) and (raw in self.registry or raw in CONTROL_TYPES):
            raw_type, body, tsrc, bsrc = raw, LMap(), src, src  # bare `- Succeed`
            body.src, body.key_src, body.val_src = src, {}, {}
        elif isinstance(raw, LMap) and len(raw) == 1:
            raw_type = next(iter(raw))
            body, tsrc, bsrc = raw[raw_type], raw.kloc(raw_type), raw.loc(raw_type)
            if body is None:
                body = LMap()
                body.src, body.key_src, body.val_src = bsrc, {}, {}
        else:
            what = (f"a mapping with {len(raw)} keys ({', '.join(map(str, raw))})"
                    if isinstance(raw, dict) else f"{type_name(raw)} {raw!r}")
            self.problems.add(getattr(raw, "src", src),
                              f"expected a node: a one-key mapping {{TYPE: {{...}}}}, got {what}", parent_path)
            return None
        if not isinstance(raw_type, str):
            self.problems.add(tsrc, f"node type must be a name, got {raw_type!r}", parent_path)
            return None
        if raw_type == "include" and isinstance(body, str):  # shorthand: include: file.yaml
            b = LMap(file=body)
            b.src, b.key_src, b.val_src = bsrc, {"file": bsrc}, {"file": bsrc}
            body = b
        if not isinstance(body, LMap):
            self.problems.add(bsrc, f"the body of {raw_type!r} must be a mapping, got {type_name(body)}",
                              parent_path)
            return None
        if raw_type in CONTROL_TYPES:
            return self.control(raw_type, body, tsrc, parent_path, names, name_override, sibling_names)
        if raw_type in self.registry:
            return self.leaf(raw_type, body, tsrc, parent_path, names, name_override, sibling_names)
        self.problems.add(tsrc, f"unknown node type or behaviour {raw_type!r}"
                          f"{closest(raw_type, list(CONTROL_TYPES) + list(self.registry))}"
                          f"{_import_failures()}", parent_path)
        return None

    def _name(self, body: LMap, default: str, parent_path: str, names: dict[str, Src],
              name_override: str | None, sibling_names: dict | None) -> tuple[str, str]:
        explicit = body.get("name")
        name = name_override or (str(explicit) if explicit not in (None, "") else default)
        if explicit not in (None, "") and not name_override:
            if "/" in name:
                self.problems.add(body.loc("name"), f"node name {name!r} must not contain '/'", parent_path)
            if name in names:
                self.problems.add(body.loc("name"), f"duplicate node name {name!r} (first used at line "
                                  f"{names[name].line})", parent_path)
            else:
                names[name] = body.loc("name")
        if sibling_names is not None:  # make auto names unique among siblings: Wait, Wait#2
            base, n = name, sibling_names.get(name, 0)
            sibling_names[base] = n + 1
            if n:
                name = f"{base}#{n + 1}"
        return name, f"{parent_path}/{name}" if parent_path else name

    def _fields(self, model: type[BaseModel], data: dict, body: LMap, src: Src, path: str, what: str):
        try:
            return model.model_validate(data)
        except ValidationError as e:
            self._pydantic_problems(e, body, src, path, what, model)
            return None

    def _pydantic_problems(self, e: ValidationError, body: LMap, src: Src, path: str, what: str,
                           model: type[BaseModel]) -> None:
        fields = list(model.model_fields)
        for err in e.errors():
            loc = err["loc"]
            key = loc[0] if loc else None
            where = body.kloc(key) if err["type"] == "extra_forbidden" else locate(body, loc, src)
            if err["type"] == "extra_forbidden":
                msg = f"unknown parameter {key!r} for {what}{closest(str(key), fields)}"
                if not fields:
                    msg += f" ({what} takes no parameters)"
            elif err["type"] == "missing":
                f = model.model_fields.get(key)
                doc = f" ({f.description})" if f is not None and f.description else ""
                msg = f"missing parameter {key!r} for {what}{doc}"
                where = src
            else:
                field_s = ".".join(str(x) for x in loc)
                got = err.get("input")
                msg = f"{what}.{field_s}: {err['msg']} (got {type_name(got)} {got!r})"
            self.problems.add(where, msg, path)

    def control(self, type_: str, body: LMap, src: Src, parent_path: str, names: dict[str, Src],
                name_override: str | None, sibling_names: dict | None) -> NodeSpec | None:
        ct = CONTROL_TYPES[type_]
        if type_ == "include":
            return self.include(body, src, parent_path, names, sibling_names)
        name, path = self._name(body, type_, parent_path, names, name_override, sibling_names)
        data = {k: plain(v) for k, v in body.items() if k not in ("children", "child")}
        for k in ("children", "child"):
            if k in body and (ct.arity != k):
                want = ct.arity if ct.arity != "none" else "no children"
                self.problems.add(body.kloc(k), f"{type_} takes {want!r}, not {k!r}", path)
        fields = self._fields(ct.fields, data, body, src, path, type_)
        spec = NodeSpec(type=type_, name=name, path=path, src=src, fields=fields)
        siblings: dict[str, int] = {}
        if ct.arity == "children":
            kids = body.get("children")
            if kids is None:
                self.problems.add(src, f"{type_} needs 'children' (a list of nodes)", path)
            elif not isinstance(kids, LList):
                self.problems.add(body.loc("children"), f"'children' must be a list of nodes, got {type_name(kids)}", path)
            else:
                if not kids:
                    self.problems.add(body.loc("children"), f"{type_} has no children", path)
                for i, k in enumerate(kids):
                    c = self.node(k, kids.loc(i), path, names, None, siblings)
                    if c is not None:
                        spec.children.append(c)
        elif ct.arity == "child":
            kid = body.get("child")
            if kid is None:
                self.problems.add(src, f"{type_} needs 'child' (one node)", path)
            else:
                if isinstance(kid, LList):
                    self.problems.add(body.loc("child"), f"'child' is one node; wrap several in a sequence", path)
                else:
                    c = self.node(kid, body.loc("child"), path, names, None, siblings)
                    if c is not None:
                        spec.children.append(c)
        if type_ == "repeat" and fields is not None:
            if (fields.count is None) == (not fields.until_failure):
                self.problems.add(src, "repeat needs exactly one of 'count: N' or 'until_failure: true'", path)
        if type_ == "parallel" and fields is not None and isinstance(fields.success, int):
            n = len(body.get("children") or [])
            if not 1 <= fields.success <= max(n, 1):
                self.problems.add(body.loc("success"), f"parallel success={fields.success} but it has {n} children", path)
        return spec

    def include(self, body: LMap, src: Src, parent_path: str, names: dict[str, Src],
                sibling_names: dict | None) -> NodeSpec | None:
        data = {k: plain(v) for k, v in body.items()}
        fields = self._fields(IncludeFields, data, body, src, parent_path, "include")
        if fields is None:
            return None
        base = Path(src.file).parent
        target = (base / fields.file) if not Path(fields.file).is_absolute() else Path(fields.file)
        if not target.exists():
            self.problems.add(body.loc("file"), f"included file {fields.file!r} not found "
                              f"(looked in {base})", parent_path)
            return None
        pbody = body.get("params")
        given_src = {k: pbody.kloc(k) for k in pbody} if isinstance(pbody, LMap) else {}
        name = fields.name or target.stem
        # reserve the include's name among siblings/explicit names like any other node
        name, _ = self._name(body, name, parent_path, names, None, sibling_names)
        # the included root takes the include's name, so paths (and messages) read main/brush_top/...
        root, _, _, _, _ = self.load_file(target, dict(fields.params), given_src, False, body.loc("file"),
                                          parent_path, name_override=name)
        return root

    def leaf(self, type_: str, body: LMap, src: Src, parent_path: str, names: dict[str, Src],
             name_override: str | None, sibling_names: dict | None) -> NodeSpec | None:
        spec_b = self.registry[type_]
        name, path = self._name(body, type_, parent_path, names, name_override, sibling_names)
        pdata = {k: plain(v) for k, v in body.items() if k not in LEAF_KEYS}
        ok = True
        # YAML gives typed scalars: refuse quoted numbers/booleans instead of silently coercing
        for k, v in pdata.items():
            f = spec_b.params.model_fields.get(k)
            if (f is not None and isinstance(v, str) and f.annotation in (int, float, bool)
                    and "${" not in v):  # an undefined ${...} was reported already
                self.problems.add(body.loc(k), f"{type_}.{k} should be "
                                  f"{f.annotation.__name__}, got string {v!r}", path)
                ok = False
        params = None
        if any(isinstance(v, str) and "${" in v for v in pdata.values()):
            ok = False  # undefined reference, already reported
        try:
            if ok:
                params = spec_b.params.model_validate(pdata)
        except ValidationError as e:
            self._pydantic_problems(e, body, src, path, type_, spec_b.params)
        ports: dict[str, str] = {}
        raw_ports = body.get("ports") or {}
        if not isinstance(raw_ports, dict):
            self.problems.add(body.loc("ports"), "'ports' must map port name -> blackboard key", path)
            raw_ports = {}
        for p, key in raw_ports.items():
            if p not in spec_b.ports:
                self.problems.add(raw_ports.kloc(p) if isinstance(raw_ports, LMap) else src,
                                  f"{type_} has no port {p!r}{closest(str(p), spec_b.ports)}"
                                  + ("" if spec_b.ports else f" ({type_} declares no ports)"), path)
            elif not isinstance(key, str) or not key.strip():
                self.problems.add(raw_ports.loc(p), f"port {p!r} must map to a blackboard key (string)", path)
            else:
                ports[p] = norm_key(key)
        for p in spec_b.ports:
            ports.setdefault(p, norm_key(p))
        devices: dict[str, str] = {}
        raw_dev = body.get("devices") or {}
        if not isinstance(raw_dev, dict):
            self.problems.add(body.loc("devices"), "'devices' must map role -> device name", path)
            raw_dev = {}
        for r, dname in raw_dev.items():
            if r not in spec_b.devices:
                self.problems.add(raw_dev.kloc(r) if isinstance(raw_dev, LMap) else src,
                                  f"{type_} uses no device role {r!r}{closest(str(r), spec_b.devices)}", path)
            else:
                devices[r] = str(dname)
        for r in spec_b.devices:
            devices.setdefault(r, r)
        return NodeSpec(type="leaf", name=name, path=path, src=src, behavior=spec_b, params=params,
                        ports=ports, devices=devices)


def _concrete(t: Any) -> bool:
    return isinstance(t, type) and t is not object


def _compatible(written: Any, read: Any) -> bool:
    """Can a value declared `written` be read as `read`? Unknown (non-class) types always can."""
    if not (_concrete(written) and _concrete(read)):
        return True
    if read is float and written is int:
        return True
    return issubclass(written, read)


def _tname(t: Any) -> str:
    return getattr(t, "__name__", str(t))


def _dataflow(root: NodeSpec, initial: set[str], problems: Problems, severity: str = "error") -> None:
    """A required input port must be written by a node earlier in the tree (pre-order) or be in
    the initial blackboard. Later writers are named in the message (they only help next cycle).
    Where writer and reader both declare a class for the port, the types must be compatible."""
    order = [n for n in root.walk() if n.type == "leaf"]
    writers: dict[str, list[NodeSpec]] = {}
    for n in order:
        for key, _ in _writes(n):
            writers.setdefault(key, []).append(n)
    written: dict[str, list[tuple[NodeSpec, Any]]] = {k: [] for k in initial}
    for n in order:
        for p, port in n.behavior.ports.items():
            if port.direction not in ("in", "inout"):
                continue
            key = n.ports[p]
            if key not in written:
                if port.direction == "in" and port.required:
                    later = writers.get(key, [])
                    hint = (f"; written only later by {later[0].path} (line {later[0].src.line})"
                            if later else "; no node writes it")
                    extra = ("; this file is a subtree (it has parameters without default), so the "
                             "including tree may write it first" if severity == "warning" else "")
                    problems.add(n.src, f"{n.behavior.name} reads blackboard key {key!r} (port {p!r}) "
                                 f"that no earlier node can have written{hint}{extra}", n.path,
                                 severity=severity)
                continue
            typed = [(w, t) for w, t in written[key] if _concrete(t)]
            if _concrete(port.type) and typed and not any(_compatible(t, port.type) for _, t in typed):
                w, t = typed[-1]
                problems.add(n.src, f"{n.behavior.name} reads {key!r} (port {p!r}) as {_tname(port.type)} "
                             f"but {w.path} (line {w.src.line}) writes it as {_tname(t)}", n.path,
                             severity=severity)
        for key, t in _writes(n):
            written.setdefault(key, []).append((n, t))


def _writes(n: NodeSpec) -> list[tuple[str, Any]]:
    """(key, declared type) of every blackboard write of a leaf (ports, then static_writes)."""
    keys = [(n.ports[p], port.type) for p, port in n.behavior.ports.items()
            if port.direction in ("out", "inout")]
    extra = getattr(n.behavior.cls, "static_writes", None)
    if extra is not None and n.params is not None:
        keys += [(norm_key(k), object) for k in extra(n.params)]
    return keys


def check_devices(root: NodeSpec, device_kinds: dict[str, str], cell_file: str, problems: Problems) -> None:
    """Leaves' device names exist in the cell config and serve the interface the role needs."""
    for n in root.walk():
        if n.type != "leaf":
            continue
        for role, dname in n.devices.items():
            want = n.behavior.devices[role]
            if dname not in device_kinds:
                problems.add(n.src, f"{n.behavior.name} needs device {dname!r} (role {role!r}) but "
                             f"{cell_file} has no such device{closest(dname, device_kinds)}"
                             f" (have: {', '.join(sorted(device_kinds)) or 'none'})", n.path)
                continue
            kind = device_kinds[dname]
            want_kind = getattr(want, "kind", None)
            if kind and want_kind and want_kind != "device" and kind != want_kind:
                problems.add(n.src, f"{n.behavior.name} role {role!r} needs a {want_kind} but device "
                             f"{dname!r} is a {kind}", n.path)


STATION_PARAMS = ("station", "region", "next_station", "clear_station")  # behaviour params that name a station


def check_stations(root: NodeSpec, stations: set[str], cell_file: str, problems: Problems) -> None:
    """Leaves' station parameters (`station`, `region`, `next_station`) name stations of the cell
    config (`stations:`), so a typo or a station missing from one cell fails before anything moves."""
    for n in root.walk():
        if n.type != "leaf" or n.params is None:
            continue
        for field in STATION_PARAMS:
            name = getattr(n.params, field, None)
            if isinstance(name, str) and name and name not in stations:
                problems.add(n.src, f"{n.behavior.name} {field} {name!r}: {cell_file} has no such "
                             f"station{closest(name, stations)} (have: {', '.join(sorted(stations)) or 'none'})",
                             n.path)


def load_tree(path: str | Path, params: dict[str, Any] | None = None, *, from_cli: bool = True,
              device_kinds: dict[str, str] | None = None, cell_file: str = "cell config",
              registry: dict[str, BehaviorSpec] | None = None, subtree_ok: bool = False,
              stations: set[str] | None = None) -> TreeSpec:
    """Load and validate a tree. Never raises for bad input: check `spec.problems`.
    `subtree_ok`: the file may be a subtree, so parameters without default are only warnings."""
    problems = Problems()
    reg = registry if registry is not None else load_behaviors()
    loader = _Loader(problems, reg, subtree_ok)
    p = Path(path)
    given = dict(params or {})
    root, decls, values, blackboard, _ = loader.load_file(
        p, given, {k: Src("-p", 0, 0) for k in given}, from_cli, Src(str(p), 1, 1), "")
    # also collect initial blackboards of included files: they count as written
    if root is not None:
        # a file validated alone that declares parameters without default is a subtree: its
        # parent may write the keys it reads, so unknown writers are only warnings then
        is_subtree = subtree_ok and any(d.required for d in decls.values())
        _dataflow(root, set(loader.bb_all), problems, "warning" if is_subtree else "error")
    if root is not None and device_kinds is not None:
        check_devices(root, device_kinds, cell_file, problems)
    if root is not None and stations is not None:
        check_stations(root, stations, cell_file, problems)
    try:
        content = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):
        content = ""
    name = loader.tree_name or p.stem
    return TreeSpec(name=name, file=str(p), root=root, params=decls, values=values,
                    blackboard=loader.bb_all, files=loader.files, problems=problems, content=content)


def load_tree_or_raise(path: str | Path, params: dict[str, Any] | None = None, **kw: Any) -> TreeSpec:
    spec = load_tree(path, params, **kw)
    if spec.problems:
        raise ValidationFailed(spec.problems)
    return spec


def _import_failures() -> str:
    """A behaviour module that failed to import registers nothing: say so next to an unknown
    type, or a typo in the module reads as a typo in the tree."""
    errs = _registry.load_errors
    if not errs:
        return ""
    return " (behaviour modules that failed to import: " + "; ".join(
        f"{m}: {e}" for m, e in list(errs.items())[:3]) + ")"

"""Build a py_trees tree from a validated NodeSpec tree and a RunContext."""
from __future__ import annotations

from typing import Any

import py_trees
from py_trees.behaviour import Behaviour

from .nodes import CellParallel, ClockDelay, ClockTimeout, Guard, RunOnce
from .treeload import NodeSpec, norm_key


def build(spec: NodeSpec, context: Any) -> Behaviour:
    """Construct the py_trees node for `spec` (recursively). Every node gets `cell_path` (its path
    in the tree, used by the journal) and `cell_type` (node type or behaviour name)."""
    kids = [build(c, context) for c in spec.children]
    f = spec.fields
    t = spec.type
    clock = context.clock
    if t == "leaf":
        node = spec.behavior.cls(spec.name, spec.params, context, port_keys=dict(spec.ports),
                                 device_names=dict(spec.devices))
        node.cell_type = spec.behavior.name
    elif t in ("sequence", "reactive_sequence"):
        node = py_trees.composites.Sequence(spec.name, memory=(t == "sequence" and f.memory), children=kids)
    elif t in ("selector", "fallback", "reactive_selector"):
        node = py_trees.composites.Selector(spec.name, memory=(t != "reactive_selector" and f.memory),
                                            children=kids)
    elif t == "parallel":
        node = CellParallel(spec.name, success=f.success, children=kids)
    elif t == "retry":
        node = py_trees.decorators.Retry(spec.name, kids[0], num_failures=f.attempts)
    elif t == "timeout":
        node = ClockTimeout(spec.name, kids[0], f.seconds, clock, context)
    elif t == "repeat":
        node = py_trees.decorators.Repeat(spec.name, kids[0], num_success=-1 if f.until_failure else f.count)
    elif t == "delay":
        node = ClockDelay(spec.name, kids[0], f.seconds, clock)
    elif t == "run_once":
        node = RunOnce(spec.name, kids[0], then=f.then)
    elif t == "inverter":
        node = py_trees.decorators.Inverter(spec.name, kids[0])
    elif t == "force_success":
        node = py_trees.decorators.FailureIsSuccess(spec.name, kids[0])
    elif t == "force_failure":
        node = py_trees.decorators.SuccessIsFailure(spec.name, kids[0])
    elif t == "guard":
        node = Guard(spec.name, kids[0], norm_key(f.key), f.op, f.value,
                     every_tick=(f.check == "every_tick"), context=context)
    else:  # the loader only produces the types above
        raise ValueError(f"cannot build node type {t!r}")
    if t != "leaf":
        node.cell_type = t
    node.cell_path = spec.path
    node._jstat = py_trees.common.Status.INVALID  # last journaled status (runner hot path)
    return node


def all_nodes(root: Behaviour) -> list[Behaviour]:
    return list(root.iterate())

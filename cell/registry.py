"""The behaviour palette: built-in modules plus the `cell.behaviors` entry-point group.

Behaviours register themselves with `@behavior` (cell/behavior.py) when their module is imported.
We import the built-ins and every module that an installed package declares in the entry-point
group; a module that fails to import is reported (not fatal), so one broken plug-in does not stop
a cell whose trees do not use it.
"""
from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from .behavior import REGISTRY, BehaviorSpec

BUILTIN_MODULES = ("behaviors.generic",)
GROUP = "cell.behaviors"

_loaded = False
load_errors: dict[str, str] = {}  # module -> why it failed to import


def load_behaviors(force: bool = False) -> dict[str, BehaviorSpec]:
    """Import built-in and plug-in behaviour modules once; return the registry."""
    global _loaded
    if _loaded and not force:
        return REGISTRY
    modules = list(BUILTIN_MODULES)
    try:
        for ep in entry_points(group=GROUP):
            if ep.value not in modules:
                modules.append(ep.value)
    except Exception as e:  # a broken distribution's metadata must not stop the executive
        load_errors["<entry points>"] = str(e)
    for mod in modules:
        try:
            importlib.import_module(mod.partition(":")[0])
        except Exception as e:  # noqa: BLE001 -- plug-in code may raise anything on import
            load_errors[mod] = f"{type(e).__name__}: {e}"
    _loaded = True
    return REGISTRY

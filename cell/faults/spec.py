"""Fault scenario files (`faults/*.yaml`): schema, loading with file:line problems, validation.

    scenario: seal_loss_second_brush
    doc: "drop the vacuum seal during the second brushing of part 3"
    faults:
      - type: vacuum_seal_loss                     # cell.faults.catalog.FAULT_TYPES
        when: {on_start: brush_2/brush, part: 3}   # exactly one trigger, see When
        duration_s: 0.5                            # world/device faults: how long it stays active
      - type: ft_dropout
        when: {probability: 0.01, per: ft.wrench}  # 1 % of F/T reads (seeded)

Validated like trees and cell configs (cell.yamlsrc + pydantic): every problem is reported with
its file:line:col, an unknown fault type or key gets a 'did you mean'; nothing runs if any fails.
"""
from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ..diagnostics import Problems, Src, ValidationFailed, closest
from ..yamlsrc import LList, LMap, load_file, plain
from .catalog import FAULT_TYPES


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class When(_Strict):
    """When a fault fires. Exactly one of at_s, on_start, on_call, probability."""

    at_s: Optional[float] = Field(None, ge=0, le=1e6, description="at this clock time (s)")
    on_start: Optional[str] = Field(None, min_length=1,
                                    description="when a node starts (its name or a path suffix)")
    on_call: Optional[str] = Field(None, pattern=r"^[A-Za-z_][\w]*\.[A-Za-z_]\w*$",
                                   description="on the nth call of DEVICE.METHOD")
    probability: Optional[float] = Field(None, gt=0, le=1,
                                         description="per call of `per` (seeded)")
    per: Optional[str] = Field(None, pattern=r"^[A-Za-z_][\w]*\.[A-Za-z_]\w*$",
                               description="DEVICE.METHOD the probability applies to")
    nth: int = Field(1, ge=1, le=100000, description="which start / call fires it")
    part: Optional[Union[int, str]] = Field(None, description="only while this part is held "
                                            "(3 or 'part-3')")
    delay_s: float = Field(0.0, ge=0, le=3600, description="fire this long after the trigger")
    max_count: int = Field(1, ge=1, le=100000, description="probability: stop after this many")

    @model_validator(mode="after")
    def _one_trigger(self) -> "When":
        given = [k for k in ("at_s", "on_start", "on_call", "probability") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("exactly one of at_s, on_start, on_call, probability is needed"
                             + (f" (got {', '.join(given)})" if given else ""))
        if self.probability is not None and not self.per:
            raise ValueError("probability needs `per: DEVICE.METHOD` (the call it applies to)")
        if self.per and self.probability is None:
            raise ValueError("`per` only goes with probability")
        return self

    @property
    def part_tag(self) -> str | None:
        if self.part is None:
            return None
        return self.part if isinstance(self.part, str) else f"part-{self.part}"


class FaultSpec(_Strict):
    type: str
    when: When
    device: Optional[str] = Field(None, min_length=1, description="target device (default: the "
                                  "cell's device of the fault's kind)")
    duration_s: Optional[float] = Field(None, ge=0, le=3600,
                                        description="how long it stays active (default per type)")
    params: dict[str, Any] = Field(default_factory=dict)
    name: Optional[str] = None

    @property
    def ftype(self):
        return FAULT_TYPES[self.type]

    def duration(self) -> float | None:
        return self.duration_s if self.duration_s is not None else self.ftype.default_duration_s

    def param(self, key: str) -> Any:
        if key in self.params:
            return self.params[key]
        return self.ftype.params[key][0]


class Scenario(_Strict):
    scenario: str = Field(..., min_length=1)
    doc: str = ""
    faults: list[FaultSpec] = Field(..., min_length=1)

    _file: str = ""
    _text: str = ""

    @property
    def file(self) -> str:
        return self._file

    def content_hash(self) -> str:
        return hashlib.sha256(self._text.encode()).hexdigest()


def check_scenario(path: str | Path) -> tuple[Scenario | None, Problems]:
    """Load and validate a scenario file; never raises for bad input."""
    from ..cellconfig import _pydantic  # the same pydantic -> file:line reporting as cell configs

    problems = Problems()
    file = str(path)
    try:
        doc = load_file(path, problems)
    except Exception as e:  # noqa: BLE001 -- unreadable file, odd encoding: report, do not raise
        problems.add(Src(file), f"cannot read the fault file: {type(e).__name__}: {e}")
        return None, problems
    if problems:
        return None, problems
    if not isinstance(doc, LMap):
        problems.add(getattr(doc, "src", Src(file)),
                     "a fault file must be a mapping with `scenario:` and `faults:`")
        return None, problems
    faults = doc.get("faults")
    # fault types and their params first: those messages are the most useful ones
    if isinstance(faults, LList):
        for i, f in enumerate(faults):
            if not isinstance(f, LMap):
                continue
            t = f.get("type")
            if isinstance(t, str) and t not in FAULT_TYPES:
                problems.add(f.loc("type"), f"unknown fault type {t!r}{closest(t, FAULT_TYPES)} "
                             f"(known: {', '.join(sorted(FAULT_TYPES))})", f"faults.{i}.type")
            elif isinstance(t, str) and isinstance(f.get("params"), LMap):
                known = FAULT_TYPES[t].params
                for k in f["params"]:
                    if k not in known:
                        problems.add(f["params"].kloc(k), f"fault {t!r} has no parameter {k!r}"
                                     f"{closest(str(k), known)} (has: {', '.join(known) or 'none'})",
                                     f"faults.{i}.params.{k}")
                    elif not isinstance(f["params"][k], (int, float)) or isinstance(f["params"][k], bool):
                        if not isinstance(known[k][0], str):
                            problems.add(f["params"].loc(k), f"fault {t!r} parameter {k!r} must be "
                                         f"a number, got {f['params'][k]!r}", f"faults.{i}.params.{k}")
    data = plain(doc)
    sc = None
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as e:
        errs = [err for err in e.errors()
                if not (len(err["loc"]) >= 3 and err["loc"][0] == "faults" and err["loc"][2] == "type"
                        and problems)]
        if errs:
            _pydantic(problems, _Errors(errs, e), doc, doc.src, (), "fault file",
                      list(Scenario.model_fields), Scenario)
    if sc is not None and not problems:
        sc._file = file
        try:
            sc._text = Path(path).read_text(encoding="utf-8")
        except OSError:
            sc._text = ""
        return sc, problems
    return None, problems


class _Errors:
    """A ValidationError's errors(), filtered (duck type for cellconfig._pydantic)."""

    def __init__(self, errors: list, original: ValidationError):
        self._errors = errors
        self.title = original.title

    def errors(self) -> list:
        return self._errors


def load_scenario(path: str | Path) -> Scenario:
    sc, problems = check_scenario(path)
    if problems or sc is None:
        raise ValidationFailed(problems)
    return sc


def check_against_cell(sc: Scenario, device_kinds: dict[str, str]) -> Problems:
    """Targets exist in the cell: the named device, or a device of the fault's kind."""
    problems = Problems()
    for i, f in enumerate(sc.faults):
        t = f.ftype
        src = Src(sc.file)
        if f.device is not None and f.device not in device_kinds:
            problems.add(src, f"fault {i} ({f.type}): no device {f.device!r} in the cell"
                         f"{closest(f.device, device_kinds)}", f"faults.{i}.device")
        elif f.device is None and t.layer == "device" and t.device_kind is not None:
            if t.device_kind not in device_kinds.values():
                problems.add(src, f"fault {i} ({f.type}): the cell has no {t.device_kind} device",
                             f"faults.{i}")
        elif f.device is None and t.layer in ("device", "emulator") and t.device_kind is None:
            problems.add(src, f"fault {i} ({f.type}): say which device (`device:`)", f"faults.{i}")
        for key in ("on_call", "per"):
            target = getattr(f.when, key)
            if target and target.split(".")[0] not in device_kinds:
                dev = target.split(".")[0]
                problems.add(src, f"fault {i} ({f.type}): when.{key}: no device {dev!r} in the cell"
                             f"{closest(dev, device_kinds)}", f"faults.{i}.when.{key}")
    return problems

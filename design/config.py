"""FCSO configuration: a YAML file validated with pydantic; every error names file:line.

Lengths are given in millimetres at this edge (field names end in _mm) and converted to metres
by `Config.si()`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal, Optional

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator


class ConfigError(Exception):
    """A config file problem; str() is a list of 'file:line: message' lines."""


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PoseSpec(_M):
    count: Optional[int] = Field(None, ge=1, le=12, description="N_p, chosen at random")
    indices: Optional[list[int]] = Field(None, description="chosen poses (rank in trimesh list)")
    seed: int = 0
    min_probability: float = Field(0.0, ge=0.0, lt=1.0)

    @model_validator(mode="after")
    def _one(self):
        if self.count is None and self.indices is None:
            self.count = 1
        if self.count is not None and self.indices is not None and self.count != len(self.indices):
            raise ValueError("give either count or indices (or a count equal to len(indices))")
        return self


class PartSpec(_M):
    name: str
    source: str = Field(description="bunny | intricate_cube | l_shape | path to an STL/OBJ (mm)")
    scale_to_mm: Optional[tuple[float, float, float]] = None
    poses: PoseSpec = PoseSpec()


class SampleSpec(_M):
    length_mm: float = Field(20.0, gt=0, description="L")
    width_mm: float = Field(20.0, gt=0, description="W")
    thickness_mm: float = Field(5.0, gt=0, description="T")
    penetration_mm: float = Field(4.0, gt=0, description="D, 0 < D < T")
    stride_mm: float = Field(4.0, gt=0)
    slide_axes: list[Literal["lateral", "vertical"]] = ["lateral", "vertical"]
    closing_axes: list[Literal["x", "y"]] = ["x", "y"]

    @model_validator(mode="after")
    def _d_lt_t(self):
        if not self.penetration_mm < self.thickness_mm:
            raise ValueError("penetration_mm (D) must be smaller than thickness_mm (T)")
        return self


class GripperSpec(_M):
    opening_mm: float = Field(50.0, gt=0, description="Robotiq Hand-E: 50 mm stroke")
    finger_stl: Optional[str] = Field(None, description="flat finger STL (mm, finger frame); "
                                                        "default: built-in Hand-E-like finger")
    finger_width_mm: float = Field(20.0, gt=0)
    finger_thickness_mm: float = Field(6.0, gt=0)
    finger_length_mm: float = Field(60.0, gt=0)


class FilterSpec(_M):
    volume_ratio_threshold: float = Field(0.1, ge=0, le=1, description="th")
    block_factor: float = Field(1.5, gt=0, description="K")
    normal_cluster_deg: float = Field(10.0, gt=0, lt=90)


class FeasibilitySpec(_M):
    min_contact_area_mm2: float = Field(40.0, ge=0)
    table_clearance_mm: float = Field(2.0, ge=0)
    approach_clearance_mm: float = Field(0.5, ge=0)


class SearchSpec(_M):
    max_pairs_per_pose: Optional[int] = Field(3, ge=1, description="best N_s kept per pose")
    overlap_max: float = Field(0.25, ge=0, le=1, description="max window overlap between kept pairs")


class QualitySpec(_M):
    grid_mm: float = Field(0.5, gt=0)
    contact_tolerance_mm: float = Field(0.2, ge=0)


class OutputSpec(_M):
    dir: str = "fcso_out"
    renders: bool = True


class Config(_M):
    parts: list[PartSpec] = Field(min_length=1)
    sample: SampleSpec = SampleSpec()
    gripper: GripperSpec = GripperSpec()
    filter: FilterSpec = FilterSpec()
    feasibility: FeasibilitySpec = FeasibilitySpec()
    search: SearchSpec = SearchSpec()
    quality: QualitySpec = QualitySpec()
    output: OutputSpec = OutputSpec()
    base_dir: str = Field(".", exclude=True)

    def resolve(self, path: str) -> str:
        """A path from the config, relative to the config file's folder."""
        p = Path(path)
        return str(p if p.is_absolute() else Path(self.base_dir) / p)


def _positions(node, path=()) -> dict:
    """Map each key path of a composed YAML node to its 1-based line."""
    out = {}
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            key = path + (k.value,)
            out[key] = k.start_mark.line + 1
            out.update(_positions(v, key))
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            out[path + (i,)] = v.start_mark.line + 1
            out.update(_positions(v, path + (i,)))
    return out


def _line_of(lines: dict, loc: tuple) -> int:
    loc = tuple(loc)
    while loc:
        if loc in lines:
            return lines[loc]
        loc = loc[:-1]
    return 1


def parse(text: str, file: str = "<config>") -> Config:
    """Validate YAML text; raises ConfigError listing every problem as file:line: message."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        line = mark.line + 1 if mark else 1
        raise ConfigError(f"{file}:{line}: YAML syntax error: {e.problem}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{file}:1: expected a mapping with at least 'parts:'")
    lines = _positions(node)
    try:
        cfg = Config.model_validate(data)
    except ValidationError as e:
        msgs = []
        for err in e.errors():
            loc = tuple(err["loc"])
            where = ".".join(str(p) for p in loc)
            msg = err["msg"]
            if err["type"] == "extra_forbidden":
                msg = "unknown key"
            elif err["type"] == "missing":
                msg = "required key missing"
            msgs.append(f"{file}:{_line_of(lines, loc)}: {where}: {msg}"
                        + (f" (got {err['input']!r})" if err["type"] not in
                           ("missing", "extra_forbidden") and not isinstance(err["input"], dict)
                           else ""))
        raise ConfigError("\n".join(msgs)) from None
    cfg.base_dir = str(Path(file).parent) if file != "<config>" else "."
    return cfg


def load(path: str | Path) -> Config:
    """Read and validate a config file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{p}: cannot read: {e.strerror or e}") from None
    return parse(text, str(p))

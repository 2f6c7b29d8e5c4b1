"""Cell configs (`cells/*.yaml`): load with line tracking, validate everything, build the devices.

Validated with the same machinery as trees (cell.yamlsrc + pydantic, problems with file:line:col):
the top-level schema below, the `world:` section against the simulator's own model
(`sim_drivers.world_config.WorldConfig`, when that package is installed), and every device's
`options` against its adapter's `Options` model (found through drivers.registry).
"""
from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Any, Callable, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError

from drivers.registry import CellResources, UnknownAdapter, adapter_class, available_adapters
from drivers.types import Pose

from .diagnostics import Problems, Src, ValidationFailed, closest
from .yamlsrc import LMap, load_file, locate, plain, type_name

Vec3 = tuple[float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Station(_Strict):
    """A named pose trees refer to (position in m, orientation as roll/pitch/yaw in degrees)."""

    position: Vec3
    rpy_deg: Vec3 = (0.0, 0.0, 0.0)
    size: Optional[Vec3] = Field(
        None, description="extent (x, y, z) of the station's volume (m); `position` is then the "
                          "centre of its floor (bins, brush area, flipper exit)")

    def pose(self) -> Pose:
        r, p, y = (math.radians(a) for a in self.rpy_deg)
        return Pose.from_xyz_rpy(*self.position, r, p, y)


class Safety(_Strict):
    workspace_min: Optional[Vec3] = Field(None, description="lower corner of the TCP box (m)")
    workspace_max: Optional[Vec3] = Field(None, description="upper corner of the TCP box (m)")
    max_tcp_speed: float = Field(1.0, gt=0, le=5.0, description="m/s")
    max_contact_force: float = Field(150.0, gt=0, le=2000.0, description="N")
    vacuum_loss: Literal["stop", "continue", "retract"] = "stop"
    # driver-layer monitors (drivers/safety.py)
    estop_input: Optional[str] = Field("estop", description="DigitalIO input of the e-stop")
    watchdog_s: dict[str, float] = Field(
        default_factory=lambda: {"default": 60.0, "camera": 10.0},
        description="longest a device job may run (s), per device name or kind, or `default`")
    ft_max_zero_drift: float = Field(10.0, gt=0, le=500, description="N between tares")
    ft_free_motion_limit: Optional[float] = Field(
        None, gt=0, le=500, description="N: a tared F/T reading above this during a transit move "
        "is a drifting zero or a collision (off when absent: set it once the tool's inertial and "
        "orientation loads are known to stay below it)")
    camera_min_valid: float = Field(0.2, ge=0, le=1, description="share of valid depth pixels")
    camera_max_noise: float = Field(0.006, gt=0, le=0.1, description="m, pixel-to-pixel depth noise")
    retract_m: float = Field(0.05, ge=0, le=0.3, description="vacuum_loss: retract lift (m)")


class DeviceEntry(_Strict):
    driver: str = Field(..., min_length=1, description="adapter name, e.g. sim.arm or ur.rtde")
    options: dict = Field(default_factory=dict)


class CellConfig(_Strict):
    name: str = Field(..., min_length=1)
    tick_hz: float = Field(50.0, gt=0, le=1000.0, description="executive tick rate (Hz)")
    # sim: lock-step; wall: real time; world: real time following the HIL device side's world
    # (cell/clock.py FollowerClock)
    clock: Literal["sim", "wall", "world"] = "sim"
    seed: int = 0
    world: Optional[dict] = None
    # optional motion planning (planning/planner.py PlanningConfig; validated when first used)
    planning: Optional[dict] = None
    stations: dict[str, Station] = Field(default_factory=dict)
    safety: Safety = Field(default_factory=Safety)
    devices: dict[str, DeviceEntry] = Field(default_factory=dict)

    _file: str = PrivateAttr("")
    _text: str = PrivateAttr("")
    _raw: Any = PrivateAttr(None)
    _kinds: dict = PrivateAttr(default_factory=dict)

    @property
    def file(self) -> str:
        return self._file

    @property
    def text(self) -> str:
        return self._text

    def content_hash(self) -> str:
        return hashlib.sha256(self._text.encode()).hexdigest()

    @property
    def device_kinds(self) -> dict[str, str]:
        """device name -> interface kind (arm, vacuum...), from the adapters' classes."""
        return dict(self._kinds)


def _fields_at(model: Any, loc: tuple) -> list[str]:
    """Field names of the (nested) pydantic model at `loc`, for 'did you mean' hints."""
    import typing
    cur = model
    for part in loc:
        if isinstance(part, int):
            continue
        f = getattr(cur, "model_fields", {}).get(part) if isinstance(cur, type) else None
        if f is None:
            return []
        ann = f.annotation
        cands = [a for a in (ann, *typing.get_args(ann)) if isinstance(a, type) and issubclass(a, BaseModel)]
        if not cands:
            args = typing.get_args(ann)  # dict[str, Station]: the value model
            cands = [a for a in args if isinstance(a, type) and issubclass(a, BaseModel)]
            if not cands:
                return []
        cur = cands[0]
    return list(getattr(cur, "model_fields", {}))


def _pydantic(problems: Problems, e: ValidationError, data: Any, base: Src, prefix: tuple,
              what: str, fields: list[str] | None = None, model: Any = None) -> None:
    for err in e.errors():
        loc = tuple(err["loc"])
        full = prefix + loc
        path = ".".join(str(x) for x in full)
        if err["type"] == "extra_forbidden":
            parent = locate(data, prefix + loc[:-1], base)
            container = data
            for part in prefix + loc[:-1]:
                container = container.get(part) if isinstance(container, dict) else None
            src = container.kloc(loc[-1]) if isinstance(container, LMap) else parent
            cands = fields if fields is not None and len(loc) == 1 else []
            if model is not None and len(loc) > 1:
                cands = _fields_at(model, tuple(x for x in loc[:-1] if not isinstance(x, int)))
            problems.add(src, f"unknown key {loc[-1]!r} in {what}{closest(str(loc[-1]), cands)}", path)
        elif err["type"] == "missing":
            where = ".".join(str(x) for x in loc[:-1])
            item = f"item {loc[-1]}" if isinstance(loc[-1], int) else repr(loc[-1])
            problems.add(locate(data, prefix + loc[:-1], base),
                         f"{what}{' ' + where if where else ''}: missing {item}", path)
        else:
            got = err.get("input")
            problems.add(locate(data, full, base),
                         f"{what} {'.'.join(map(str, loc))}: {err['msg']} (got {type_name(got)} {got!r})",
                         path)


def _world_model() -> type[BaseModel] | None:
    try:
        from sim_drivers.world_config import WorldConfig  # light: pydantic only
    except ImportError:
        return None
    return WorldConfig


def _planning_model() -> type[BaseModel] | None:
    try:
        from planning.config import PlanningConfig  # light: pydantic only
    except ImportError:
        return None
    return PlanningConfig


def load_cell_config(path: str | Path, *, check_adapters: bool = True) -> CellConfig:
    """Load and validate a cell config; raises ValidationFailed listing every problem."""
    cfg, problems = check_cell_config(path, check_adapters=check_adapters)
    if problems or cfg is None:
        raise ValidationFailed(problems)
    return cfg


def check_cell_config(path: str | Path, *, check_adapters: bool = True
                      ) -> tuple[CellConfig | None, Problems]:
    problems = Problems()
    file = str(path)
    doc = load_file(path, problems)
    if doc is None:
        if not problems:
            problems.add(Src(file), "empty cell config (expected name, tick_hz, clock, devices...)")
        return None, problems
    if not isinstance(doc, LMap):
        problems.add(getattr(doc, "src", Src(file)), "a cell config must be a mapping")
        return None, problems
    top_fields = list(CellConfig.model_fields)
    data = plain(doc)
    cfg = None
    try:
        cfg = CellConfig.model_validate(data)
    except ValidationError as e:
        _pydantic(problems, e, doc, doc.src, (), "cell config", top_fields, CellConfig)
    world = doc.get("world")
    clock = data.get("clock", "sim")
    if world is not None and clock in ("sim", "world"):
        model = _world_model()
        if model is not None and isinstance(world, dict):
            try:
                model.model_validate(plain(world))
            except ValidationError as e:
                _pydantic(problems, e, doc, doc.src, ("world",), "world", list(model.model_fields), model)
    planning = doc.get("planning")
    if isinstance(planning, dict):
        model = _planning_model()
        if model is not None:
            try:
                model.model_validate(plain(planning))
            except ValidationError as e:
                _pydantic(problems, e, doc, doc.src, ("planning",), "planning",
                          list(model.model_fields), model)
    kinds: dict[str, str] = {}
    devices = doc.get("devices")
    if isinstance(devices, LMap) and check_adapters:
        table = available_adapters()
        for dname, entry in devices.items():
            if not isinstance(entry, LMap) or not isinstance(entry.get("driver"), str):
                continue  # the top-level schema already reported it
            adapter = entry["driver"]
            if adapter not in table:
                problems.add(entry.loc("driver"), f"unknown adapter {adapter!r} for device {dname!r}"
                             f"{closest(adapter, table)}", f"devices.{dname}.driver")
                continue
            try:
                cls = adapter_class(adapter)
            except Exception as e:  # noqa: BLE001 -- a vendor SDK may raise anything on import
                problems.add(entry.loc("driver"), f"adapter {adapter!r} cannot be loaded: "
                             f"{type(e).__name__}: {e}", f"devices.{dname}.driver")
                continue
            kinds[dname] = getattr(cls, "kind", "device")
            opts_model = getattr(cls, "Options", None)
            options = entry.get("options") or {}
            if opts_model is not None and isinstance(options, dict):
                try:
                    opts_model.model_validate(plain(options))
                except ValidationError as e:
                    _pydantic(problems, e, doc, doc.src, ("devices", dname, "options"),
                              f"{adapter} options", list(opts_model.model_fields), opts_model)
            if clock in ("wall", "world") and adapter.startswith("sim."):
                problems.add(entry.loc("driver"), f"device {dname!r} uses simulated adapter {adapter!r} "
                             f"but the cell's clock is {clock!r} (simulated devices need clock: sim)",
                             f"devices.{dname}.driver")
    if cfg is not None:
        cfg._file, cfg._raw, cfg._kinds = file, doc, kinds
        try:
            cfg._text = Path(path).read_text(encoding="utf-8")
        except OSError:
            cfg._text = ""
    return cfg, problems


DeviceWrapper = Callable[[str, Any], Any]


def build_cell(config: CellConfig, clock: Any,
               device_wrappers: list[DeviceWrapper] | None = None,
               seed: int | None = None) -> tuple[dict[str, Any], CellResources]:
    """Construct every device through drivers.registry, wrap it (fault injection hooks), connect it.

    On failure, devices already built are closed and the error is re-raised: pydantic errors as
    ValidationFailed pointing at the config lines, driver errors unchanged."""
    from drivers.registry import create_device

    resources = CellResources(clock, config=config, seed=config.seed if seed is None else seed)
    devices: dict[str, Any] = {}
    # adapters that use another device of the cell (a Denso arm closing its force loop on the
    # wrist F/T) find it here by name once the cell is built
    resources.shared("devices", lambda: devices)
    try:
        for dname, entry in config.devices.items():
            try:
                dev = create_device(dname, entry.driver, entry.options, resources)
            except ValidationError as e:
                problems = Problems()
                raw = config._raw if config._raw is not None else {}
                base = getattr(raw, "src", Src(config.file))
                # the adapter validated its options, or the shared sim world validated `world:`
                title = getattr(e, "title", "")
                model = _world_model()
                prefix = ("world",) if model is not None and title == model.__name__ else ("devices", dname, "options")
                _pydantic(problems, e, raw, base, prefix, f"{entry.driver}")
                raise ValidationFailed(problems) from None
            except UnknownAdapter:
                problems = Problems()
                problems.add(Src(config.file), f"unknown adapter {entry.driver!r}"
                             f"{closest(entry.driver, available_adapters())}", f"devices.{dname}")
                raise ValidationFailed(problems) from None
            for wrap in device_wrappers or ():
                dev = wrap(dname, dev)
            devices[dname] = dev
        for dev in devices.values():
            dev.connect()
    except BaseException:
        close_cell(devices, resources)
        raise
    return devices, resources


def close_cell(devices: dict[str, Any], resources: CellResources | None) -> list[str]:
    """Close every device (each once, errors collected, never raised) and the shared resources."""
    errors = []
    for name, dev in reversed(list(devices.items())):
        try:
            dev.close()
        except Exception as e:  # noqa: BLE001 -- closing must go on for the other devices
            errors.append(f"{name}: {type(e).__name__}: {e}")
    if resources is not None:
        try:
            resources.close()
        except Exception as e:  # noqa: BLE001
            errors.append(f"resources: {type(e).__name__}: {e}")
    return errors

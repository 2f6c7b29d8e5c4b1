"""The fault injector: arms a scenario's faults on a run, fires them, and matches detections.

Wiring into `cell.runner.run_tree` (no tree changes):

    inj = FaultInjector([scenario], seed=7)
    run_tree(tree, cell, device_wrappers=[inj.device_wrapper], pre_tick_hooks=[inj.pre_tick],
             tick_hooks=[inj.tick_hook], on_run=inj.on_run)

- `device_wrapper` wraps every device a fault targets (or whose calls trigger one) in a
  `FaultProxy` that counts calls and applies the active device-level faults; it also finds the
  simulator's world (sim adapters carry `.world`) for world-level faults.
- `pre_tick` fires time triggers and pending delayed faults, clears expired ones, updates ramps.
- `tick_hook` sees which nodes started this tick (on_start triggers).
- `on_run` taps the run's event stream: every `failure`, `fault`, `part_state` and `safety` event
  is matched against the injected faults' signatures (cell.faults.catalog); the first match after
  an injection is journaled as `fault_detected` with the detecting node and the latency.

Journal events written: `fault_injected`, `fault_cleared`, `fault_detected`, `tree_nodes`.
"""
from __future__ import annotations

import dataclasses
import functools
import re
import zlib
from typing import Any, Callable

import numpy as np

from drivers.errors import Disconnected, DriverError, ProtectiveStop
from drivers.job import FailedJob, Job
from drivers.types import JobState

from .catalog import FAULT_TYPES
from .match import symptom_text
from .spec import FaultSpec, Scenario

MOTION_METHODS = {"move_joints", "move_linear", "execute_trajectory", "guarded_move", "force_path"}
DETECTING_KINDS = {"failure", "fault", "part_state", "safety", "localized"}


def add_event_tap(context: Any, fn: Callable[[str, dict], None]) -> None:
    """Call fn(kind, data) after every event the run's context emits (chains with other taps)."""
    original = context.emit

    def emit(kind: str, **data: Any) -> None:
        data.setdefault("t", context.clock.now())
        original(kind, **data)
        fn(kind, data)
    context.emit = emit


class Injection:
    """One armed fault of a scenario, and what happened to it."""

    def __init__(self, idx: int, scenario: str, spec: FaultSpec, rng: np.random.Generator):
        self.id = self.base_id = f"{scenario}#{idx}"
        self.scenario = scenario
        self.spec = spec
        self.type = FAULT_TYPES[spec.type]
        self.rng = rng
        self.device: str | None = spec.device
        self.state = "armed"          # armed -> pending (delay) -> active -> done
        self.fire_at: float | None = None
        self.t_fired: float | None = None
        self.t_clear: float | None = None
        self.fired = 0                # probability triggers: how many times fired
        self.starts = 0               # on_start: matching starts seen
        self.uses = 0                 # device faults: calls / captures affected so far
        self.detected_at: float | None = None
        self.detected_by: str | None = None
        self.t0_ramp = 0.0
        self.latched = False
        # segmentation false positive: the phantom's index in the segmenter's output, and what the
        # cell made of it: "rejected" (its checks said so), "chosen" (it is the pick target), "ignored"
        self.phantom_index: int | None = None
        self.phantom_fate: str | None = None

    @property
    def active(self) -> bool:
        return self.state == "active"


def _held_part() -> str | None:
    try:
        import py_trees
        return py_trees.blackboard.Blackboard.get("/held")
    except (KeyError, ImportError):
        return None


class FaultInjector:
    def __init__(self, scenarios: list[Scenario], seed: int = 0, detect_window_s: float = 60.0):
        self.scenarios = scenarios
        self.seed = int(seed)
        self.window = detect_window_s
        self.injections: list[Injection] = []
        for sc in scenarios:
            for i, f in enumerate(sc.faults):
                rng = np.random.default_rng([self.seed, zlib.crc32(f"{sc.scenario}#{i}".encode())])
                self.injections.append(Injection(i, sc.scenario, f, rng))
        self.world: Any = None
        self.devices: dict[str, Any] = {}    # name -> inner device
        self.kinds: dict[str, str] = {}
        self.context: Any = None
        self.calls: dict[tuple[str, str], int] = {}
        self._emit_raw: Callable[..., None] | None = None
        self._seen_running: set[int] = set()

    # --- wiring -------------------------------------------------------------------------------
    def device_wrapper(self, name: str, device: Any) -> Any:
        self.devices[name] = device
        self.kinds[name] = getattr(device, "kind", "device")
        if self.world is None and getattr(device, "world", None) is not None:
            self.world = device.world
        for inj in self.injections:   # resolve the target device by kind
            if inj.device is None and inj.type.device_kind == self.kinds[name]:
                inj.device = name
        return FaultProxy(device, name, self)

    def on_run(self, run: Any) -> None:
        self.context = ctx = run.context
        self._emit_raw = ctx.emit
        add_event_tap(ctx, self.observe)
        original_service = ctx.service

        def service(name: str, factory: Callable[[], Any]) -> Any:
            if name.startswith("segmenter:") and name not in ctx.services:
                ctx.services[name] = FaultySegmenter(factory(), self)
            return original_service(name, factory)
        ctx.service = service
        self.emit_tree_nodes(run)

    def emit_tree_nodes(self, run: Any) -> None:
        """Journal every node of the tree and which are recovery alternatives (coverage)."""
        import py_trees
        nodes, recovery = [], []
        for n in run.root.iterate():
            path = getattr(n, "cell_path", n.name)
            nodes.append([path, getattr(n, "cell_type", type(n).__name__)])
            if isinstance(n, py_trees.composites.Selector):
                for c in n.children[1:]:
                    recovery.append(getattr(c, "cell_path", c.name))
        run.context.emit("tree_nodes", tree=run.spec.name, nodes=nodes, recovery=recovery)

    def _emit(self, kind: str, **data: Any) -> None:
        if self.context is not None:
            self.context.emit(kind, **data)

    def _now(self) -> float:
        if self.context is not None:
            return self.context.clock.now()
        return float(getattr(self.world, "time", 0.0))

    # --- triggers -----------------------------------------------------------------------------
    def _part_ok(self, inj: Injection) -> bool:
        tag = inj.spec.when.part_tag
        return tag is None or _held_part() == tag

    def _trigger(self, inj: Injection, how: str) -> None:
        w = inj.spec.when
        if w.delay_s > 0:
            inj.state, inj.fire_at = "pending", self._now() + w.delay_s
            inj.trigger_how = how
        else:
            self._fire(inj, how)

    def _fire(self, inj: Injection, how: str) -> None:
        now = self._now()
        inj.state, inj.t_fired, inj.uses = "active", now, 0
        d = inj.spec.duration()
        inj.t_clear = None if d is None else now + d
        inj.t0_ramp = now
        self._apply_world(inj, True)
        self._apply_emulator(inj, True)
        if inj.type.name == "arm_protective_stop" and inj.device in self.devices:
            inj.latched = True
            try:
                self.devices[inj.device].stop()
            except DriverError:
                pass
        self._emit("fault_injected", fault=inj.id, type=inj.type.name, device=inj.device,
                   layer=inj.type.layer, trigger=how, part=_held_part(),
                   params={k: inj.spec.param(k) for k in inj.type.params})

    def _clear(self, inj: Injection, why: str) -> None:
        if inj.state != "active":
            return
        inj.state = "done"
        self._apply_world(inj, False)
        self._apply_emulator(inj, False)
        self._emit("fault_cleared", fault=inj.id, type=inj.type.name, reason=why)

    def pre_tick(self, run: Any) -> None:
        now = run.clock.now()
        for inj in self.injections:
            w = inj.spec.when
            if inj.state == "armed" and w.at_s is not None and now >= w.at_s - 1e-9 and self._part_ok(inj):
                self._trigger(inj, f"at {w.at_s:g} s")
            elif inj.state == "pending" and now >= inj.fire_at - 1e-9:
                self._fire(inj, getattr(inj, "trigger_how", "delayed"))
            elif inj.state == "active":
                if inj.t_clear is not None and now >= inj.t_clear - 1e-9:
                    self._clear(inj, "duration over")
                elif inj.type.name == "ft_bias_drift" and self.world is not None:
                    rate = float(inj.spec.param("rate_n_per_s"))
                    self.world.faults["ft_offset"] = [0.0, 0.0, rate * (now - inj.t0_ramp), 0, 0, 0]

    def tick_hook(self, run: Any) -> None:
        running = run._running
        ids = {id(n) for n in running}
        new = [n for n in running if id(n) not in self._seen_running]
        self._seen_running = ids
        if not new:
            return
        for inj in self.injections:
            w = inj.spec.when
            if inj.state != "armed" or w.on_start is None:
                continue
            for n in new:
                path = getattr(n, "cell_path", n.name)
                if path == w.on_start or path.endswith("/" + w.on_start):
                    if not self._part_ok(inj):
                        continue
                    inj.starts += 1
                    if inj.starts == w.nth:
                        self._trigger(inj, f"start {inj.starts} of {path}")
                        break

    def on_call(self, device: str, method: str) -> None:
        key = (device, method)
        n = self.calls[key] = self.calls.get(key, 0) + 1
        target = f"{device}.{method}"
        for inj in self.injections:
            w = inj.spec.when
            if inj.state == "armed" and w.on_call == target and n >= w.nth and self._part_ok(inj):
                self._trigger(inj, f"call {n} of {target}")
            elif (w.per == target and inj.state in ("armed", "done") and inj.fired < w.max_count
                  and self._part_ok(inj) and inj.rng.random() < w.probability):
                inj.fired += 1
                # each firing is its own injection in the journal (own id, own detection)
                inj.id = f"{inj.base_id}.{inj.fired}"
                inj.detected_at = inj.detected_by = None
                self._trigger(inj, f"p={w.probability:g} on call {n} of {target}")

    # --- emulator-level faults (HIL adapters expose `emulator.faults`: FaultHooks) -------------
    def _apply_emulator(self, inj: Injection, on: bool) -> None:
        if inj.type.layer != "emulator":
            return
        dev = self.devices.get(inj.device)
        hooks = getattr(getattr(dev, "emulator", None), "faults", None)
        if hooks is None:
            return
        delay = float(inj.spec.param("delay_s"))
        if delay > 0:
            hooks.delay_s = delay if on else 0.0
        else:
            hooks.silent = bool(on)

    # --- world-level faults -------------------------------------------------------------------
    def _apply_world(self, inj: Injection, on: bool) -> None:
        if inj.type.layer != "world" or self.world is None:
            return
        f = self.world.faults
        name = inj.type.name
        if name in ("vacuum_seal_loss", "ft_dropout"):
            key = "seal_loss" if name == "vacuum_seal_loss" else "ft_dropout"
            if on:
                f[key] = True
            else:
                f.pop(key, None)
        elif name == "ft_spike":
            if on:
                f["ft_offset"] = [0.0, 0.0, float(inj.spec.param("force_n")), 0.0, 0.0, 0.0]
            else:
                f.pop("ft_offset", None)
        elif name == "ft_bias_drift":
            if on:
                f["ft_offset"] = [0.0] * 6
            else:
                f.pop("ft_offset", None)
        elif name == "part_slip":
            if on:
                # consumed by the suction model; a small shift leaves the part under the cup, which
                # seals on it again (measured: 45 mm on an insole re-sealed, nothing to detect)
                f["part_slip"] = _slip_vector(self.world, float(inj.spec.param("offset_m")))
        elif name == "flipper_jam":
            if on:
                f["flipper_jam"] = True
            else:
                f.pop("flipper_jam", None)
        elif name == "estop":
            io = next((d for n, d in self.devices.items() if hasattr(d, "simulate_input")), None)
            if io is not None:
                io.simulate_input("estop", on)
            else:
                f["estop"] = bool(on)

    # --- device-level faults (called by FaultProxy) --------------------------------------------
    def device_call(self, proxy: "FaultProxy", method: str, fn: Callable, args: tuple, kwargs: dict) -> Any:
        name = proxy._name
        if method not in ("close", "connect"):
            self.on_call(name, method)
        active = [i for i in self.injections if (i.active or i.latched) and i.device == name
                  and i.type.layer == "device"]
        for inj in active:
            t = inj.type.name
            if t == "device_disconnect" and method not in ("close",):
                raise Disconnected(f"connection lost (fault injected: {inj.id})", device=name)
            if t == "device_hang" and method not in ("close", "stop", "state", "heartbeat", "read", "wrench"):
                if inj.active:
                    return HungJob(f"{name}.{method} (hung)", device=name)
            if t == "vacuum_relay_stuck_off" and method == "set_vacuum" and _arg(args, kwargs, "on"):
                return None
            if t == "vacuum_relay_stuck_on" and method == "set_vacuum" and not _arg(args, kwargs, "on"):
                # counts as applied only when a part is in the cup: a release swallowed with
                # nothing sealed (after a failed pick) changes nothing the cell could see
                try:
                    held = bool(proxy._inner.state().seal_ok)
                except Exception:  # noqa: BLE001 -- an unreadable device: assume it mattered
                    held = True
                if held:
                    inj.uses += 1
                    if inj.uses == 1:
                        self._emit("fault_applied", fault=inj.id, type=t,
                                   what="release of a held part swallowed")
                return None
            if t == "arm_protective_stop":
                if method == "reset_protective_stop":
                    inj.latched = False
                    self._clear(inj, "reset by the cell")
                    return fn(*args, **kwargs)
                if method in MOTION_METHODS:
                    return FailedJob(f"{method}", ProtectiveStop(
                        "arm in protective stop (controller: collision detection)", device=name),
                        device=name)
        result = fn(*args, **kwargs)
        for inj in active:
            result = self._after(inj, method, result)
        return result

    def _after(self, inj: Injection, method: str, result: Any) -> Any:
        t = inj.type.name
        if t in ("vacuum_relay_stuck_off", "vacuum_relay_stuck_on") and method == "state":
            return result  # the switch reads the real (stuck) level: what the cell can see
        if t == "arm_protective_stop" and method == "state" and result is not None:
            return dataclasses.replace(result, protective_stop=True)
        if t == "ft_spike" and method == "wrench" and inj.active:
            inj.uses += 1
            fx, fy, fz = result.force
            result = dataclasses.replace(result, force=(fx, fy, fz + float(inj.spec.param("force_n"))))
            if inj.uses >= int(inj.spec.param("calls")):
                self._clear(inj, "readings used")
            return result
        if t.startswith("camera_") and method == "capture" and inj.active:
            inj.uses += 1
            if inj.uses >= int(inj.spec.param("captures")):
                self._clear(inj, "captures used")
            truth = getattr(self.devices.get(inj.device), "ground_truth", None)
            return MappedJob(result, functools.partial(_corrupt_frame, t, inj, truth))
        return result

    # --- service-level faults (FaultySegmenter) ------------------------------------------------
    def segment_faults(self) -> list[Injection]:
        return [i for i in self.injections if i.active and i.type.layer == "service"]

    # --- detection ------------------------------------------------------------------------------
    def observe(self, kind: str, data: dict) -> None:
        if kind not in DETECTING_KINDS:
            return
        if kind == "localized":
            self._observe_localized(data)
            return
        text = symptom_text(kind, data)
        if text is None:
            return
        t = float(data.get("t", self._now()))
        for inj in self.injections:
            if inj.t_fired is None or inj.detected_at is not None:
                continue
            if not (inj.t_fired - 1e-6 <= t <= inj.t_fired + self.window):
                continue
            if not re.search(inj.type.signature, text, re.IGNORECASE):
                continue
            if inj.type.name in ("device_disconnect", "device_hang") and inj.device and \
                    inj.device not in text:
                continue
            if inj.type.name == "segmentation_false_positive" and inj.phantom_fate != "chosen":
                continue   # a pick failure says something about the phantom only if it was picked
            inj.detected_at, inj.detected_by = t, data.get("node") or kind
            self._emit("fault_detected", fault=inj.id, type=inj.type.name, by=inj.detected_by,
                       event=kind, latency_s=round(t - inj.t_fired, 4), evidence=text.strip()[:240])

    def _observe_localized(self, data: dict) -> None:
        """A segmentation false positive is detected when the cell's own physical / suction checks
        journal the phantom instance as rejected (`localized` event, `rejected` list); when the
        phantom is the pick target instead, the failed pick that follows is the symptom."""
        t = float(data.get("t", self._now()))
        for inj in self.injections:
            if inj.phantom_index is None or inj.phantom_fate is not None or inj.detected_at is not None:
                continue
            k = inj.phantom_index
            rej = next((r for r in data.get("rejected") or [] if r.get("index") == k), None)
            best = data.get("best") or {}
            if rej is not None:
                inj.phantom_fate = "rejected"
                why = "; ".join(rej.get("reasons") or [])
                inj.detected_at, inj.detected_by = t, data.get("node") or "localized"
                self._emit("fault_detected", fault=inj.id, type=inj.type.name, by=inj.detected_by,
                           event="localized", latency_s=round(t - inj.t_fired, 4),
                           evidence=f"localized rejected instance {k} (score {rej.get('score')}): {why}"[:240])
            elif best.get("index") == k:
                inj.phantom_fate = "chosen"
            else:
                inj.phantom_fate = "ignored"   # pickable, not chosen, not journaled: undetected

    def summary(self) -> list[dict]:
        return [{"fault": i.id, "type": i.type.name, "device": i.device, "fired": i.t_fired,
                 "detected_at": i.detected_at, "by": i.detected_by} for i in self.injections]


def _slip_vector(world: Any, offset: float) -> tuple[float, float, float]:
    """World shift of a part slipping out of the cup: `offset` along the cup's y axis (across the
    held part: the pick aligns the tool's x with the part's long axis), 1 cm up so it does not
    start inside the brush; along world y when the cup's pose is not known."""
    axis = np.array([0.0, 1.0, 0.0])
    try:
        import pybullet as p
        orn = p.getLinkState(world.arm_body, world.cup_link, physicsClientId=world.client)[1]
        axis = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)[:, 1]
        axis[2] = 0.0
        axis /= max(float(np.linalg.norm(axis)), 1e-9)
    except Exception:  # noqa: BLE001 -- a fake world without pybullet or a cup: world y
        pass
    return (float(offset * axis[0]), float(offset * axis[1]), 0.01)


def _arg(args: tuple, kwargs: dict, name: str) -> Any:
    return kwargs[name] if name in kwargs else (args[0] if args else None)


class FaultProxy:
    """Stands in for a device: every public call goes through the injector."""

    def __init__(self, inner: Any, name: str, injector: FaultInjector):
        object.__setattr__(self, "_inner", inner)
        object.__setattr__(self, "_name", name)
        object.__setattr__(self, "_inj", injector)

    def __getattr__(self, attr: str) -> Any:
        value = getattr(self._inner, attr)
        if callable(value) and not attr.startswith("_"):
            @functools.wraps(value)
            def call(*args: Any, **kwargs: Any) -> Any:
                return self._inj.device_call(self, attr, value, args, kwargs)
            return call
        return value

    def __setattr__(self, attr: str, value: Any) -> None:
        setattr(self._inner, attr, value)

    def __repr__(self) -> str:
        return f"<FaultProxy {self._name} {self._inner!r}>"


class MappedJob(Job):
    """A job whose result is transformed when the inner job succeeds (corrupted frames)."""

    def __init__(self, inner: Job, fn: Callable[[Any], Any]):
        super().__init__(inner.description, device=getattr(inner, "device", None))
        self._inner, self._fn = inner, fn

    def update(self) -> None:
        st = self._inner.poll()
        if st is JobState.SUCCEEDED:
            self.succeed(self._fn(self._inner.result))
        elif st is not JobState.RUNNING:
            self.fail(self._inner.error or DriverError(f"{self.description} ended {st.value}"))

    def cancel(self) -> None:
        self._inner.cancel()
        super().cancel()


class HungJob(Job):
    """Accepted and never finished: only cancel() ends it (a hung controller)."""

    def __init__(self, description: str, device: str | None = None):
        super().__init__(description, device=device)


def _corrupt_frame(kind: str, inj: Injection, truth: Callable | None, frame: Any) -> Any:
    depth = np.array(frame.depth, dtype=np.float32, copy=True)
    image = np.array(frame.image, copy=True)
    if kind == "camera_empty_frame":
        depth[:] = np.nan
        image[:] = 0
    elif kind == "camera_depth_noise":
        sigma = float(inj.spec.param("sigma_m"))
        depth = depth + (sigma * inj.rng.standard_normal(depth.shape)).astype(np.float32)
    elif kind == "camera_missing_parts":
        # parts (dark, specular) return no depth and look like the background. In simulation the
        # camera's own segmentation says which pixels are parts; elsewhere, per 32-pixel block,
        # anything more than 4 mm above the block's farthest surface is lost.
        gt = None
        if truth is not None:
            try:
                gt = truth(frame)
            except (KeyError, AttributeError):
                gt = None
        if gt is not None and gt.get("part_ids"):
            parts = np.isin(gt["body_mask"], list(gt["part_ids"]))
            depth[parts] = np.nan
            image[parts] = int(np.median(image[~parts])) if (~parts).any() else 0
            return dataclasses.replace(frame, depth=depth, image=image)
        h, w = depth.shape
        b = 32
        for y in range(0, h, b):
            for x in range(0, w, b):
                blk = depth[y:y + b, x:x + b]
                if np.isfinite(blk).any():
                    far = np.nanmax(blk)
                    blk[blk < far - 0.004] = np.nan
    return dataclasses.replace(frame, depth=depth, image=image)


class FaultySegmenter:
    """Wraps the run's instance segmenter: false negatives and false positives."""

    def __init__(self, inner: Any, injector: FaultInjector):
        self._inner = inner
        self._inj = injector

    def __getattr__(self, attr: str) -> Any:
        return getattr(self._inner, attr)

    def segment(self, grey: np.ndarray, depth: np.ndarray, **kw: Any) -> list:
        instances = self._inner.segment(grey, depth, **kw)
        for inj in self._inj.segment_faults():
            inj.uses += 1
            if inj.type.name == "segmentation_false_negative":
                instances = []
            elif inj.type.name == "segmentation_false_positive":
                phantom = _phantom(instances, depth, int(inj.spec.param("radius_px")))
                if phantom is None:
                    # nothing was added: say so, or the campaign would count a fault that never was
                    self._inj._emit("fault_not_applied", fault=inj.id, type=inj.type.name,
                                    reason="no free patch of the image for a phantom part")
                else:
                    instances = [phantom] + list(instances)
                    inj.phantom_index = 0
            if inj.uses >= int(inj.spec.param("calls")):
                self._inj._clear(inj, "images used")
        return instances


def _phantom(instances: list, depth: np.ndarray, radius: int) -> Any:
    """A disc-shaped 'part' where the segmenter found none: the centre of the widest patch of the
    view (bare floor or powder) that no instance covers. The patch must hold at least half the
    disc's radius; the disc keeps only pixels with depth (what a segmenter could report)."""
    import cv2

    from perception.segmenter import Instance
    finite = np.isfinite(depth)
    if not finite.any():
        return None
    free = finite.copy()
    for inst in instances:
        free &= ~np.asarray(inst.mask, bool)
    dist = cv2.distanceTransform(free.astype(np.uint8), cv2.DIST_L2, 5)
    y, x = np.unravel_index(int(np.argmax(dist)), dist.shape)
    if dist[y, x] < radius * 0.5:
        return None
    mask = np.zeros(depth.shape, np.uint8)
    cv2.circle(mask, (int(x), int(y)), radius, 1, -1)
    return Instance.from_mask(mask.astype(bool) & free, 0.99,
                              instances[0].label if instances else "part")

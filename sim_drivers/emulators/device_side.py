"""The device side of a hardware-in-the-loop cell in a process of its own.

On a real cell the robot controller, the I/O coupler and the F/T box are other computers: the
executive's process only holds the adapters. The HIL cell used to run the world, its real-time
stepper, every protocol emulator AND the executive in one interpreter; pybullet's
`stepSimulation` (and perception, planning) hold the GIL, so every Modbus or b-CAP round trip of
a tick waited for an emulator thread that waited for the GIL and the world lock: ticks stretched
to 0.15-2.8 s during Pick (issue #5). Here the device side -- the pybullet world, the backing sim
devices, the `RealTimeDriver` that steps them, the emulators and the camera's render mirror --
lives in ONE child process (spawn context, as mirror_camera.py), started by the first `hil.*`
device of the cell:

    executive process                          device-side process (SCHED_FIFO where allowed)
    DensoArm ----- b-CAP / TCP --------------> BCAPEmulator   -+
    ModbusVacuum - Modbus TCP ---------------> Modbus emulator -+-> sim devices on the world,
    NetFTSensor -- RDT / UDP, calinfo / TCP -> NetFTEmulator   -+   RealTimeDriver stepping it
    ReplayDepthCamera - spool directory -----> DepthSpoolEmulator -> MirroredDepthCamera
    DeviceSide ---- control pipe (RPC) ------> build a device's backing + emulator, stats, IK/FK
    RemoteDriver -- shared memory -----------> sim time, steps, overruns (written each step)

Each `hil.*` adapter asks the child (`DeviceSide.add`) to build its backing sim device and its
emulator (the same builders, `build_backing_and_emulator`, the in-process tests use), gets back
the emulator's ports and whatever it must know about the device (joint limits), and from then on
is the real adapter on loopback. What the executive process still needs from the device side goes
over the control pipe (`RemoteObject`: attribute reads and writes, method calls -- the emulators'
counters and fault hooks, the sim arm's IK/FK/state, each device call under the world lock in
the child) or through a small shared-memory block (`RemoteDriver`: the world's sim time, steps
and overruns, read on every tick without a round trip).

Scheduling: the child puts its main thread in SCHED_FIFO (drivers/rt.py) before it starts any
thread, so the stepper, the emulators and their sessions inherit it, and a busy machine (a
training job) does not starve the world; where the OS refuses, it stays on the normal scheduler
and says why in `DeviceSide.rt_error`. The stepper keeps a short sleep after each step even when
it runs behind (`RealTimeDriver.min_sleep_s`), so a real-time world that cannot keep up never
takes a whole core. The mirror camera's render process goes back to the normal scheduler
(mirror_camera.py): its 0.2-0.5 s renders are the kind of load the world must not wait behind.

Lifetime: `close()` (the cell's resources close it after the devices) asks the child to close
every emulator, the stepper and the world, then joins it (terminate, then kill, if it does not
end); an atexit hook closes a side that was left open. The child ends by itself when its control
pipe closes or its parent process is gone.
"""
from __future__ import annotations

import atexit
import multiprocessing as mp
import os
import pickle
import sys
import threading
import time
import weakref
from contextlib import nullcontext
from typing import Any, Callable

from drivers.errors import ERROR_KINDS, DeviceTimeout, Disconnected, DriverError

SHARED_KEY = "emulators.device_side"
DEFAULT_RT_PRIORITY = 20       # SCHED_FIFO priority of the device side (1-99); None: normal
_CALLABLE, _OBJECT = "__device_side_callable__", "__device_side_object__"
# shared-memory block written by the child's stepper: sim time, steps, overruns, t_start (the
# stepper's monotonic start: CLOCK_MONOTONIC is one clock for every process on Linux), alive
_NOW, _STEPS, _OVERRUNS, _T_START, _ALIVE = range(5)


# ---------------------------------------------------------------------------------------------
# The builders: the backing sim device and the emulator of one hil device (run in the child)
# ---------------------------------------------------------------------------------------------
def _create_backing(name: str, driver: str, options: dict, resources: Any, drv: Any) -> Any:
    from drivers.registry import create_device
    from .realtime import SimSideResources

    with drv.lock:  # the world may be created now: never while the driver steps it
        dev = create_device(f"{name}.sim", driver, options, SimSideResources(resources, drv.clock))
        dev.connect()
    return dev


def _sim_wrench(arm: Any) -> Callable[[], Any] | None:
    """World-frame wrench of the simulated wrist sensor behind `arm` (None if it has none)."""
    import numpy as np

    from drivers.types import Wrench

    sensor = getattr(arm, "sensor", None)
    if sensor is None or not hasattr(sensor, "world_force"):
        return getattr(arm, "tcp_wrench", None)

    def wrench() -> Wrench:
        s = np.asarray(sensor.latest, dtype=float)
        f = sensor.world_force(s)
        R = sensor.world.tcp_pose()[:3, :3]
        return Wrench(tuple(f), tuple(R @ s[3:6]), float(sensor.latest_stamp))
    return wrench


class _Wrist:
    """The sim wrist sensor as a `ForceTorque`-like object (`wrench()`), for an arm whose force
    loops close on the world's own sensor (no `force_sensor` device)."""

    def __init__(self, fn: Callable[[], Any]):
        self._fn = fn

    def wrench(self) -> Any:
        return self._fn()


def build_backing_and_emulator(kind: str, name: str, spec: dict, resources: Any, drv: Any
                               ) -> tuple[dict[str, Any], dict[str, Any], list[Callable[[], None]]]:
    """Build the sim device behind hil device `name` (kind: ur, denso, vacuum, ft, camera) on the
    world of `resources`, stepped by `drv`, and its protocol emulator.

    Returns (objects, info, closers): objects reachable from the executive (`device`: the sim
    device, `emulator`, and `source` / `wrist` where there is one), what the adapter needs to know
    (ports, joint limits) and what closes them, in order."""
    from .realtime import LatestState
    from .sim_servo import ServoArm

    backing = _create_backing(name, spec["backing_driver"], spec.get("backing_options") or {},
                              resources, drv)
    objects: dict[str, Any] = {"device": backing}
    info: dict[str, Any] = {}
    closers: list[Callable[[], None]] = []
    if kind in ("ur", "denso"):
        arm = backing if hasattr(backing, "servo_joints") else ServoArm(backing)
        objects["device"] = arm
        lo, hi = backing.joint_limits()
        info["joint_limits"] = (list(map(float, lo)), list(map(float, hi)))
        w = _sim_wrench(backing)
        if w is not None:
            if not hasattr(backing, "tcp_wrench"):
                backing.tcp_wrench = w  # type: ignore[attr-defined]
            objects["wrist"] = _Wrist(w)
            info["wrist"] = True
        if kind == "ur":
            from .ur_emulator import URControllerEmulator
            emu = URControllerEmulator(arm, drv.lock, base=spec["base"],
                                       spin_s=spec.get("spin_s", 0.0))
            info.update(rtde_port=emu.rtde_port, dashboard_port=emu.dashboard_port,
                        script_port=emu.script_port)
        else:
            from .bcap_emulator import BCAPEmulator
            emu = BCAPEmulator(arm, drv.lock, base=spec["base"], euler=spec.get("euler", "xyz"),
                               slave_cycle=spec.get("slave_cycle", 0.008),
                               state_source=LatestState(arm, drv))
            info["port"] = emu.port
        closers.append(emu.close)
    elif kind == "vacuum":
        from .modbus_io_emulator import vacuum_emulator
        emu = vacuum_emulator(backing, lock=drv.lock, state_source=LatestState(backing, drv),
                              **spec["mapping"]).start()
        info["port"] = emu.port
        closers.append(emu.close)
    elif kind == "ft":
        from .ati_ft_emulator import NetFTEmulator
        emu = NetFTEmulator(backing, rate_hz=spec["rate_hz"], cpf=spec["cpf"], cpt=spec["cpt"],
                            lock=drv.lock).start()
        info.update(port=emu.port, calinfo_port=emu.calinfo_port)
        closers.append(emu.close)
    elif kind == "camera":
        from .depth_spool_emulator import DepthSpoolEmulator
        from .mirror_camera import MirroredDepthCamera
        source = (MirroredDepthCamera(backing, resources.config, drv.lock, name=name,
                                      seed=resources.seed,
                                      start_timeout_s=spec.get("mirror_start_timeout_s", 60.0))
                  if spec.get("mirror", True) else backing)
        if source is not backing:
            objects["source"] = source
        emu = DepthSpoolEmulator(source, spec["path"], lock=drv.lock).start()
        closers.append(emu.close)
        if source is not backing:
            closers.append(source.close)
    else:
        raise ValueError(f"unknown hil device kind {kind!r}")
    objects["emulator"] = emu
    return objects, info, closers


# ---------------------------------------------------------------------------------------------
# The child process
# ---------------------------------------------------------------------------------------------
def _error_payload(e: BaseException) -> tuple:
    if isinstance(e, DriverError):
        return ("driver", e.kind, e.message, e.device, e.code)
    return ("other", type(e).__name__, str(e), None, None)


def _raise_payload(payload: tuple, what: str) -> None:
    family, kind, message, device, code = payload
    if family == "driver":
        raise ERROR_KINDS.get(kind, DriverError)(message, device=device, code=code)
    raise RuntimeError(f"device side, {what}: {kind}: {message}")


def _resolve(objects: dict[str, Any], path: str) -> tuple[Any, bool]:
    root, *attrs = path.split(".")
    obj = objects[root]
    locked = root.endswith("/device") or root.endswith("/wrist")
    for a in attrs:
        obj = getattr(obj, a)
    return obj, locked


def _is_marker(value: Any) -> bool:
    return isinstance(value, str) and value in (_CALLABLE, _OBJECT)


def _plain_value(value: Any) -> Any:
    if callable(value):
        return _CALLABLE
    try:
        pickle.dumps(value)
    except Exception:  # noqa: BLE001 -- not data: the parent gets a proxy for it
        return _OBJECT
    return value


def _counters(obj: Any) -> dict:
    """An emulator's plain public attributes (counters, flags, timings) at release: what the
    executive can still read of it after its device closed."""
    out = {}
    for k, v in vars(obj).items():
        if k.startswith("_") or callable(v):
            continue
        if isinstance(v, (bool, int, float, str, type(None))):
            out[k] = v
        elif isinstance(v, (list, tuple)) and len(v) <= 100_000 and all(
                isinstance(x, (int, float)) for x in v):
            out[k] = list(v)
    return out


def _child_main(conn: Any, config: dict, seed: int, rate_hz: float, rt_priority: int | None,
                shared: Any) -> None:
    """The device-side process: the world, its stepper, the emulators; serves `conn`."""
    from drivers.rt import set_thread_rt_priority
    from drivers.registry import CellResources
    from .realtime import HIL_SWITCH_INTERVAL_S, RealTimeDriver

    sys.setswitchinterval(HIL_SWITCH_INTERVAL_S)
    # before any thread starts: every thread of this process inherits the policy
    rt_error = set_thread_rt_priority(rt_priority)
    parent = os.getppid()
    res = CellResources(None, config=config, seed=seed)
    objects: dict[str, Any] = {}
    closers: dict[str, list[Callable[[], None]]] = {}
    drv = None
    try:
        drv = RealTimeDriver(rate_hz, shared=shared)
        if rt_error is None:
            drv.min_sleep_s = 0.1 * drv.period  # a world behind real time leaves 10 % of a core
        drv.start()
        objects["driver"] = drv
        conn.send(("ready", {"rt_error": rt_error, "pid": os.getpid()}))
    except BaseException as e:  # noqa: BLE001 -- reported to the parent
        conn.send(("err", _error_payload(e)))
        return

    def release(name: str) -> dict:
        for close in closers.pop(name, []):
            try:
                close()
            except Exception:  # noqa: BLE001 -- closing goes on for the others
                pass
        snap = {}
        for k in [k for k in objects if k.startswith(f"{name}/")]:
            if not k.endswith("/wrist"):
                snap[k] = _counters(objects[k])
            del objects[k]
        return snap

    try:
        while True:
            if not conn.poll(1.0):
                if os.getppid() != parent:  # the executive is gone
                    break
                continue
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            op = msg[0]
            if op == "close":
                break
            try:
                if op == "add":
                    _, kind, name, spec = msg
                    if name in closers:
                        raise ValueError(f"device side: {name!r} is built already")
                    objs, info, cl = build_backing_and_emulator(kind, name, spec, res, drv)
                    objects.update({f"{name}/{k}": v for k, v in objs.items()})
                    closers[name] = cl
                    out: Any = info
                elif op == "release":
                    out = release(msg[1])
                elif op == "get":
                    obj, _ = _resolve(objects, msg[1])
                    out = _plain_value(obj)
                elif op == "set":
                    _, path, attr, value = msg
                    obj, locked = _resolve(objects, path)
                    with drv.lock if locked else nullcontext():
                        setattr(obj, attr, value)
                    out = None
                elif op == "call":
                    _, path, args, kwargs = msg
                    fn, locked = _resolve(objects, path)
                    with drv.lock if locked else nullcontext():
                        out = _plain_value(fn(*args, **kwargs))
                    if _is_marker(out):
                        out = None
                elif op == "threads":
                    out = sorted(t.name for t in threading.enumerate())
                else:
                    raise ValueError(f"unknown device-side request {op!r}")
                conn.send(("ok", out))
            except BaseException as e:  # noqa: BLE001 -- the request fails, the side goes on
                try:
                    conn.send(("err", _error_payload(e)))
                except (OSError, BrokenPipeError):
                    break
    finally:
        final: dict[str, Any] = {"released": {}}
        for name in reversed(list(closers)):
            final["released"].update(release(name))
        if drv is not None:
            drv.close()  # stop stepping before the world closes
            final["driver"] = dict(drv.stats(), error=drv.error)
        res.close()
        shared[_ALIVE] = 0.0
        final["threads"] = sorted(t.name for t in threading.enumerate()
                                  if t is not threading.current_thread())
        try:
            conn.send(("closed", final))
        except (OSError, BrokenPipeError):
            pass
        conn.close()


# ---------------------------------------------------------------------------------------------
# The executive's side
# ---------------------------------------------------------------------------------------------
class DeviceSide:
    """Handle of the device-side process (one per HIL cell, `device_side(resources, ...)`)."""

    def __init__(self, config: dict, seed: int, rate_hz: float,
                 rt_priority: int | None = DEFAULT_RT_PRIORITY, start_timeout_s: float = 120.0,
                 call_timeout_s: float = 60.0):
        ctx = mp.get_context("spawn")  # no fork of a process holding a pybullet client
        self.shared = ctx.RawArray("d", 5)
        self.shared[_ALIVE] = 1.0
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_child_main, name="hil-device-side",
                                 args=(child, config, int(seed), float(rate_hz), rt_priority,
                                       self.shared))
        self._proc.start()
        child.close()
        self._lock = threading.Lock()
        self._closed = False
        self.call_timeout_s = call_timeout_s
        self.rate_hz = float(rate_hz)
        self.threads_left_at_close: list[str] | None = None  # the child's, after it closed all
        self.final_driver_stats: dict | None = None          # the stepper's, at close
        self.released: dict[str, dict] = {}  # path -> the object's counters when it closed
        self.on_close: list[Callable[[], None]] = []
        _OPEN.add(self)
        if not self._conn.poll(start_timeout_s):
            self.close()
            raise DeviceTimeout(f"HIL device-side process not ready within {start_timeout_s} s")
        kind, payload = self._conn.recv()
        if kind != "ready":
            self.close()
            _raise_payload(payload, "start")
        self.rt_error: str | None = payload["rt_error"]
        self.pid: int = payload["pid"]
        self.driver = RemoteDriver(self)

    @property
    def process(self) -> Any:
        return self._proc

    @property
    def closed(self) -> bool:
        return self._closed

    def _request(self, msg: tuple, timeout_s: float | None = None) -> Any:
        with self._lock:
            if self._closed:
                raise Disconnected("HIL device-side process is closed")
            try:
                self._conn.send(msg)
                if not self._conn.poll(timeout_s or self.call_timeout_s):
                    raise DeviceTimeout(f"HIL device side did not answer {msg[0]} "
                                        f"{msg[1] if len(msg) > 1 else ''} within "
                                        f"{timeout_s or self.call_timeout_s} s")
                kind, payload = self._conn.recv()
            except (EOFError, OSError, BrokenPipeError) as e:
                raise Disconnected(f"HIL device-side process gone: {type(e).__name__}") from e
        if kind == "err":
            _raise_payload(payload, f"{msg[0]} {msg[1] if len(msg) > 1 else ''}")
        return payload

    # --- what the hil adapters use --------------------------------------------------------
    def add(self, kind: str, name: str, spec: dict, timeout_s: float = 120.0) -> dict:
        """Build the backing sim device and the emulator of hil device `name` in the child;
        returns the emulator's ports (and joint limits for arms)."""
        return self._request(("add", kind, name, spec), timeout_s)

    def release(self, name: str) -> None:
        """Close the emulator(s) of `name` (its adapter has disconnected)."""
        if not self._closed and self._proc.is_alive():
            try:
                self.released.update(self._request(("release", name), 15.0) or {})
            except (Disconnected, DeviceTimeout):
                pass

    def remote(self, name: str, what: str) -> "RemoteObject":
        return RemoteObject(self, f"{name}/{what}")

    def threads(self) -> list[str]:
        """Names of the child's live threads (for tests)."""
        return self._request(("threads",))

    def get(self, path: str) -> Any:
        return self._request(("get", path))

    def set(self, path: str, attr: str, value: Any) -> None:
        self._request(("set", path, attr, value))

    def call(self, path: str, *args: Any, timeout_s: float | None = None, **kwargs: Any) -> Any:
        return self._request(("call", path, args, kwargs), timeout_s)

    # --- lifecycle ------------------------------------------------------------------------
    def close(self, timeout_s: float = 15.0) -> None:
        """Close every emulator, the stepper and the world in the child, and end it."""
        for fn in self.on_close:  # e.g. the executive's clock back to wall time
            fn()
        self.on_close.clear()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._conn.send(("close",))
                deadline = time.monotonic() + timeout_s
                while self._conn.poll(max(0.0, deadline - time.monotonic())):
                    kind, payload = self._conn.recv()
                    if kind == "closed":
                        self.threads_left_at_close = payload.get("threads")
                        self.final_driver_stats = payload.get("driver")
                        self.released.update(payload.get("released") or {})
                        break
            except (EOFError, OSError, BrokenPipeError):
                pass
            self._proc.join(5.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(3.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(3.0)
            self._conn.close()
        _OPEN.discard(self)


_OPEN: "weakref.WeakSet[DeviceSide]" = weakref.WeakSet()


@atexit.register
def _close_open_sides() -> None:  # registered after multiprocessing's own: runs before it
    for side in list(_OPEN):
        side.close(timeout_s=5.0)


class RemoteObject:
    """An object of the device side seen from the executive: attribute reads return data (or a
    proxy for a method / an object that is not data), attribute writes and method calls go over
    the control pipe. Calls on sim devices run under the world lock in the child."""

    def __init__(self, side: DeviceSide, path: str):
        object.__setattr__(self, "_side", side)
        object.__setattr__(self, "_path", path)

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__"):
            raise AttributeError(attr)
        path = f"{self._path}.{attr}"
        gone = self._side.released.get(self._path)
        if gone is not None:  # closed: what it had then
            if attr in gone:
                return gone[attr]
            raise AttributeError(f"{self._path}.{attr}: not kept after the device closed")
        value = self._side.get(path)
        if isinstance(value, str) and value == _CALLABLE:
            return lambda *a, **k: self._side.call(path, *a, **k)
        if isinstance(value, str) and value == _OBJECT:
            return RemoteObject(self._side, path)
        return value

    def __setattr__(self, attr: str, value: Any) -> None:
        self._side.set(self._path, attr, value)

    def __repr__(self) -> str:
        return f"<RemoteObject {self._path} in pid {self._side.pid}>"


class _RemoteClock:
    def __init__(self, shared: Any):
        self._shared = shared

    def now(self) -> float:
        return float(self._shared[_NOW])


class RemoteDriver:
    """The device side's `RealTimeDriver` as the executive sees it: sim time, steps and
    overruns from shared memory (no round trip), the rest over the pipe."""

    def __init__(self, side: DeviceSide):
        self._side = side
        self.clock = _RemoteClock(side.shared)
        self.period = 1.0 / side.rate_hz

    def now(self) -> float:
        return self.clock.now()

    @property
    def steps(self) -> int:
        return int(self._side.shared[_STEPS])

    @property
    def overruns(self) -> int:
        return int(self._side.shared[_OVERRUNS])

    @property
    def _final(self) -> dict | None:
        return self._side.final_driver_stats if self._side.closed else None

    @property
    def error(self) -> str | None:
        final = self._final
        return final.get("error") if final is not None else self._side.get("driver.error")

    def reset_stats(self) -> None:
        self._side.call("driver.reset_stats")

    def stats(self) -> dict:
        """The stepper's figures (realtime.RealTimeDriver.stats), asked of the child; after the
        side closed, those it had at close."""
        final = self._final
        if self._side.closed:
            return dict(final or {})
        return self._side.call("driver.stats")

    def realtime_factor(self) -> float:
        """Simulated seconds per wall second since the stepper started (until close)."""
        final = self._final
        if final is not None:
            return float(final["realtime_factor"])
        wall = time.monotonic() - float(self._side.shared[_T_START])
        return self.clock.now() / wall if wall > 0 else 0.0

    def close(self) -> None:
        """The stepper closes with the device side (`DeviceSide.close`)."""


from .mirror_camera import _plain  # noqa: E402 -- the same config-to-plain-dict helper


def _config_dict(config: Any) -> dict:
    """What the device side needs of the cell config, as plain data."""
    out = {}
    for key in ("name", "tick_hz", "seed", "world", "stations", "safety", "planning"):
        v = config.get(key) if isinstance(config, dict) else getattr(config, key, None)
        if v is not None:
            out[key] = _plain(v)
    return out


def device_side(resources: Any, rate_hz: float,
                rt_priority: int | None = DEFAULT_RT_PRIORITY) -> DeviceSide:
    """The cell's device-side process (started by the first hil device, closed with the cell's
    resources). Starting it also lowers this interpreter's GIL switch interval (the adapters'
    stream threads live here: realtime.HIL_SWITCH_INTERVAL_S)."""
    from .realtime import HIL_SWITCH_INTERVAL_S

    def make() -> DeviceSide:
        if sys.getswitchinterval() > HIL_SWITCH_INTERVAL_S:
            sys.setswitchinterval(HIL_SWITCH_INTERVAL_S)
        seed = getattr(resources, "seed", None)
        cfg = _config_dict(getattr(resources, "config", None) or {})
        side = DeviceSide(cfg, int(seed if seed is not None else cfg.get("seed") or 0), rate_hz,
                          rt_priority)
        clock = getattr(resources, "clock", None)
        if hasattr(clock, "follow"):  # `clock: world`: the executive's time is the world's
            clock.follow(side.driver.clock.now)
            side.on_close.append(lambda: clock.follow(None))
        return side
    return resources.shared(SHARED_KEY, make)

"""Safety limits and device monitors in the driver layer, around any adapter.

The cell config's `safety:` section is enforced here, below every tree, so no behaviour can
command past it whatever adapter serves the device:
- `SafeArm`: a motion whose target (or any trajectory point, the end of a guarded move, the path
  of a force path) lies outside the workspace box, or whose commanded TCP speed is above
  `max_tcp_speed`, fails with SafetyLimit before the adapter sees it. After a safe stop or while
  the e-stop is pressed every motion fails until `reset_protective_stop()`.
- `SafeForceTorque` (+ the supervisor, when `ft_free_motion_limit` is set: a tared reading above it
  during a transit move is a drifting zero or a collision): a reading above `max_contact_force` raises SafetyLimit (and the supervisor
  stops the arm); the zero set by `tare()` drifting more than `ft_max_zero_drift` from the first
  tare is a DeviceFault (a drifting or knocked sensor).
- `SafeCamera`: frames with less than `camera_min_valid` valid depth pixels ('empty frame') or a
  pixel-to-pixel depth noise above `camera_max_noise` fail the capture with DeviceFault.
- `SafetySupervisor` (runner pre/post-tick hooks): every tick the F/T stream is read: a force
  above `max_contact_force` or a stream that stopped stops every arm; the e-stop input (a DigitalIO input named
  `estop_input`) stops every arm in the tick it is seen; the vacuum-loss policy (`stop`,
  `retract`, `continue`) runs when the seal of a commanded vacuum is lost; the watchdog
  safe-stops the cell (arms stopped, run ended) when a device job runs past its deadline
  (`watchdog_s`, per device name or kind, `default`).

Every trip is journaled as a `safety` event. Wrappers only forward what they do not check, so
an adapter's own limits (e.g. the robot controller's) still apply underneath.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from .errors import DeviceFault, DriverError, InvalidCommand, ProtectiveStop, SafetyLimit
from .job import FailedJob, Job
from .types import JobState, Pose

MOTIONS = ("move_joints", "move_linear", "execute_trajectory", "guarded_move", "force_path")


def _get(obj: Any, key: str, default: Any = None) -> Any:
    if obj is None:
        return default
    if isinstance(obj, dict):
        return obj.get(key, default)
    return getattr(obj, key, default)


class _Wrapper:
    """Forwards everything not overridden to the wrapped device."""

    def __init__(self, inner: Any, name: str, supervisor: "SafetySupervisor"):
        self._inner = inner
        self._name = name
        self._sup = supervisor

    def __getattr__(self, attr: str) -> Any:
        return getattr(self._inner, attr)

    def _job(self, job: Any, what: str) -> Any:
        if isinstance(job, Job):
            self._sup.watch_job(self._name, job, what)
        return job


class SafeArm(_Wrapper):
    kind = "arm"

    def _refuse(self, what: str, error: DriverError) -> Job:
        error.device = error.device or self._name
        self._sup.event("limit", device=self._name, command=what, message=str(error.message))
        return FailedJob(what, error, device=self._name)

    def _check_point(self, xyz: Any, what: str) -> None:
        box = self._sup.workspace
        if box is None:
            return
        lo, hi = box
        q = np.atleast_2d(np.asarray(xyz, float))
        bad = np.any((q < lo - 1e-6) | (q > hi + 1e-6), axis=1)
        if bad.any():
            pt = np.round(q[int(np.argmax(bad))], 3).tolist()
            raise SafetyLimit(f"{what}: point {pt} m outside the safety workspace "
                              f"{lo.tolist()} .. {hi.tolist()}")

    def _check_speed(self, speed: float, what: str) -> None:
        vmax = self._sup.max_tcp_speed
        if vmax is not None and speed > vmax + 1e-9:
            raise SafetyLimit(f"{what}: TCP speed {speed:g} m/s above the safety limit {vmax:g} m/s")

    def _job(self, job: Any, what: str) -> Any:
        self.motion = (what, job)
        return super()._job(job, what)

    def free_motion(self) -> bool:
        """A transit move is running (no contact is expected: a force now is a collision or drift)."""
        m = getattr(self, "motion", None)
        return bool(m and m[0] in ("move_joints", "move_linear", "execute_trajectory")
                    and isinstance(m[1], Job) and not m[1].done)

    def _gate(self, what: str) -> None:
        if self._sup.halted:
            raise ProtectiveStop(f"cell is safe-stopped ({self._sup.halted}); reset first")

    def move_linear(self, pose: Pose, speed: float, accel: float) -> Job:
        try:
            self._gate("move_linear")
            self._check_speed(speed, "move_linear")
            self._check_point(pose.position, "move_linear target")
        except DriverError as e:
            return self._refuse("move_linear", e)
        return self._job(self._inner.move_linear(pose, speed, accel), "move_linear")

    def move_joints(self, q: Any, speed: float, accel: float) -> Job:
        try:
            self._gate("move_joints")
            self._check_point(self._inner.forward_kinematics(q).position, "move_joints target")
        except DriverError as e:
            return self._refuse("move_joints", e)
        return self._job(self._inner.move_joints(q, speed, accel), "move_joints")

    def execute_trajectory(self, trajectory: Any) -> Job:
        try:
            self._gate("execute_trajectory")
            pts = [self._inner.forward_kinematics(q).position for q in trajectory.positions]
            self._check_point(pts, "trajectory")
        except DriverError as e:
            return self._refuse("execute_trajectory", e)
        return self._job(self._inner.execute_trajectory(trajectory), "execute_trajectory")

    def guarded_move(self, direction: Any, speed: float, max_distance: float,
                     force_threshold: float, *args: Any, **kwargs: Any) -> Job:
        try:
            self._gate("guarded_move")
            self._check_speed(speed, "guarded_move")
            start = np.asarray(self._inner.state().tcp_pose.position, float)
            d = np.asarray(direction, float)
            d = d / max(np.linalg.norm(d), 1e-12)
            self._check_point(start + d * max_distance, "guarded_move end")
            fmax = self._sup.max_contact_force
            if fmax is not None and force_threshold > fmax:
                raise SafetyLimit(f"guarded_move: threshold {force_threshold:g} N above the "
                                  f"contact force limit {fmax:g} N")
        except DriverError as e:
            return self._refuse("guarded_move", e)
        return self._job(self._inner.guarded_move(direction, speed, max_distance, force_threshold,
                                                  *args, **kwargs), "guarded_move")

    def force_path(self, waypoints_xy: Any, normal_force: float, speed: float,
                   *args: Any, **kwargs: Any) -> Job:
        try:
            self._gate("force_path")
            self._check_speed(speed, "force_path")
            z = float(self._inner.state().tcp_pose.position[2])
            w = np.asarray(waypoints_xy, float)
            self._check_point(np.column_stack([w[:, 0], w[:, 1], np.full(len(w), z)]), "force_path")
            fmax = self._sup.max_contact_force
            if fmax is not None and normal_force > fmax:
                raise SafetyLimit(f"force_path: {normal_force:g} N above the contact force limit "
                                  f"{fmax:g} N")
        except DriverError as e:
            return self._refuse("force_path", e)
        return self._job(self._inner.force_path(waypoints_xy, normal_force, speed, *args, **kwargs),
                         "force_path")

    def reset_protective_stop(self) -> None:
        if self._sup.estop_pressed:
            raise ProtectiveStop("emergency stop is still pressed", device=self._name)
        self._inner.reset_protective_stop()
        self._sup.halted = None


class SafeVacuum(_Wrapper):
    kind = "vacuum"

    def set_vacuum(self, on: bool) -> None:
        self._sup.vacuum_commanded[self._name] = bool(on)
        self._inner.set_vacuum(on)


class SafeForceTorque(_Wrapper):
    kind = "ft"

    def __init__(self, inner: Any, name: str, supervisor: "SafetySupervisor"):
        super().__init__(inner, name, supervisor)
        self._first_zero: np.ndarray | None = None

    def wrench(self) -> Any:
        w = self._inner.wrench()
        f = math.sqrt(sum(c * c for c in w.force))
        fmax = self._sup.max_contact_force
        if fmax is not None and f > fmax:
            self._sup.stop_arms(f"F/T reads {f:.0f} N above the contact force limit {fmax:.0f} N",
                                device=self._name)
            raise SafetyLimit(f"F/T reads {f:.0f} N above the contact force limit {fmax:.0f} N",
                              device=self._name)
        return w

    def tare(self) -> None:
        self._inner.tare()
        if self._first_zero is None:
            try:
                self._first_zero = np.asarray(self._raw_zero(), float)
            except DriverError:
                self._first_zero = None
            return
        zero = np.asarray(self._raw_zero(), float)
        drift = float(np.linalg.norm(zero[:3] - self._first_zero[:3]))
        if drift > self._sup.ft_max_zero_drift:
            raise DeviceFault(f"F/T zero drifted by {drift:.1f} N since the first tare (limit "
                              f"{self._sup.ft_max_zero_drift:g} N): check the sensor", device=self._name)

    def _raw_zero(self) -> Any:
        zero = getattr(self._inner, "zero", None)
        if zero is None:   # adapters without an inspectable zero: the untared reading after tare
            return [0.0] * 6
        return zero


class SafeCamera(_Wrapper):
    kind = "camera"

    def capture(self, roi=None) -> Job:
        job = self._inner.capture() if roi is None else self._inner.capture(roi=roi)
        return self._job(_CheckedFrameJob(job, self._sup, self._name), "capture")


class _CheckedFrameJob(Job):
    def __init__(self, inner: Job, sup: "SafetySupervisor", name: str):
        super().__init__(inner.description, device=name)
        self._inner, self._sup = inner, sup

    def update(self) -> None:
        st = self._inner.poll()
        if st is JobState.RUNNING:
            return
        if st is not JobState.SUCCEEDED:
            self.fail(self._inner.error or DeviceFault(f"{self.description} ended {st.value}"))
            return
        frame = self._inner.result
        # a capture of an area of interest is judged on that area (the rest is empty by request)
        depth = frame.depth if getattr(frame, "roi", None) is None else frame.depth[frame.roi.slices()]
        problem = frame_problem(depth, self._sup.camera_min_valid, self._sup.camera_max_noise)
        if problem:
            self.fail(DeviceFault(problem, device=self.device))
        else:
            self.succeed(frame)

    def cancel(self) -> None:
        self._inner.cancel()
        super().cancel()


def frame_problem(depth: np.ndarray, min_valid: float, max_noise: float) -> str | None:
    """'empty frame ...' / 'depth noise ...' for an unusable depth image, else None.

    Noise is the median absolute difference between horizontally adjacent valid pixels (robust
    to edges, which are few): a smooth bin scene gives well under a millimetre."""
    d = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(d)
    frac = float(valid.mean()) if d.size else 0.0
    if frac < min_valid:
        return f"empty frame: {frac * 100:.1f} % valid depth pixels (need {min_valid * 100:.0f} %)"
    both = valid[:, 1:] & valid[:, :-1]
    if both.any():
        noise = float(np.median(np.abs(np.diff(d, axis=1))[both])) * 1.4826
        if noise > max_noise:
            return f"depth noise {noise * 1000:.1f} mm above the limit {max_noise * 1000:.1f} mm"
    return None


WRAPPERS = {"arm": SafeArm, "vacuum": SafeVacuum, "ft": SafeForceTorque, "camera": SafeCamera}


class SafetySupervisor:
    """Owns the limits and the cell-wide reactions (e-stop, vacuum-loss policy, watchdog)."""

    def __init__(self, safety: Any):
        lo, hi = _get(safety, "workspace_min"), _get(safety, "workspace_max")
        self.workspace = (np.asarray(lo, float), np.asarray(hi, float)) if lo is not None and hi is not None else None
        self.max_tcp_speed = _get(safety, "max_tcp_speed")
        self.max_contact_force = _get(safety, "max_contact_force")
        self.vacuum_loss = _get(safety, "vacuum_loss", "stop")
        self.estop_input = _get(safety, "estop_input", "estop")
        self.watchdog_s = dict(_get(safety, "watchdog_s", None) or {"default": 60.0})
        self.ft_max_zero_drift = float(_get(safety, "ft_max_zero_drift", 10.0))
        lim = _get(safety, "ft_free_motion_limit", None)
        self.ft_free_motion_limit = None if lim is None else float(lim)
        self.camera_min_valid = float(_get(safety, "camera_min_valid", 0.2))
        self.camera_max_noise = float(_get(safety, "camera_max_noise", 0.006))
        self.retract_m = float(_get(safety, "retract_m", 0.05))
        self.devices: dict[str, Any] = {}
        self.kinds: dict[str, str] = {}
        self.context: Any = None
        self.clock: Any = None
        self.halted: str | None = None
        self.estop_pressed = False
        self.vacuum_commanded: dict[str, bool] = {}
        self._sealed: dict[str, bool] = {}
        self._jobs: list[tuple[str, Job, str, float]] = []
        self.trips: list[dict] = []
        self._ft_ok: dict[str, bool] = {}
        self._drift_seen: dict[str, bool] = {}
        self._lost: dict[str, str] = {}
        self._no_estop: set[str] = set()

    # --- wiring ---
    def wrap(self, name: str, device: Any) -> Any:
        kind = getattr(device, "kind", None) or getattr(getattr(device, "_inner", None), "kind", "device")
        self.kinds[name] = kind
        cls = WRAPPERS.get(kind)
        wrapped = cls(device, name, self) if cls is not None else device
        self.devices[name] = wrapped
        return wrapped

    def attach(self, context: Any) -> None:
        self.context, self.clock = context, context.clock

    def now(self) -> float:
        return self.clock.now() if self.clock is not None else 0.0

    def event(self, what: str, **data: Any) -> None:
        rec = {"what": what, **data}
        self.trips.append(rec)
        if self.context is not None:
            self.context.emit("safety", node=f"safety/{what}", **data)

    def deadline(self, name: str) -> float:
        kind = self.kinds.get(name, "device")
        return float(self.watchdog_s.get(name, self.watchdog_s.get(kind, self.watchdog_s.get("default", 60.0))))

    def watch_job(self, name: str, job: Job, what: str) -> None:
        self._jobs.append((name, job, what, self.now() + self.deadline(name)))

    def stop_arms(self, reason: str, device: str | None = None) -> None:
        for n, d in self.devices.items():
            if self.kinds.get(n) == "arm":
                try:
                    d._inner.stop()
                except DriverError:
                    pass
        self.event("stop", reason=reason, device=device, message=reason)

    def safe_stop(self, reason: str) -> None:
        if self.halted:
            return
        self.halted = reason
        self.stop_arms(reason)
        if self.context is not None:
            self.context.request_stop(f"safe stop: {reason}")

    def _free_motion(self) -> bool:
        return any(self.kinds.get(n) == "arm" and getattr(d, "free_motion", lambda: False)()
                   for n, d in self.devices.items())

    # --- hooks ---
    def pre_tick(self, run: Any = None) -> None:
        """E-stop (read first: motion halts in the tick it is seen) and the watchdog."""
        for n, d in self.devices.items():
            if self.kinds.get(n) == "io" and self.estop_input:
                if n in self._no_estop:
                    continue
                try:
                    pressed = bool(d.read(self.estop_input))
                except InvalidCommand as e:
                    # this I/O device has no such input: a configuration matter, said once
                    self._no_estop.add(n)
                    self.event("estop_not_monitored", device=n,
                               message=f"{n} has no input {self.estop_input!r}: e-stop not monitored "
                               f"through it ({e.message})")
                    continue
                except DriverError as e:
                    # an e-stop that cannot be read is a pressed e-stop
                    if not self.halted:
                        self.event("estop_unreadable", device=n,
                                   message=f"e-stop input unreadable ({e.kind}): {e}")
                    self.safe_stop(f"e-stop input {self.estop_input!r} on {n} unreadable")
                    continue
                if pressed and not self.estop_pressed:
                    self.estop_pressed = True
                    self.halted = "emergency stop"
                    self.stop_arms("emergency stop input pressed: all motion halted", device=n)
                elif not pressed and self.estop_pressed:
                    self.estop_pressed = False
                    self.event("estop_released", device=n, message="e-stop released; reset needed")
        for n, d in self.devices.items():   # F/T health: a stale stream stops force-guarded work
            if self.kinds.get(n) != "ft":
                continue
            try:
                w = d._inner.wrench()
                self._ft_ok[n] = True
                f = math.sqrt(sum(c * c for c in w.force))
                if self.max_contact_force is not None and f > self.max_contact_force:
                    self.stop_arms(f"F/T reads {f:.0f} N above the contact force limit "
                                   f"{self.max_contact_force:.0f} N", device=n)
                elif self.ft_free_motion_limit is not None and f > self.ft_free_motion_limit \
                        and self._free_motion():
                    # in transit nothing touches the tool: the tared reading is payload and
                    # inertia only (a few N); more is a drifting zero or a collision
                    if not self._drift_seen.get(n):
                        self._drift_seen[n] = True
                        self.stop_arms(f"F/T reads {f:.1f} N in free motion (limit "
                                       f"{self.ft_free_motion_limit:g} N): a drifted zero or an "
                                       f"unexpected contact", device=n)
                else:
                    self._drift_seen[n] = False
            except DriverError as e:
                if self._ft_ok.get(n):
                    self._ft_ok[n] = False
                    self.stop_arms(f"F/T stream lost: {e.message}", device=n)
        for n, d in self.devices.items():   # arm and vacuum must answer every tick
            kind = self.kinds.get(n)
            if kind not in ("arm", "vacuum"):
                continue
            try:
                # the arm's heartbeat (Arm.heartbeat: state() unless the adapter has a cheaper
                # read); a device without one (a vacuum, a test fake) answers state()
                beat = getattr(d, "heartbeat", None) if kind == "arm" else None
                (beat if callable(beat) else d.state)()
                self._lost.pop(n, None)
            except DriverError as e:
                if n in self._lost:
                    continue
                self._lost[n] = str(e)
                msg = f"{n} unreadable ({e.kind}): {e}"
                if kind == "arm":
                    self.event("device_lost", device=n, message=msg)
                    self.safe_stop(f"arm {n} unreadable")
                elif self.vacuum_loss != "continue":   # a held part's seal is unknown: stop
                    self.stop_arms(msg, device=n)
                else:
                    self.event("device_lost", device=n, message=msg)
        now = self.now()
        keep = []
        for name, job, what, deadline in self._jobs:
            if job.done:
                continue
            if now > deadline:
                job.cancel()
                self.event("watchdog", device=name, message=f"watchdog: {name}.{what} missed its "
                           f"deadline ({self.deadline(name):g} s)")
                self.safe_stop(f"watchdog: {name}.{what} missed its deadline")
                continue
            keep.append((name, job, what, deadline))
        self._jobs = keep

    def post_tick(self, run: Any = None) -> None:
        """Vacuum-loss policy, after the tree ticked (behaviours see and report the loss first)."""
        for n, d in self.devices.items():
            if self.kinds.get(n) != "vacuum":
                continue
            try:
                sealed = bool(d.state().seal_ok)
            except DriverError:
                continue
            was = self._sealed.get(n, False)
            self._sealed[n] = sealed
            if was and not sealed and self.vacuum_commanded.get(n):
                msg = f"vacuum lost on {n} (policy {self.vacuum_loss})"
                if self.vacuum_loss == "continue":
                    self.event("vacuum_loss", device=n, message=msg)
                    continue
                self.stop_arms(msg, device=n)
                if self.vacuum_loss == "retract":
                    for an, arm in self.devices.items():
                        if self.kinds.get(an) == "arm":
                            st = arm.state()
                            up = st.tcp_pose.translated(0, 0, self.retract_m)
                            arm.move_linear(up, min(0.1, self.max_tcp_speed or 0.1), 0.5)

"""A depth camera for hardware-in-the-loop runs that does not stop the world while it renders.

pybullet's TinyRenderer holds the GIL for the whole render (0.2-0.45 s for a 640 x 512 frame on
this machine: measured, a Python thread got 1 of ~400 1-ms slices during `getCameraImage`). In a
HIL process that pause stops the real-time physics, every emulator and every adapter at once:
the F/T stream goes silent for 0.4 s and the safety supervisor rightly stops the cell ("F/T stream
lost"). A real camera does not stop the robot, so the frame is rendered elsewhere:

- a child process builds the same world from the same cell config and seed (same bodies in the
  same order, so the same pybullet body ids) and a `SimDepthCamera` with the backing camera's
  options (same sensor model: noise, dropouts, grazing-angle holes);
- at the end of each exposure the parent takes a snapshot of the real-time world under its lock
  (base pose and joint positions of every body, the parts' colours: microseconds per body), the
  child poses its bodies like that and renders, while the parent goes on stepping;
- the frame is delivered `processing_s` after the end of the exposure (the stereo matching time of
  the simulated camera), or when the render arrives if that is later.

`MirroredDepthCamera` is a DepthCamera-like backend for `DepthSpoolEmulator`: `capture()` returns
a Job, `intrinsics` and `pose` are the backing camera's. What the mirror does not reproduce: the
powder's appearance beyond the part colour the scene sets, and bodies created after the world was
built (none in the decaking cell; a snapshot with another body count fails the capture).
"""
from __future__ import annotations

import multiprocessing as mp
import threading
import time
from typing import Any

import numpy as np

from drivers.errors import DeviceFault, DeviceTimeout
from drivers.job import Job
from drivers.types import CameraIntrinsics, DepthFrame, Pose


def world_snapshot(world: Any) -> dict:
    """Poses of every body of `world` (call with the world's lock held)."""
    import pybullet as p

    cid = world.client
    bodies = []
    for i in range(p.getNumBodies(physicsClientId=cid)):
        uid = p.getBodyUniqueId(i, physicsClientId=cid)
        pos, orn = p.getBasePositionAndOrientation(uid, physicsClientId=cid)
        nj = p.getNumJoints(uid, physicsClientId=cid)
        q = [s[0] for s in p.getJointStates(uid, list(range(nj)), physicsClientId=cid)] if nj else []
        bodies.append((uid, pos, orn, q))
    colours = {}
    scene = getattr(world, "scene", None)
    for part in getattr(scene, "parts", {}).values():
        vis = p.getVisualShapeData(part.body, physicsClientId=cid)
        if vis:
            colours[part.body] = tuple(vis[0][7])
    return {"time": float(world.time), "bodies": bodies, "colours": colours}


def _apply(world: Any, snap: dict) -> None:
    import pybullet as p

    cid = world.client
    n = p.getNumBodies(physicsClientId=cid)
    if n != len(snap["bodies"]):
        raise RuntimeError(f"mirror world has {n} bodies, the cell's world {len(snap['bodies'])}")
    for uid, pos, orn, q in snap["bodies"]:
        p.resetBasePositionAndOrientation(uid, pos, orn, physicsClientId=cid)
        for j, v in enumerate(q):
            p.resetJointState(uid, j, v, physicsClientId=cid)
    for uid, rgba in snap["colours"].items():
        p.changeVisualShape(uid, -1, rgbaColor=rgba, physicsClientId=cid)


def _serve(conn: Any, config: dict, camera_options: dict, name: str) -> None:
    """Child process: the mirror world and its camera; one frame per snapshot received."""
    import os

    # started from the HIL device side, which runs in SCHED_FIFO (device_side.py) and whose
    # policy a child inherits: a render is 0.2-0.5 s of CPU, back to the normal scheduler
    if hasattr(os, "sched_setscheduler"):
        try:
            if os.sched_getscheduler(0) != os.SCHED_OTHER:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
    from cell.clock import SimClock
    from drivers.registry import CellResources
    from sim_drivers.devices.camera import SimDepthCamera
    from sim_drivers.world import world_from_resources

    try:
        res = CellResources(SimClock(), config=config, seed=int(config.get("seed") or 0))
        world = world_from_resources(res)
        cam = SimDepthCamera.on_world(world, SimDepthCamera.Options(**camera_options), name=name)
        conn.send(("ready", None))
    except Exception as e:  # noqa: BLE001 -- reported to the parent, which fails the captures
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            break
        if msg is None:
            break
        try:
            _apply(world, msg)
            f = cam.render(stamp=msg["time"])
            conn.send(("frame", (f.image, f.depth, f.stamp)))
        except Exception as e:  # noqa: BLE001
            conn.send(("error", f"{type(e).__name__}: {e}"))
    res.close()


def _plain(obj: Any) -> Any:
    if hasattr(obj, "model_dump"):
        return obj.model_dump()
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    return obj


class MirroredDepthCamera:
    """Backend of the depth spool emulator: frames of `camera` (a SimDepthCamera on the real-time
    world) rendered in a child process from snapshots taken under `lock`."""

    def __init__(self, camera: Any, config: Any, lock: Any, name: str = "camera",
                 start_timeout_s: float = 60.0, seed: int | None = None):
        self.camera = camera
        self.world = camera.world
        self.lock = lock
        self.options = camera.options
        self.start_timeout_s = start_timeout_s
        cfg = {"world": _plain(getattr(config, "world", None) if not isinstance(config, dict)
                               else config.get("world")),
               "stations": _plain(getattr(config, "stations", None) if not isinstance(config, dict)
                                  else config.get("stations")),
               "seed": getattr(config, "seed", None) if not isinstance(config, dict)
               else config.get("seed")}
        if seed is not None:  # the run's seed (the world's), which may not be the config's
            cfg["seed"] = int(seed)
        ctx = mp.get_context("spawn")  # no fork of a process holding a pybullet client
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, cfg, self.options.model_dump(), name),
                                 name=f"mirror-camera:{name}", daemon=True)
        self._proc.start()
        child.close()
        self._ready = False
        self._error: str | None = None
        self._render_lock = threading.Lock()  # one frame in the pipe at a time
        self.renders = 0
        self.render_s: list[float] = []

    # the DepthCamera surface the spool emulator uses
    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.camera.intrinsics

    @property
    def pose(self) -> Pose:
        return self.camera.pose

    def _wait_ready(self) -> None:
        if self._ready:
            return
        if self._error:
            raise DeviceFault(f"mirror camera failed: {self._error}")
        if not self._conn.poll(self.start_timeout_s):
            raise DeviceTimeout(f"mirror camera process not ready within {self.start_timeout_s} s")
        kind, payload = self._conn.recv()
        if kind != "ready":
            self._error = str(payload)
            raise DeviceFault(f"mirror camera failed to start: {payload}")
        self._ready = True

    def render(self, snap: dict, timeout_s: float = 10.0) -> DepthFrame:
        with self._render_lock:
            self._wait_ready()
            t0 = time.monotonic()
            self._conn.send(snap)
            if not self._conn.poll(timeout_s):
                raise DeviceTimeout(f"mirror render took longer than {timeout_s} s")
            kind, payload = self._conn.recv()
            self.render_s.append(time.monotonic() - t0)
            if kind != "frame":
                raise DeviceFault(f"mirror render failed: {payload}")
            image, depth, stamp = payload
            self.renders += 1
            return DepthFrame(image=image, depth=np.asarray(depth, np.float32),
                              intrinsics=self.camera.intrinsics, camera_pose=self.camera.pose,
                              stamp=float(stamp))

    def capture(self, roi=None) -> Job:
        # the mirror renders whole frames: `roi` is not used (frame.roi None)
        job = Job("mirrored capture", device=self.camera.name)
        threading.Thread(target=self._expose, args=(job,), daemon=True,
                         name="mirror-camera-exposure").start()
        return job

    def _expose(self, job: Job) -> None:
        o = self.options
        try:
            time.sleep(o.exposure_s)
            t_exp = time.monotonic()
            with self.lock:
                snap = world_snapshot(self.world)
            frame = self.render(snap)
            rest = t_exp + o.processing_s - time.monotonic()
            if rest > 0:
                time.sleep(rest)
            job.succeed(frame)
        except (DeviceFault, DeviceTimeout) as e:
            job.fail(e)
        except Exception as e:  # noqa: BLE001 -- a broken snapshot is a camera fault, not a crash
            job.fail(DeviceFault(f"mirror capture failed: {type(e).__name__}: {e}"))

    def close(self) -> None:
        try:
            self._conn.send(None)
        except (OSError, BrokenPipeError):
            pass
        self._proc.join(3.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2.0)
        self._conn.close()

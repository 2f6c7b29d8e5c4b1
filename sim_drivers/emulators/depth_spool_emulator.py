"""Live frame source for the depth replay adapter's spool mode (drivers/depth_replay.py).

The Ensenso has no wire protocol we can emulate: NxLib talks GigE Vision to the camera and does
the stereo matching on the host, so there is nothing between "our adapter" and "the device" that
a loopback server could speak. The honest hand-off we can put on a boundary is the one of a frame
grabber or an SDK bridge process: frames as files in a directory. This source watches the spool
directory for trigger files, exposes the backing camera (the simulated Ensenso-like camera on the
real-time world, with its exposure + processing latency in world time), and renames each frame
into place in the replay format. Adapter and source share nothing but the directory.

Protocol: see drivers/depth_replay.py (camera.json, trigger-NNNNNN.json, frame-NNNNNN.npz).

Fault hooks (`faults`): delay_s holds every frame back, silent stops answering triggers (the
adapter's capture times out), corrupt writes a truncated .npz (the adapter's checks reject it),
fault_code answers with a frame whose depth has the wrong shape (a device that sends garbage),
drop() removes camera.json (the next connect fails).

Locking: the backing camera lives on the world the real-time driver steps; every call into it
holds `lock`. Rendering (pybullet's TinyRenderer, ~0.2 s on this machine) runs inside the world
step that ends the exposure and holds the GIL, so the whole process pauses while a frame is
rendered (docs/drivers_devices.md, HIL limits).
"""
from __future__ import annotations

import json
import os
import threading
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np

from drivers.depth_replay import write_frame
from drivers.types import DepthFrame, JobState

from .faults import FaultHooks


class DepthSpoolEmulator:
    """Serve `backend` (a DepthCamera) through the spool directory `path`."""

    def __init__(self, backend: Any, path: str | Path, lock: Any = None, poll_s: float = 0.005,
                 faults: FaultHooks | None = None, frame_timeout_s: float = 10.0):
        self.backend = backend
        self.path = Path(path)
        self.lock = lock if lock is not None else nullcontext()
        self.poll_s = poll_s
        self.frame_timeout_s = frame_timeout_s
        self.faults = faults or FaultHooks()
        self.faults.on_drop(self._drop)
        self.pending: list[tuple[int, Any, float]] = []   # (seq, backing job, wall deadline)
        self.ready: list[tuple[float, int, DepthFrame]] = []  # (release time, seq, frame)
        self.served = 0
        self.failed = 0
        self.triggers = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- lifecycle -----------------------------------------------------------------------------
    def start(self) -> "DepthSpoolEmulator":
        self.path.mkdir(parents=True, exist_ok=True)
        with self.lock:
            k, pose = self.backend.intrinsics, self.backend.pose
        info = {"intrinsics": [k.width, k.height, k.fx, k.fy, k.cx, k.cy],
                "pose": pose.as_matrix().tolist()}
        tmp = self.path / ".camera.json.tmp"
        tmp.write_text(json.dumps(info))
        os.replace(tmp, self.path / "camera.json")
        self._thread = threading.Thread(target=self._run, name="depth-spool-emu", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        with self.lock:
            for _, job, _ in self.pending:
                job.cancel()
        self.pending.clear()

    stop = close

    def _drop(self) -> None:
        (self.path / "camera.json").unlink(missing_ok=True)

    # --- serving -------------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            try:
                self._serve_once()
            except Exception:  # noqa: BLE001 -- one bad trigger must not stop the source
                self.failed += 1

    def _serve_once(self) -> None:
        for trig in sorted(self.path.glob("trigger-*.json")):
            try:
                seq = int(json.loads(trig.read_text())["seq"])
            except (OSError, ValueError, KeyError, TypeError):
                trig.unlink(missing_ok=True)
                self.failed += 1
                continue
            trig.unlink(missing_ok=True)
            self.triggers += 1
            if self.faults.silent:
                continue
            with self.lock:
                job = self.backend.capture()
            self.pending.append((seq, job, time.monotonic() + self.frame_timeout_s))
        keep = []
        for seq, job, deadline in self.pending:
            with self.lock:
                state = job.poll()
            if state is JobState.SUCCEEDED:
                self.ready.append((time.monotonic() + self.faults.delay_s, seq, job.result))
            elif state is JobState.FAILED or time.monotonic() > deadline:
                self.failed += 1  # no frame: the adapter's capture times out, as on a real camera
            else:
                keep.append((seq, job, deadline))
        self.pending = keep
        now = time.monotonic()
        later = []
        for release, seq, frame in self.ready:
            if release > now:
                later.append((release, seq, frame))
            else:
                self._deliver(seq, frame)
        self.ready = later

    def _deliver(self, seq: int, frame: DepthFrame) -> None:
        final = self.path / f"frame-{seq:06d}.npz"
        tmp = self.path / f".frame-{seq:06d}.tmp.npz"
        if self.faults.fault_code is not None:
            frame = DepthFrame(image=frame.image, depth=np.zeros(3, np.float32),
                               intrinsics=frame.intrinsics, camera_pose=frame.camera_pose,
                               stamp=frame.stamp)
        write_frame(tmp, frame)
        if self.faults.take_corrupt():
            data = tmp.read_bytes()
            tmp.write_bytes(data[: len(data) // 2])
        os.replace(tmp, final)
        self.served += 1

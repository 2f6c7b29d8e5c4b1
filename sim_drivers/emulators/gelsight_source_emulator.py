"""GelSight Mini frame source: a cv2.VideoCapture look-alike replaying what the simulated sensor
renders, so the real adapter (drivers/gelsight.py) runs its whole pipeline on it.

It delivers BGR frames at the native size (default 640x480) at 25 fps, blocking in `read()` like a
UVC camera. The 320x240 view rendered by tactile.gelsight_sim is placed inside a dark border so
that the SDK's crop (15 % of each dimension per side) and resize give that view back.

What it shows, in order of precedence: a TactileSensor `backend` (its capture() result's image,
e.g. the pybullet-backed sim tactile sensor), else the height map set by `set_height_map` rendered
with tactile.gelsight_sim.render (noise from the seeded rng), else the no-contact gel.

Plug it into the adapter with options
  {capture_factory: "sim_drivers.emulators.gelsight_source_emulator:open_capture", device: NAME}
after `GelSightSourceEmulator(name=NAME)` was created (a process-local table maps names).

Fault hooks: delay_s slows every read, silent makes read() block for `silent_block_s` and return
no frame (a hung camera), corrupt returns a truncated frame, fault_code makes read() fail (ok =
False), drop() unplugs the camera until `clear()` (isOpened() False; open fails meanwhile).
"""
from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from .faults import FaultHooks

_SOURCES: dict[str, "GelSightSourceEmulator"] = {}
_LOCK = threading.Lock()


class GelSightSourceEmulator:
    def __init__(self, name: str = "gelsight-emu", backend: Any | None = None,
                 native_size: tuple[int, int] = (640, 480), border_fraction: float = 0.15,
                 fps: float = 25.0, seed: int = 0, silent_block_s: float = 2.0,
                 faults: FaultHooks | None = None, lock: Any = None):
        from contextlib import nullcontext

        from tactile import gelsight_sim as gs

        self._gs = gs
        self.name, self.backend = name, backend
        self.lock = lock if lock is not None else nullcontext()
        self.native_size, self.border_fraction = native_size, border_fraction
        self.period = 1.0 / fps
        self.rng = np.random.default_rng(seed)
        self.silent_block_s = silent_block_s
        self.faults = faults or FaultHooks()
        self.unplugged = False
        self.faults.on_drop(lambda: setattr(self, "unplugged", True))
        self._height: np.ndarray | None = None
        self._next = time.monotonic()
        self.frames_served = 0
        with _LOCK:
            _SOURCES[name] = self

    def set_height_map(self, height_mm: np.ndarray | None) -> None:
        """What the gel is pressed by from now on (mm indentation, 240 x 320), None: nothing."""
        self._height = None if height_mm is None else np.asarray(height_mm, dtype=np.float64)

    def clear_faults(self) -> None:
        self.faults.clear()
        self.unplugged = False

    def close(self) -> None:
        with _LOCK:
            if _SOURCES.get(self.name) is self:
                del _SOURCES[self.name]

    # --- what the camera sees --------------------------------------------------------------
    def view_rgb(self) -> np.ndarray:
        if self.backend is not None:
            with self.lock:
                job = self.backend.capture()
            end = time.monotonic() + 1.0
            while True:
                with self.lock:
                    state = job.poll()
                if state.value != "running" or time.monotonic() > end:
                    break
                time.sleep(0.001)
            if job.result is not None:
                return job.result.image
        gs = self._gs
        h = self._height if self._height is not None else np.zeros((gs.HEIGHT_PX, gs.WIDTH_PX))
        return gs.render(h, gs.MM_PER_PIXEL, self.rng)

    def native_frame(self) -> np.ndarray:
        import cv2

        w, h = self.native_size
        by, bx = int(h * self.border_fraction), int(w * self.border_fraction)
        frame = np.full((h, w, 3), 18, np.uint8)  # dark housing around the lit gel
        view = cv2.resize(self.view_rgb(), (w - 2 * bx, h - 2 * by),
                          interpolation=cv2.INTER_LINEAR)
        frame[by:h - by, bx:w - bx] = cv2.cvtColor(view, cv2.COLOR_RGB2BGR)
        return frame

    # --- cv2.VideoCapture look-alike ---------------------------------------------------------
    def isOpened(self) -> bool:  # noqa: N802 (OpenCV's name)
        return not self.unplugged

    def set(self, prop: int, value: float) -> bool:
        if prop == 3:
            self.native_size = (int(value), self.native_size[1])
        elif prop == 4:
            self.native_size = (self.native_size[0], int(value))
        return True

    def get(self, prop: int) -> float:
        return {3: self.native_size[0], 4: self.native_size[1], 5: 1.0 / self.period}.get(prop, 0)

    def release(self) -> None:
        pass

    def read(self) -> tuple[bool, np.ndarray | None]:
        f = self.faults
        if self.unplugged:
            time.sleep(0.05)
            return False, None
        if f.silent:
            time.sleep(self.silent_block_s)
            return False, None
        # pace at the frame rate, like a camera delivering frames
        now = time.monotonic()
        self._next = max(self._next + self.period, now)
        time.sleep(max(0.0, self._next - now) + f.delay_s)
        if f.fault_code is not None:
            return False, None
        frame = self.native_frame()
        self.frames_served += 1
        if f.take_corrupt():
            return True, frame[: frame.shape[0] // 3, :, :2].copy()  # truncated, 2 channels
        return True, frame


def open_capture(device: Any, api: int = 0) -> GelSightSourceEmulator | None:
    """Capture factory for the adapter's `capture_factory` option: the emulator named `device`,
    or None (camera absent) when there is none or it is unplugged."""
    with _LOCK:
        src = _SOURCES.get(str(device))
    if src is None or src.unplugged:
        return None
    return src

"""GelSight Mini tactile sensor as a UVC camera through OpenCV (adapter "gelsight.uvc").

Sources (shared/reference/protocols.md section 5): the Mini is a USB UVC camera, listed under
/dev/v4l/by-id/ on Linux (gsrobotics `utilities/gelsightmini.py`); its processed frame is the
native frame with a border of 15 % of each dimension cropped from every side, resized to 320x240
(gsrobotics `utilities/image_processing.py` crop_and_resize, `default_config.json`); 25 fps;
0.0634 mm per pixel at 320x240 (gs_sdk `gsmini.yaml`; older demos use 0.0625/0.063, so it is an
option). The height map comes from `drivers.photometric` (learned photometric stereo + Poisson).

The camera is opened with a capture factory (default `cv2:VideoCapture`, called with the device
and an OpenCV API preference); the emulator (sim_drivers/emulators/gelsight_source_emulator.py)
plugs in through the same option, so no simulator code is imported here. A reader thread grabs
frames continuously (as a camera driver does) so a capture job never blocks a tick; a camera that
stops delivering frames, returns an error or a frame of the wrong size turns into a typed error
within `frame_timeout_s`, and the reader reopens the device after a failure.

The no-contact reference frame is recorded at connect (mean of `reference_frames` frames):
nothing may touch the gel then. The photometric model comes from `model_path` (an .npz written
by `PhotometricModel.save`) or, if unset, is calibrated on the simulated sensor at connect.
"""
from __future__ import annotations

import importlib
import threading
import time
from typing import Any, Union

import numpy as np
from pydantic import Field

from .errors import DeviceTimeout, Disconnected, DriverError, ProtocolError
from .interfaces import TactileSensor
from .interfaces import DeviceOptions
from .job import Job
from .types import TactileFrame


class GelSightOptions(DeviceOptions):
    device: Union[int, str] = Field(0, description="camera index or /dev/v4l/by-id/... path")
    capture_factory: str = Field("cv2:VideoCapture", description="module:callable(device, api)")
    api_preference: int | None = Field(None, description="cv2.CAP_V4L2 etc.; None: CAP_ANY")
    native_width: int | None = Field(None, description="request this frame size from the UVC")
    native_height: int | None = None
    border_fraction: float = Field(0.15, ge=0.0, le=0.49)
    width: int = Field(320, ge=16)
    height: int = Field(240, ge=16)
    mm_per_pixel: float = Field(0.0634, gt=0)
    model_path: str | None = None
    calibration_presses: int = Field(40, ge=5, le=500)
    reference_frames: int = Field(5, ge=1, le=100)
    frame_timeout_s: float = Field(1.0, gt=0, le=30, description="no new frame: DeviceTimeout")
    reopen_after_s: float = Field(0.5, gt=0, le=30)
    contact_threshold: float | None = Field(None, ge=0, description="override the model's")


def crop_and_resize(frame: np.ndarray, size: tuple[int, int], border_fraction: float
                    ) -> np.ndarray:
    """Cut `border_fraction` of the height from top and bottom and of the width from left and
    right, then resize to `size` (width, height), as the GelSight SDK does."""
    import cv2

    h, w = frame.shape[:2]
    by, bx = int(h * border_fraction), int(w * border_fraction)
    inner = frame[by:h - by, bx:w - bx]
    return cv2.resize(inner, size, interpolation=cv2.INTER_AREA)


class GelSightMini(TactileSensor):
    Options = GelSightOptions

    def __init__(self, name: str, options: GelSightOptions | None = None, resources=None):
        super().__init__(name)
        self.opts = options or GelSightOptions()
        self.clock = getattr(resources, "clock", None)
        self.model = None
        self._cap: Any = None
        self._lock = threading.Condition()
        self._frame: np.ndarray | None = None  # latest processed RGB frame
        self._frame_t = -1.0
        self._seq = 0
        self._error: DriverError | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pending: list[tuple[int, "_CaptureJob"]] = []
        self.frames = 0
        self.bad_frames = 0

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic()

    # --- camera --------------------------------------------------------------------------------
    def _open(self) -> Any:
        o = self.opts
        mod, _, fn = o.capture_factory.partition(":")
        try:
            factory = getattr(importlib.import_module(mod), fn)
        except (ImportError, AttributeError) as e:
            raise Disconnected(f"capture factory {o.capture_factory!r} not found: {e}",
                               self.name) from e
        api = o.api_preference
        if api is None:
            api = 0  # cv2.CAP_ANY
        try:
            cap = factory(o.device, api)
        except Exception as e:  # OpenCV backends raise cv2.error and others
            raise Disconnected(f"cannot open camera {o.device!r}: {e}", self.name) from e
        if cap is None or not cap.isOpened():
            raise Disconnected(f"camera {o.device!r} did not open (unplugged? permissions on "
                               f"/dev/video*?)", self.name)
        if o.native_width and o.native_height:
            cap.set(3, o.native_width)   # CAP_PROP_FRAME_WIDTH
            cap.set(4, o.native_height)  # CAP_PROP_FRAME_HEIGHT
        return cap

    def _process(self, raw: Any) -> np.ndarray:
        import cv2

        if not isinstance(raw, np.ndarray) or raw.dtype != np.uint8 or raw.ndim != 3 \
                or raw.shape[2] != 3 or raw.shape[0] < 16 or raw.shape[1] < 16:
            desc = (f"{raw.shape} {raw.dtype}" if isinstance(raw, np.ndarray) else
                    type(raw).__name__)
            raise ProtocolError(f"camera frame {desc} is not an H x W x 3 uint8 image",
                                self.name)
        small = crop_and_resize(raw, (self.opts.width, self.opts.height),
                                self.opts.border_fraction)
        return cv2.cvtColor(small, cv2.COLOR_BGR2RGB)  # OpenCV delivers BGR

    def _reader(self) -> None:
        o = self.opts
        while not self._stop.is_set():
            if self._cap is None:
                try:
                    self._cap = self._open()
                except DriverError as e:
                    self._set_error(e)
                    self._stop.wait(o.reopen_after_s)
                    continue
            try:
                ok, raw = self._cap.read()
            except Exception as e:  # a backend error mid-stream
                ok, raw = False, None
                self._set_error(Disconnected(f"camera read failed: {e}", self.name))
            if self._stop.is_set():
                break
            if not ok:
                self._set_error(Disconnected(f"camera {o.device!r} returned no frame "
                                             f"(disconnected?); reopening", self.name))
                self._release()
                self._stop.wait(o.reopen_after_s)
                continue
            try:
                frame = self._process(raw)
            except ProtocolError as e:
                self.bad_frames += 1
                self._set_error(e)
                continue
            with self._lock:
                self._frame, self._frame_t, self._error = frame, time.monotonic(), None
                self._seq += 1
                self.frames += 1
                seq = self._seq
                due = [j for s, j in self._pending if s < seq]
                self._pending = [(s, j) for s, j in self._pending if s >= seq]
                self._lock.notify_all()
            for job in due:
                self._finish(job, frame)

    def _set_error(self, e: DriverError) -> None:
        with self._lock:
            self._error = e
            self._lock.notify_all()

    def _release(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            try:
                cap.release()
            except Exception:
                pass

    def _finish(self, job: "_CaptureJob", frame: np.ndarray) -> None:
        try:
            hmap = self.model.height_map(frame)
        except (ValueError, FloatingPointError) as e:
            job.fail(ProtocolError(f"height map failed: {e}", self.name))
            return
        job.succeed(TactileFrame(image=frame, height_map=hmap,
                                 mm_per_pixel=self.opts.mm_per_pixel, stamp=self._now()))

    def latest_frame(self, timeout: float | None = None) -> np.ndarray:
        """Next processed RGB frame (blocking up to `timeout`, default frame_timeout_s)."""
        timeout = self.opts.frame_timeout_s if timeout is None else timeout
        with self._lock:
            seq0 = self._seq
            ok = self._lock.wait_for(lambda: self._seq > seq0 or self._stop.is_set(), timeout)
            if not ok:
                if self._error is not None:
                    raise self._error
                raise DeviceTimeout(f"no frame within {timeout:.2f} s", self.name)
            return self._frame

    # --- lifecycle -----------------------------------------------------------------------------
    def connect(self) -> None:
        from . import photometric

        o = self.opts
        self._cap = self._open()
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, name=f"gelsight:{self.name}",
                                        daemon=True)
        self._thread.start()
        try:
            frames = [self.latest_frame().astype(np.float64) for _ in range(o.reference_frames)]
        except DriverError:
            self.close()
            raise
        reference = np.mean(frames, axis=0)
        if o.model_path:
            try:
                model = photometric.PhotometricModel.load(o.model_path)
            except ValueError as e:
                self.close()
                raise ProtocolError(str(e), self.name) from e
        else:
            model = photometric.calibrate_on_renderer(o.calibration_presses)
        if model.shape != (o.height, o.width):
            self.close()
            raise ProtocolError(f"model calibrated for {model.shape}, frames are "
                                f"{(o.height, o.width)}", self.name)
        # the model's gradients are relative to this sensor's own no-contact frame
        model.reference = reference
        model.mm_per_pixel = o.mm_per_pixel
        if o.contact_threshold is not None:
            model.contact_threshold = o.contact_threshold
        self.model = model
        self.connected = True

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            self._lock.notify_all()
        if self._thread is not None:
            self._thread.join(max(2.0, self.opts.frame_timeout_s + 0.5))
            self._thread = None
        self._release()
        for _, job in self._pending:
            job.fail(Disconnected("sensor closed", self.name))
        self._pending = []
        self.connected = False

    # --- TactileSensor -------------------------------------------------------------------------
    def capture(self) -> Job:
        """A frame taken after this call, with its height map (computed in the reader thread)."""
        job = _CaptureJob(self)
        if not self.connected:
            job.fail(Disconnected("sensor not connected", self.name))
            return job
        with self._lock:
            self._pending.append((self._seq, job))
        return job


class _CaptureJob(Job):
    def __init__(self, dev: GelSightMini):
        super().__init__("tactile capture", device=dev.name)
        self.dev = dev
        self.t0 = time.monotonic()

    def update(self) -> None:
        d = self.dev
        if time.monotonic() - self.t0 > d.opts.frame_timeout_s:
            with d._lock:
                d._pending = [(s, j) for s, j in d._pending if j is not self]
                err = d._error
            if err is not None:
                raise type(err)(f"capture failed: {err.message}", d.name, err.code)
            raise DeviceTimeout(f"no frame within {d.opts.frame_timeout_s:.2f} s", d.name)

"""Depth camera that replays recorded frames from disk (adapter "replay.camera").

A recording is a directory of `.npz` files (sorted by name) or one `.npz` file, each holding:
- `depth`: H x W float (metres along the optical axis; NaN or 0 where the sensor saw nothing)
- `image`: H x W uint8 grey or H x W x 3 uint8 colour (optional: a grey copy of depth if absent)
- `intrinsics`: [width, height, fx, fy, cx, cy], or a 3 x 3 camera matrix K
- `pose`: camera frame in the world, a 4 x 4 matrix or [x, y, z, qx, qy, qz, qw]
- `stamp` (optional): seconds
`write_frame` writes exactly this format (e.g. from a simulated or a real capture).

Spool mode (`mode: spool`): the same format, delivered live by a frame source through a directory
(the hand-off a frame grabber or a vendor-SDK bridge process does: write a file, rename it into
place). The directory protocol, ours (no vendor fact):
- `camera.json`, written by the source when it starts: `{"intrinsics": [w, h, fx, fy, cx, cy],
  "pose": 4x4 list}` (the calibration a real camera reports when it is opened); read at connect;
- `capture()` writes `trigger-NNNNNN.json` (`{"seq": N, "stamp": t}`, atomically: temporary name,
  then rename); the source exposes, processes and renames `frame-NNNNNN.npz` into place; the job
  loads it with the same checks as a recording (a malformed frame fails the job with a
  ProtocolError), removes it, and fails with DeviceTimeout if nothing came within `timeout_s`.
  The frame's stamp is the cell-clock time of the trigger (start of the exposure).
Used by the hardware-in-the-loop cell (sim_drivers/emulators/depth_spool_emulator.py): the Ensenso
has no wire protocol we can emulate (NxLib does the stereo matching on the host), so the camera is
the replay adapter fed by a source that renders the real-time simulated world.

Every file is checked when the camera connects; a malformed one is reported with its path, the
key and what was expected (ProtocolError), never a traceback from deep inside numpy. `capture()`
returns the next frame after `exposure_s` of the cell clock (so a replay in simulated time costs no
wall time), cycling when `loop` is set, else failing once the recording is exhausted.
"""
from __future__ import annotations

import json
import os
import time
import zipfile
import zlib
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from .errors import Disconnected, ProtocolError
from .interfaces import DepthCamera, DeviceOptions
from .job import Job
from .types import CameraIntrinsics, DepthFrame, Pose


class ReplayOptions(DeviceOptions):
    path: str = Field(..., description="directory of .npz frames, or one .npz file; spool: the "
                                       "directory a live frame source writes to")
    mode: Literal["recording", "spool"] = "recording"
    loop: bool = True
    exposure_s: float = Field(0.0, ge=0, le=10, description="cell-clock time per capture")
    timeout_s: float = Field(5.0, gt=0, le=60, description="spool: longest wait for a frame")
    poll_s: float = Field(0.005, gt=0, le=1, description="spool: wait between looks at the "
                                                         "directory while connecting")


def _intrinsics(a: np.ndarray, shape: tuple[int, int], where: str) -> CameraIntrinsics:
    a = np.asarray(a, dtype=float)
    h, w = shape
    if a.shape == (6,):
        k = CameraIntrinsics(int(a[0]), int(a[1]), *map(float, a[2:]))
    elif a.shape == (3, 3):
        k = CameraIntrinsics(w, h, float(a[0, 0]), float(a[1, 1]), float(a[0, 2]),
                             float(a[1, 2]))
    else:
        raise ProtocolError(f"{where}: 'intrinsics' must be [width, height, fx, fy, cx, cy] or "
                            f"a 3x3 matrix, got shape {a.shape}")
    if (k.width, k.height) != (w, h) or k.fx <= 0 or k.fy <= 0:
        raise ProtocolError(f"{where}: intrinsics {k} do not fit a {w}x{h} depth image")
    return k


def _pose(a: np.ndarray, where: str) -> Pose:
    a = np.asarray(a, dtype=float)
    try:
        if a.shape == (4, 4):
            return Pose.from_matrix(a)
        if a.shape == (7,):
            return Pose(tuple(a[:3]), tuple(a[3:]))
    except ValueError as e:
        raise ProtocolError(f"{where}: 'pose' is not a rigid transform ({e})") from e
    raise ProtocolError(f"{where}: 'pose' must be a 4x4 matrix or [x y z qx qy qz qw], got shape "
                        f"{a.shape}")


def load_frame(path: str | Path) -> DepthFrame:
    """Read and check one recorded frame."""
    where = str(path)
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ProtocolError(f"{where}: not a readable .npz file ({e})") from e
    try:
        return _frame_from(z, where)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        # a damaged member of the archive shows only when it is read
        raise ProtocolError(f"{where}: damaged .npz file ({type(e).__name__}: {e})") from e


def _frame_from(z, where: str) -> DepthFrame:
    with z:
        for key in ("depth", "intrinsics", "pose"):
            if key not in z.files:
                raise ProtocolError(f"{where}: missing key '{key}' (has {sorted(z.files)})")
        depth = np.asarray(z["depth"])
        if depth.ndim != 2 or depth.dtype.kind not in "fiu":
            raise ProtocolError(f"{where}: 'depth' must be an H x W array of metres, got "
                                f"{depth.shape} {depth.dtype}")
        depth = depth.astype(np.float32)
        depth[~(depth > 0)] = np.nan
        if "image" in z.files:
            image = np.asarray(z["image"])
            if image.dtype != np.uint8 or image.shape[:2] != depth.shape or \
                    image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
                raise ProtocolError(f"{where}: 'image' must be uint8 {depth.shape} or "
                                    f"{depth.shape + (3,)}, got {image.shape} {image.dtype}")
        else:
            finite = np.nan_to_num(depth, nan=0.0)
            top = float(finite.max()) or 1.0
            image = (finite / top * 255).astype(np.uint8)
        k = _intrinsics(z["intrinsics"], depth.shape, where)
        pose = _pose(z["pose"], where)
        stamp = float(z["stamp"]) if "stamp" in z.files else 0.0
    return DepthFrame(image=image, depth=depth, intrinsics=k, camera_pose=pose, stamp=stamp)


def write_frame(path: str | Path, frame: DepthFrame) -> Path:
    """Record a DepthFrame in the replay format."""
    k = frame.intrinsics
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, depth=np.asarray(frame.depth, np.float32), image=frame.image,
                        intrinsics=np.array([k.width, k.height, k.fx, k.fy, k.cx, k.cy]),
                        pose=frame.camera_pose.as_matrix(), stamp=frame.stamp)
    return path


class ReplayDepthCamera(DepthCamera):
    Options = ReplayOptions

    def __init__(self, name: str, options: ReplayOptions, resources=None):
        super().__init__(name)
        self.opts = options
        self.clock = getattr(resources, "clock", None)
        self.frames: list[DepthFrame] = []
        self.index = 0

    def _now(self) -> float:
        return self.clock.now() if self.clock is not None else time.monotonic()

    def connect(self) -> None:
        if self.opts.mode == "spool":
            self._connect_spool()
            return
        p = Path(self.opts.path)
        if p.is_dir():
            files = sorted(p.glob("*.npz"))
        elif p.is_file():
            files = [p]
        else:
            raise Disconnected(f"recording {p} does not exist", self.name)
        if not files:
            raise Disconnected(f"recording {p} holds no .npz frames", self.name)
        frames = []
        for f in files:
            try:
                frames.append(load_frame(f))
            except ProtocolError as e:
                e.device = self.name
                raise
        self.frames, self.index = frames, 0
        self.connected = True

    def _connect_spool(self) -> None:
        d = Path(self.opts.path)
        info = d / "camera.json"
        deadline = time.monotonic() + self.opts.timeout_s
        while not info.is_file():  # the source may still be starting
            if time.monotonic() > deadline:
                raise Disconnected(f"no frame source at {d} ({info.name} missing after "
                                   f"{self.opts.timeout_s} s)", self.name)
            time.sleep(self.opts.poll_s)
        try:
            cal = json.loads(info.read_text())
            k = np.asarray(cal["intrinsics"], dtype=float)
            if k.shape != (6,):
                raise ProtocolError(f"{info}: 'intrinsics' must be [width, height, fx, fy, cx, "
                                    f"cy], got shape {k.shape}")
            self._spool_k = _intrinsics(k, (int(k[1]), int(k[0])), str(info))
            self._spool_pose = _pose(np.asarray(cal["pose"], dtype=float), str(info))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ProtocolError(f"{info}: not a camera description ({type(e).__name__}: {e})",
                                self.name) from e
        except ProtocolError as e:
            e.device = self.name
            raise
        for stale in list(d.glob("trigger-*.json")) + list(d.glob("frame-*.npz")):
            stale.unlink(missing_ok=True)  # left by an earlier session: not ours to deliver
        self._seq = 0
        self.connected = True

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self.opts.mode == "spool":
            self._require_spool()
            return self._spool_k
        return self._current().intrinsics

    @property
    def pose(self) -> Pose:
        if self.opts.mode == "spool":
            self._require_spool()
            return self._spool_pose
        return self._current().camera_pose

    def _require_spool(self) -> None:
        if not self.connected:
            raise Disconnected("spool camera not connected", self.name)

    def _current(self) -> DepthFrame:
        if not self.frames:
            raise Disconnected("replay camera not connected", self.name)
        return self.frames[min(self.index, len(self.frames) - 1)]

    def capture(self, roi=None) -> Job:
        # recorded / spooled frames are whole frames: `roi` is not used (frame.roi None)
        if self.opts.mode == "spool":
            if not self.connected:
                from .job import FailedJob

                return FailedJob("spool capture", Disconnected("not connected", self.name),
                                 self.name)
            self._seq += 1
            return _SpoolJob(self, self._seq)
        if not self.frames:
            from .job import FailedJob

            return FailedJob("replay capture", Disconnected("not connected", self.name),
                             self.name)
        if self.index >= len(self.frames):
            if not self.opts.loop:
                from .job import FailedJob

                return FailedJob("replay capture", Disconnected(
                    f"recording exhausted after {len(self.frames)} frames", self.name), self.name)
            self.index = 0
        frame = self.frames[self.index]
        self.index += 1
        return _ExposureJob(self, frame)


class _ExposureJob(Job):
    def __init__(self, cam: ReplayDepthCamera, frame: DepthFrame):
        super().__init__("replay capture", device=cam.name)
        self.cam, self.frame = cam, frame
        self.t_done = cam._now() + cam.opts.exposure_s
        self.update()

    def update(self) -> None:
        now = self.cam._now()
        if now >= self.t_done:
            f = self.frame
            self.succeed(DepthFrame(image=f.image, depth=f.depth, intrinsics=f.intrinsics,
                                    camera_pose=f.camera_pose, stamp=now))


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)  # the reader sees the whole file or none


class _SpoolJob(Job):
    """One live capture: trigger file out, frame file back (see the module docstring)."""

    def __init__(self, cam: ReplayDepthCamera, seq: int):
        super().__init__("spool capture", on_cancel=self._withdraw, device=cam.name)
        self.cam, self.seq = cam, seq
        d = Path(cam.opts.path)
        self.trigger = d / f"trigger-{seq:06d}.json"
        self.frame_path = d / f"frame-{seq:06d}.npz"
        self.t0 = cam._now()
        self.deadline = time.monotonic() + cam.opts.timeout_s
        try:
            _write_atomic(self.trigger, json.dumps({"seq": seq, "stamp": self.t0}))
        except OSError as e:
            self.fail(Disconnected(f"cannot write the trigger {self.trigger}: {e}", cam.name))

    def _withdraw(self) -> None:
        self.trigger.unlink(missing_ok=True)
        self.frame_path.unlink(missing_ok=True)

    def update(self) -> None:
        if self.frame_path.is_file():
            try:
                f = load_frame(self.frame_path)
            except ProtocolError as e:
                e.device = self.cam.name
                self.fail(e)
                return
            finally:
                self.frame_path.unlink(missing_ok=True)
            self.succeed(DepthFrame(image=f.image, depth=f.depth, intrinsics=f.intrinsics,
                                    camera_pose=f.camera_pose, stamp=self.t0))
        elif time.monotonic() > self.deadline:
            self.trigger.unlink(missing_ok=True)
            from .errors import DeviceTimeout

            self.fail(DeviceTimeout(f"no frame {self.frame_path.name} within "
                                    f"{self.cam.opts.timeout_s} s", self.cam.name))

"""Intel RealSense depth camera through pyrealsense2 (adapter "realsense.rs2").

pyrealsense2 (librealsense's Python binding) is imported only when this adapter is constructed;
without it the constructor raises a DriverError that says what to install.

Use of the librealsense API: a pipeline with a z16 depth stream and an rgb8 colour stream,
`rs.align(rs.stream.color)` so depth is registered to the colour image, the depth scale from the
first depth sensor (metres per unit), intrinsics (fx, fy, ppx, ppy) of the colour stream profile,
`wait_for_frames(timeout_ms)` per capture in a worker thread. Depth 0 means no data (NaN here).
UNVERIFIED here: not run against a camera (no pyrealsense2 on the build machine); tests check that
a missing SDK gives the clear error.
"""
from __future__ import annotations

import threading
from typing import Sequence

import numpy as np
from pydantic import Field

from .errors import DeviceTimeout, Disconnected, DriverError
from .interfaces import DepthCamera, DeviceOptions
from .job import Job
from .types import CameraIntrinsics, DepthFrame, Pose


class RealSenseOptions(DeviceOptions):
    serial: str | None = Field(None, description="None: the first camera found")
    width: int = 1280
    height: int = 720
    fps: int = 15
    pose: Sequence[float] = Field((0, 0, 1.0, 1, 0, 0, 0), description="x y z qx qy qz qw")
    timeout_s: float = Field(2.0, gt=0, le=30)


def _import_rs():
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise DriverError("adapter realsense.rs2 needs pyrealsense2 (`pip install pyrealsense2`, "
                          "librealsense); it was not found. Install it or choose another camera "
                          "adapter (replay.camera, sim.camera).") from e
    return rs


class RealSenseCamera(DepthCamera):
    Options = RealSenseOptions

    def __init__(self, name: str, options: RealSenseOptions, resources=None):
        super().__init__(name)
        self.opts = options
        self.rs = _import_rs()
        self.clock = getattr(resources, "clock", None)
        self.pipeline = None
        self._k: CameraIntrinsics | None = None
        self._scale = 0.001
        self._pose = Pose(tuple(options.pose[:3]), tuple(options.pose[3:]))

    def connect(self) -> None:
        rs, o = self.rs, self.opts
        try:
            cfg = rs.config()
            if o.serial:
                cfg.enable_device(o.serial)
            cfg.enable_stream(rs.stream.depth, o.width, o.height, rs.format.z16, o.fps)
            cfg.enable_stream(rs.stream.color, o.width, o.height, rs.format.rgb8, o.fps)
            self.pipeline = rs.pipeline()
            profile = self.pipeline.start(cfg)
            self._scale = profile.get_device().first_depth_sensor().get_depth_scale()
            intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
            self._k = CameraIntrinsics(intr.width, intr.height, intr.fx, intr.fy, intr.ppx,
                                       intr.ppy)
            self._align = rs.align(rs.stream.color)
        except Exception as e:  # RuntimeError from librealsense
            raise Disconnected(f"RealSense {o.serial or '(first)'}: {e}", self.name) from e
        self.connected = True

    def close(self) -> None:
        if self.pipeline is not None:
            try:
                self.pipeline.stop()
            except Exception:
                pass
            self.pipeline = None
        self.connected = False

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._k is None:
            raise Disconnected("not connected", self.name)
        return self._k

    @property
    def pose(self) -> Pose:
        return self._pose

    def capture(self, roi=None) -> Job:
        # the D400 computes depth over the whole sensor: `roi` is not used (frame.roi None)
        job = Job("realsense capture", device=self.name)

        def run() -> None:
            try:
                frames = self._align.process(
                    self.pipeline.wait_for_frames(int(self.opts.timeout_s * 1000)))
            except RuntimeError as e:
                job.fail(DeviceTimeout(f"no frames: {e}", self.name))
                return
            depth = np.asanyarray(frames.get_depth_frame().get_data()).astype(np.float32)
            depth *= self._scale
            depth[depth <= 0] = np.nan
            image = np.asanyarray(frames.get_color_frame().get_data()).copy()
            job.succeed(DepthFrame(image=image, depth=depth, intrinsics=self._k,
                                   camera_pose=self._pose,
                                   stamp=self.clock.now() if self.clock is not None else 0.0))

        threading.Thread(target=run, daemon=True, name=f"realsense:{self.name}").start()
        return job

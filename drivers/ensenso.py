"""Ensenso structured-light stereo camera through the vendor NxLib (adapter "ensenso.nxlib").

The NxLib Python interface (`nxlib` on PyPI, shipped with the Ensenso SDK >= 3.3) is imported
only when this adapter is constructed, so a cell without an Ensenso never needs it; without it the
constructor raises a DriverError that says what to install.

Sequence (NxLib command names, as in the Ensenso SDK manual and the ensenso_camera ROS driver):
Open (by serial) -> per capture: Capture, ComputeDisparityMap, ComputePointMap -> read the point
map (H x W x 3, millimetres, NaN where invalid) and the rectified left image from the camera's
Images node. Depth is the point map's z in metres; intrinsics come from the rectified left camera
matrix (Calibration/Dynamic/Stereo/Left/Camera, UNVERIFIED path), the pose from the `pose` option
(hand-eye calibration result).

UNVERIFIED: this adapter has not been run against an Ensenso or the SDK here (no SDK on the build
machine); the tree paths are from the SDK documentation as we understood it. Tests check only that a
missing SDK gives the clear error.
"""
from __future__ import annotations

import threading
from typing import Sequence

import numpy as np
from pydantic import Field

from .errors import DeviceFault, Disconnected, DriverError
from .interfaces import DepthCamera, DeviceOptions
from .job import Job
from .types import CameraIntrinsics, DepthFrame, PixelBox, Pose


class EnsensoOptions(DeviceOptions):
    serial: str = Field(..., description="camera serial number as NxLib lists it")
    pose: Sequence[float] = Field((0, 0, 1.0, 1, 0, 0, 0), description="x y z qx qy qz qw")
    parameter_file: str | None = Field(None, description="NxView JSON parameter set to load")
    timeout_s: float = Field(10.0, gt=0, le=60)


def _import_nxlib():
    try:
        import nxlib  # noqa: F401
        import nxlib.api as api
        from nxlib import NxLibCommand, NxLibItem
    except ImportError as e:
        raise DriverError("adapter ensenso.nxlib needs the Ensenso SDK and its Python package "
                          "(`pip install nxlib`, SDK >= 3.3); neither was found. Install them or "
                          "choose another camera adapter (replay.camera, sim.camera).") from e
    return api, NxLibCommand, NxLibItem


class EnsensoCamera(DepthCamera):
    Options = EnsensoOptions

    def __init__(self, name: str, options: EnsensoOptions, resources=None):
        super().__init__(name)
        self.opts = options
        self.api, self.Command, self.Item = _import_nxlib()
        self.clock = getattr(resources, "clock", None)
        self._intrinsics: CameraIntrinsics | None = None
        self._pose = Pose(tuple(options.pose[:3]), tuple(options.pose[3:]))

    def connect(self) -> None:
        try:
            self.api.initialize()
            cmd = self.Command("Open")
            cmd.parameters()["Cameras"] = self.opts.serial
            cmd.execute()
            cam = self.Item()["Cameras"][self.opts.serial]
            if self.opts.parameter_file:
                with open(self.opts.parameter_file) as f:
                    cam["Parameters"].set_json(f.read(), True)
            k = cam["Calibration"]["Dynamic"]["Stereo"]["Left"]["Camera"]
            m = np.array([[k[i][j].as_double() for j in range(3)] for i in range(3)])
            w = cam["Sensor"]["Size"][0].as_int()
            h = cam["Sensor"]["Size"][1].as_int()
            # NxLib stores the matrix column-major: fx at [0][0], cx at [2][0]
            self._intrinsics = CameraIntrinsics(w, h, m[0, 0], m[1, 1], m[2, 0], m[2, 1])
        except DriverError:
            raise
        except Exception as e:  # NxLibException and friends
            raise Disconnected(f"Ensenso {self.opts.serial}: {e}", self.name) from e
        self.connected = True

    def close(self) -> None:
        if self.connected:
            try:
                cmd = self.Command("Close")
                cmd.execute()
            except Exception:
                pass
        self.connected = False

    @property
    def intrinsics(self) -> CameraIntrinsics:
        if self._intrinsics is None:
            raise Disconnected("not connected", self.name)
        return self._intrinsics

    @property
    def pose(self) -> Pose:
        return self._pose

    def _set_area_of_interest(self, roi: PixelBox | None) -> None:
        """Stereo matching only inside `roi` (Parameters/Capture/UseDisparityMapAreaOfInterest,
        Parameters/DisparityMap/AreaOfInterest LeftTop / RightBottom, the node names the
        ensenso_camera ROS driver uses; inclusive corners there, UNVERIFIED), or everywhere."""
        params = self.Item()["Cameras"][self.opts.serial]["Parameters"]
        params["Capture"]["UseDisparityMapAreaOfInterest"] = roi is not None
        if roi is not None:
            aoi = params["DisparityMap"]["AreaOfInterest"]
            aoi["LeftTop"][0], aoi["LeftTop"][1] = roi.u0, roi.v0
            aoi["RightBottom"][0], aoi["RightBottom"][1] = roi.u1 - 1, roi.v1 - 1

    def _grab(self, roi: PixelBox | None = None) -> DepthFrame:
        self._set_area_of_interest(roi)
        for name in ("Capture", "ComputeDisparityMap", "ComputePointMap"):
            self.Command(name).execute()
        images = self.Item()["Cameras"][self.opts.serial]["Images"]
        points = np.asarray(images["PointMap"].get_binary_data(), dtype=np.float32)
        depth = points[..., 2] / 1000.0  # mm -> m
        img = np.asarray(images["Rectified"][0].get_binary_data())
        if img.ndim == 3 and img.shape[2] == 1:
            img = img[..., 0]
        return DepthFrame(image=img.astype(np.uint8), depth=depth, intrinsics=self.intrinsics,
                          camera_pose=self._pose,
                          stamp=self.clock.now() if self.clock is not None else 0.0, roi=roi)

    def capture(self, roi: PixelBox | None = None) -> Job:
        job = Job("ensenso capture", device=self.name)

        def run() -> None:
            try:
                job.succeed(self._grab(roi))
            except Exception as e:
                job.fail(DeviceFault(f"capture failed: {e}", self.name))

        threading.Thread(target=run, daemon=True, name=f"ensenso:{self.name}").start()
        return job

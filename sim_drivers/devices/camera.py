"""`sim.camera`: a fixed Ensenso N35-like stereo depth camera on the pybullet world.

Intrinsics (stated; the N35-802-16-BL data sheet was not retrievable here, so the lens is our
assumption): 1280 x 1024 CMOS sensor (the N35 series' 1.3 MP sensor), 5.3 um pixels, 8 mm lens ->
f = 1509 px full resolution. We capture 2x2 binned, 640 x 512: fx = fy = 754.7 px,
cx = 319.5, cy = 255.5 (FOV 46.0 x 37.5 deg). Stereo baseline 100 mm (assumption).

Rendering: pybullet's CPU TinyRenderer (`p.ER_TINY_RENDERER`, no GL context) gives colour, depth
buffer and the segmentation buffer. Sensor model on top:
- depth noise: stereo triangulation error sigma_z = z^2 * sigma_d / (f * b), sigma_d = 0.08 px
  (subpixel matching), so it grows with the square of the distance (about 2 mm at 1.5 m);
- missing pixels (NaN): surfaces seen at a grazing angle (the Ensenso manual: surfaces observed
  at an angle below ~30 deg cannot be reconstructed), depth discontinuities (one stereo camera
  sees what the other cannot: the far side of a step is lost over the baseline's shadow width),
  outside the working range, and a small random dropout;
- grey image: luma of the rendered colour with shading, plus sensor noise (Gaussian, 8-bit);
- latency: `capture()` returns a Job; the scene is rendered at the end of the exposure (sim time)
  and the frame is delivered after exposure + processing (stereo matching), 0.04 s + 0.45 s by
  default. Behaviours see only the `DepthFrame`.
- area of interest (`capture(roi=...)`, as the Ensenso's disparity-map AreaOfInterest): only the
  box is rendered and matched (outside it depth NaN, grey 0, the frame keeps its size); matching
  time scales with the matched area: processing_s * (f + (1 - f) * area share), f =
  `processing_fixed_share` 0.3 for what does not shrink (readout, rectification) -- our
  assumption, not a measured Ensenso figure. Rendering a sub-window gives the full render's pixels
  to within TinyRenderer's rasterisation at triangle edges (~2 % of grey pixels differ by a level
  or two, depth by < 1e-6), at a cost that scales with its area.
The segmentation buffer stays in the simulator: `ground_truth(frame)` (simulator-only accessor for
tests and labels) returns the body-id mask and the part ids.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import pybullet as p
from pydantic import Field

from drivers.errors import DeviceFault, InvalidCommand
from drivers.interfaces import DepthCamera, DeviceOptions
from drivers.job import Job
from drivers.types import CameraIntrinsics, DepthFrame, PixelBox, Pose

SENSOR_W, SENSOR_H = 1280, 1024
PIXEL_M = 5.3e-6
LENS_F_M = 8.0e-3


def ensenso_n35_intrinsics(binning: int = 2) -> CameraIntrinsics:
    """Pinhole intrinsics of the N35-like camera at the given binning (1 = full 1280 x 1024)."""
    w, h = SENSOR_W // binning, SENSOR_H // binning
    f = LENS_F_M / (PIXEL_M * binning)
    return CameraIntrinsics(width=w, height=h, fx=f, fy=f, cx=(w - 1) / 2, cy=(h - 1) / 2)


def look_at_pose(position, target, up=(0.0, 1.0, 0.0)) -> Pose:
    """Camera frame (Z forward, X right, Y down) at `position` looking at `target`; `up` is the
    world direction that should appear at the top of the image."""
    pos = np.asarray(position, float)
    z = np.asarray(target, float) - pos
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    y = -(up - np.dot(up, z) * z)          # image rows grow downwards: y = -up, made normal to z
    if np.linalg.norm(y) < 1e-6:
        raise ValueError("camera 'up' is parallel to the viewing direction")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, pos
    return Pose.from_matrix(m)


def gl_matrices(pose: Pose, k: CameraIntrinsics, near: float, far: float) -> tuple[list, list]:
    """pybullet (OpenGL, column-major) view and projection matrices for a pinhole camera."""
    t_wc = pose.as_matrix()
    view = np.diag([1.0, -1.0, -1.0, 1.0]) @ np.linalg.inv(t_wc)   # our cam frame -> GL camera
    w, h = k.width, k.height
    # pixel centres: u = 0 is the centre of the first column (hence the +0.5)
    proj = np.array([
        [2 * k.fx / w, 0.0, 1.0 - 2 * (k.cx + 0.5) / w, 0.0],
        [0.0, 2 * k.fy / h, 2 * (k.cy + 0.5) / h - 1.0, 0.0],
        [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0.0, 0.0, -1.0, 0.0]])
    return view.T.flatten().tolist(), proj.T.flatten().tolist()


def linearise_depth(buf: np.ndarray, near: float, far: float) -> np.ndarray:
    """OpenGL depth buffer in [0, 1] -> distance along the optical axis (m)."""
    return far * near / (far - (far - near) * buf)


class SimDepthCamera(DepthCamera):
    class Options(DeviceOptions):
        position: tuple[float, float, float] = (0.42, 0.07, 1.35)  # m, world: above bin+brush+tray
        look_at: tuple[float, float, float] = (0.42, 0.07, 0.0)
        up: tuple[float, float, float] = (1.0, 0.0, 0.0)           # world +x at the image top
        binning: int = Field(2, ge=1, le=4)
        near: float = Field(0.3, gt=0)
        far: float = Field(3.0, gt=0)
        min_range: float = Field(0.5, ge=0)        # working range of the stereo matcher (m)
        max_range: float = Field(2.5, gt=0)
        baseline: float = Field(0.10, gt=0)        # m
        disparity_sigma_px: float = Field(0.08, ge=0)
        grazing_limit_deg: float = Field(30.0, ge=0, lt=90)   # surfaces seen flatter than this: NaN
        edge_jump: float = Field(0.012, ge=0)      # depth step (m) that counts as a discontinuity
        dropout: float = Field(0.002, ge=0, le=1)  # random missing-pixel rate
        grey_sigma: float = Field(2.0, ge=0)       # grey-level noise (8-bit)
        exposure_s: float = Field(0.04, ge=0)
        processing_s: float = Field(0.45, ge=0)
        processing_fixed_share: float = Field(0.3, ge=0, le=1)  # of processing_s, whatever the roi
        noise: bool = True
        shadows: bool = False                      # cast shadows: ~2x render time (TinyRenderer)

    def __init__(self, name: str, options: "SimDepthCamera.Options", resources: Any):
        super().__init__(name)
        from sim_drivers.world import world_from_resources

        self.options = options
        self.world = world_from_resources(resources)
        self._init(self.world, options)

    @classmethod
    def on_world(cls, world: Any, options: "SimDepthCamera.Options | None" = None,
                 name: str = "camera") -> "SimDepthCamera":
        """Build on an existing world (tests, bench, data generation) without cell resources."""
        self = cls.__new__(cls)
        DepthCamera.__init__(self, name)
        self.options = options or cls.Options()
        self.world = world
        self._init(world, self.options)
        return self

    def _init(self, world: Any, o: "SimDepthCamera.Options") -> None:
        self._k = ensenso_n35_intrinsics(o.binning)
        self._pose = look_at_pose(o.position, o.look_at, o.up)
        self._view, self._proj = gl_matrices(self._pose, self._k, o.near, o.far)
        rng_fn = getattr(world, "child_rng", None)
        self._rng = rng_fn(f"camera.{self.name}") if rng_fn else np.random.default_rng(0)
        self._pending: list[tuple[float, float, Job]] = []
        self._truth: dict[int, dict] = {}   # id(frame) -> ground truth (simulator only)
        self._hooked = False

    # --- interface ---
    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._k

    @property
    def pose(self) -> Pose:
        return self._pose

    def _now(self) -> float:
        return float(getattr(self.world, "time", 0.0))

    def capture(self, roi: PixelBox | None = None) -> Job:
        if getattr(self.world, "faults", {}).get(f"{self.name}.disconnected"):
            job = Job(f"{self.name} capture", device=self.name)
            job.fail(DeviceFault("camera does not answer (fault injected)", device=self.name))
            return job
        if not self._hooked:
            hook = getattr(self.world, "add_monitor", None) or self.world.add_controller
            hook(self._tick)
            self._hooked = True
        k, o = self._k, self.options
        if roi is not None:
            roi = roi.clipped(k.width, k.height)
            if roi is None:
                job = Job(f"{self.name} capture", device=self.name)
                job.fail(InvalidCommand("area of interest outside the image", device=self.name))
                return job
        share = 1.0 if roi is None else roi.width * roi.height / (k.width * k.height)
        processing = o.processing_s * (o.processing_fixed_share
                                       + (1.0 - o.processing_fixed_share) * share)
        t0 = self._now()
        job = Job(f"{self.name} capture", device=self.name)
        job._roi = roi
        self._pending.append((t0 + o.exposure_s, t0 + o.exposure_s + processing, job))
        self._tick(self.world, 0.0)   # zero exposure: render now
        return job

    def _tick(self, world: Any, dt: float) -> None:
        """World monitor: render at the end of exposure, deliver after processing."""
        if not self._pending:
            return
        now = self._now() + 1e-9
        keep = []
        for t_exp, t_done, job in self._pending:
            if job.done:   # cancelled
                continue
            if not hasattr(job, "_frame") and now >= t_exp:
                job._frame = self.render(stamp=t_exp, roi=job._roi)
            if hasattr(job, "_frame") and now >= t_done:
                job.succeed(job._frame)
                continue
            keep.append((t_exp, t_done, job))
        self._pending = keep

    # --- rendering and sensor model ---
    def render(self, stamp: float | None = None, roi: PixelBox | None = None) -> DepthFrame:
        """Render one frame now (no latency), only inside `roi` when given (a sub-window of the
        same camera: principal point shifted). Also stores its ground truth."""
        o, k = self.options, self._k
        if roi is not None:
            roi = roi.clipped(k.width, k.height)
        sub = k if roi is None else CameraIntrinsics(
            width=roi.width, height=roi.height, fx=k.fx, fy=k.fy, cx=k.cx - roi.u0, cy=k.cy - roi.v0)
        proj = self._proj if roi is None else gl_matrices(self._pose, sub, o.near, o.far)[1]
        w, h, rgb, depth_buf, seg = p.getCameraImage(
            sub.width, sub.height, viewMatrix=self._view, projectionMatrix=proj,
            renderer=p.ER_TINY_RENDERER, flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            lightDirection=[0.3, 0.2, 1.0], shadow=int(o.shadows), lightAmbientCoeff=0.45,
            lightDiffuseCoeff=0.6, lightSpecularCoeff=0.05, physicsClientId=self.world.client)
        rgb = np.asarray(rgb, np.uint8).reshape(h, w, 4)[:, :, :3].astype(np.float32)
        z = linearise_depth(np.asarray(depth_buf, np.float32).reshape(h, w), o.near, o.far)
        seg = np.asarray(seg, np.int64).reshape(h, w)
        body = np.where(seg >= 0, seg & ((1 << 24) - 1), -1)
        background = seg < 0
        z = np.where(background, np.nan, z).astype(np.float32)
        grey = 0.299 * rgb[:, :, 0] + 0.587 * rgb[:, :, 1] + 0.114 * rgb[:, :, 2]
        if o.noise:
            z, grey = self._sensor_model(z, grey, sub)
        image = np.clip(np.round(grey), 0, 255).astype(np.uint8)
        z = z.astype(np.float32)
        if roi is not None:   # the full frame, data only in the area of interest
            image_full = np.zeros((k.height, k.width), np.uint8)
            z_full = np.full((k.height, k.width), np.nan, np.float32)
            body_full = np.full((k.height, k.width), -1, body.dtype)
            rows, cols = roi.slices()
            image_full[rows, cols], z_full[rows, cols], body_full[rows, cols] = image, z, body
            image, z, body = image_full, z_full, body_full
        frame = DepthFrame(image=image, depth=z, intrinsics=k, camera_pose=self._pose,
                           stamp=self._now() if stamp is None else stamp, roi=roi)
        scene = getattr(self.world, "scene", None)
        ids = {}
        if scene is not None and hasattr(scene, "parts"):
            ids = {pt.body: pid for pid, pt in scene.parts.items()}
        self._truth[id(frame)] = {"body_mask": body, "part_ids": ids, "frame": frame}
        if len(self._truth) > 16:       # bounded: keep the last few frames only
            self._truth.pop(next(iter(self._truth)))
        return frame

    def _sensor_model(self, z: np.ndarray, grey: np.ndarray,
                      k: CameraIntrinsics | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Noise and missing pixels on a rendered (sub-)frame with intrinsics `k`."""
        o, rng = self.options, self._rng
        k = k or self._k
        h, w = z.shape
        # surface normals from the clean depth: deproject and take neighbour differences.
        # Component by component on the HxW planes (the pixel offsets u - cx, v - cy are fixed
        # and kept): the same float32 operations as the stacked HxWx3 form with np.cross and
        # np.linalg.norm (whose 3-term sums run in the same order), about a third less work;
        # tests/test_sim_speed.py checks the frames bit for bit.
        ur, vr = self._pixel_offsets(h, w, k)
        x = ur * z / k.fx
        y = vr * z / k.fy
        d = []
        for c in (x, y, z):
            du = np.zeros_like(c)
            dv = np.zeros_like(c)
            du[:, 1:-1] = c[:, 2:] - c[:, :-2]
            dv[1:-1, :] = c[2:, :] - c[:-2, :]
            d.append((du, dv))
        (dux, dvx), (duy, dvy), (duz, dvz) = d
        n0 = duy * dvz - duz * dvy
        n1 = duz * dvx - dux * dvz
        n2 = dux * dvy - duy * dvx
        nn = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
        den = np.maximum(np.sqrt(x * x + y * y + z * z), 1e-9)
        cos_inc = np.abs(n0 * (x / den) + n1 * (y / den) + n2 * (z / den)) / np.maximum(nn, 1e-12)
        grazing = cos_inc < math.sin(math.radians(o.grazing_limit_deg))
        # depth discontinuities: the far side of a step loses a strip ~ shadow of the baseline
        zp = np.nan_to_num(z, nan=o.far)
        jump = np.zeros_like(z, bool)
        dz_u = np.abs(np.diff(zp, axis=1)) > o.edge_jump
        dz_v = np.abs(np.diff(zp, axis=0)) > o.edge_jump
        jump[:, 1:] |= dz_u
        jump[:, :-1] |= dz_u
        jump[1:, :] |= dz_v
        jump[:-1, :] |= dz_v
        missing = (grazing & (nn > 0)) | jump | (rng.random(z.shape) < o.dropout)
        missing |= (z < o.min_range) | (z > o.max_range)
        sigma = z ** 2 * o.disparity_sigma_px / (k.fx * o.baseline)
        zn = z + rng.normal(size=z.shape).astype(np.float32) * np.nan_to_num(sigma)
        zn = np.where(missing | ~np.isfinite(z), np.nan, zn)
        g = grey + rng.normal(scale=o.grey_sigma, size=grey.shape) if o.grey_sigma > 0 else grey
        return zn.astype(np.float32), g

    def _pixel_offsets(self, h: int, w: int, k: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
        """(u - cx, v - cy) per pixel, float32, as `np.mgrid` gives them (kept per frame size)."""
        key = (h, w, k.cx, k.cy)
        cached = getattr(self, "_offsets", None)
        if cached is None or cached[0] != key:
            v, u = np.mgrid[0:h, 0:w].astype(np.float32)
            cached = self._offsets = (key, u - k.cx, v - k.cy)
        return cached[1], cached[2]

    # --- simulator-only ground truth ---
    def ground_truth(self, frame: DepthFrame) -> dict:
        """Segmentation of a frame this camera produced: `body_mask` (HxW pybullet body id, -1 =
        background) and `part_ids` (body id -> scene part id). For tests and label generation;
        behaviours never call this (it does not exist on a real camera)."""
        entry = self._truth.get(id(frame))
        if entry is None or entry["frame"] is not frame:
            raise KeyError("no ground truth kept for this frame (only the last 16)")
        return entry

    def close(self) -> None:
        if self._hooked:
            remove = getattr(self.world, "remove_controller", None)
            if remove:
                remove(self._tick)
            self._hooked = False
        self._pending.clear()
        self.connected = False

"""`sim.tactile`: a GelSight Mini-like sensor in the gripper's left finger (world.arm.tool = gripper).

Capture: a tiny pybullet camera sits `camera_distance` behind the gel, looking through the pad
along the sensor's z_s; its near plane is just behind the gel surface and its far plane
`depth_range_mm` in front of it, so the finger itself and everything farther than the grasped face
are clipped (the near plane is the gel's maximum penetration behind it). The linearised depth
buffer is the object's surface as seen from inside the finger (`depth_from_finger_mm`);
`tactile.gelsight_sim.press` turns it into the gel's height map with a penetration that is the
larger of the sink the depth buffer shows and the gel's sink under the squeeze (`gel_sink_mm`, a
Winkler gel of `stiffness_n_per_mm` over the whole view: the gripper's grip force on a part it
holds, else pybullet's contact force on the finger), and `render` into the RGB image. The frame arrives as a Job after the Mini's frame period plus the USB
latency, on the sim clock. Faults (world.faults): `tactile_disconnected` (capture fails with
Disconnected), `tactile_timeout` (no frame: DeviceTimeout after `timeout_s`).

Sensor frame (docs/sortpack.md): on the left finger (+y_tool side), z_s = -y_tool (towards the
part), y_s = +z_tool (towards the fingertips), x_s = +x_tool, centred on the pad at the TCP height.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import pybullet as p

from drivers.errors import DeviceFault, DeviceTimeout, Disconnected
from drivers.interfaces import DeviceOptions, TactileSensor
from drivers.job import FailedJob, Job
from drivers.types import TactileFrame
from tactile import gelsight_sim as gs

from ..world import SimWorld, world_from_resources
from ..world_config import GripperTool


class _CaptureJob(Job):
    def __init__(self, sensor: "SimTactileSensor", ready_at: float, frame: TactileFrame | None):
        super().__init__(f"{sensor.name} capture", device=sensor.name)
        self.sensor, self.ready_at, self.frame = sensor, ready_at, frame

    def update(self) -> None:
        w = self.sensor.world
        if self.frame is None:
            if w.time >= self.ready_at + self.sensor.options.timeout_s:
                self.fail(DeviceTimeout("no frame from the tactile sensor", device=self.sensor.name))
            return
        if w.time >= self.ready_at:
            self.succeed(self.frame)


class SimTactileSensor(TactileSensor):
    class Options(DeviceOptions):
        finger: str = "left"                 # finger link carrying the gel
        camera_distance: float = 0.5         # m behind the gel (near-orthographic view)
        depth_range_mm: float = 3.0          # what the camera sees in front of the gel
        stiffness_n_per_mm: float = 150.0    # pad: 60 N of grip -> 0.4 mm penetration
        latency_s: float = 0.015             # USB transfer + crop/resize after the exposure
        timeout_s: float = 0.5
        noise_std: float = 3.0               # grey levels

    def __init__(self, name: str, options: "SimTactileSensor.Options", resources: Any):
        super().__init__(name)
        self.options = options
        self.world: SimWorld = world_from_resources(resources)
        if not isinstance(self.world.tool_config, GripperTool):
            raise DeviceFault("sim.tactile needs a gripper tool (world.arm.tool.type = gripper)",
                              device=name)
        key = f"finger_{options.finger}"
        if key not in self.world.link_ids:
            raise DeviceFault(f"no finger link {key!r} on the arm", device=name)
        self.link = self.world.link_ids[key]
        self.sign = 1.0 if options.finger == "left" else -1.0
        self.rng = self.world.child_rng(f"tactile:{name}")
        self.gel = gs.GelParams(noise_std=options.noise_std)
        self.mm_per_pixel = gs.MM_PER_PIXEL
        self.reference = gs.reference_image(gel=self.gel)
        geo = self.world.tool_geometry
        self.pad_z = 0.75 * geo.finger_length    # sensor centre: TCP height on the finger
        self._busy_until = 0.0

    # --- geometry -----------------------------------------------------------------------------
    def sensor_matrix(self) -> np.ndarray:
        """World <- sensor (4x4) now: origin on the gel surface, axes as in the module doc."""
        f = self.world.link_pose(self.link)
        r = f[:3, :3]
        x_s = r[:, 0]
        y_s = r[:, 2]
        z_s = -self.sign * r[:, 1]
        m = np.eye(4)
        m[:3, 0], m[:3, 1], m[:3, 2] = x_s, y_s, z_s
        m[:3, 3] = f[:3, 3] + r[:, 2] * self.pad_z
        return m

    def contact_force(self) -> float:
        w = self.world
        return float(sum(c[9] for c in p.getContactPoints(bodyA=w.arm_body, linkIndexA=self.link,
                                                          physicsClientId=w.client)
                         if c[2] != w.arm_body))

    def gel_sink_mm(self, depth_mm: np.ndarray, force_n: float) -> float:
        """The gel's sink (mm) under `force_n` on the object seen in `depth_mm`, the gel as a
        Winkler foundation: pressure = k x local indentation, with k such that a flat face over the
        whole view sinks force / `stiffness_n_per_mm` (60 N -> 0.4 mm). A flat face covering part
        of the view sinks a little more, a cylinder's line contact much more (a 30.2 mm cylinder
        at 60 N: ~1 mm, at the gel's maximum), so the contact strip is as wide as the pattern
        (at 0.45 mm it was ~5 mm, narrower than the 5 mm pattern, and no imprint was seen)."""
        finite = np.isfinite(depth_mm)
        if force_n <= 0.0 or not finite.any():
            return 0.0
        rel = depth_mm[finite] - float(depth_mm[finite].min())
        a_px = self.mm_per_pixel ** 2
        k = self.options.stiffness_n_per_mm / (depth_mm.size * a_px)        # N/mm^3
        need = force_n / k                                                  # mm^3 displaced
        lo, hi = 0.0, self.gel.max_penetration_mm
        if np.clip(hi - rel, 0.0, None).sum() * a_px <= need:
            return hi
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if np.clip(mid - rel, 0.0, None).sum() * a_px < need:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def depth_from_finger_mm(self) -> np.ndarray:
        """Depth (mm) of whatever is within `depth_range_mm` in front of the gel, NaN elsewhere."""
        w, o = self.world, self.options
        m = self.sensor_matrix()
        eye = m[:3, 3] - m[:3, 2] * o.camera_distance
        target = m[:3, 3]
        up = -m[:3, 1]                                     # image rows go along +y_s
        view = p.computeViewMatrix(eye.tolist(), target.tolist(), up.tolist())
        h, wd = gs.HEIGHT_PX, gs.WIDTH_PX
        half_h = h * self.mm_per_pixel / 2 * 1e-3
        fov = math.degrees(2 * math.atan(half_h / o.camera_distance))
        # the near plane as far behind the gel as its maximum penetration: a held part pressed
        # deeper than 0.5 mm was clipped away (only its pattern's recess was seen, and read as a
        # raised contact); the finger's own faces are not seen (back faces from this camera)
        near = o.camera_distance - self.gel.max_penetration_mm * 1e-3
        far = o.camera_distance + o.depth_range_mm * 1e-3
        proj = p.computeProjectionMatrixFOV(fov, wd / h, near, far)
        _, _, _, depth, _ = p.getCameraImage(wd, h, view, proj, renderer=p.ER_TINY_RENDERER,
                                             flags=p.ER_NO_SEGMENTATION_MASK,
                                             physicsClientId=w.client)
        d = np.asarray(depth, dtype=np.float64).reshape(h, wd)
        z = far * near / (far - (far - near) * d)          # linear distance from the camera (m)
        out = (z - o.camera_distance) * 1e3
        out[d >= 1.0 - 1e-7] = np.nan                      # nothing in range
        # camera x is to the right of the image = x_s; rows top to bottom = +y_s: no flip needed
        return out

    # --- device -------------------------------------------------------------------------------
    def capture(self) -> Job:
        w = self.world
        if w.faults.get("tactile_disconnected"):
            return FailedJob(f"{self.name} capture",
                             Disconnected("tactile sensor not on USB", device=self.name),
                             device=self.name)
        # the next frame of the 25 fps stream, then the transfer
        period = 1.0 / gs.FPS
        next_frame = (math.floor(w.time / period) + 1) * period
        ready = next_frame + self.options.latency_s
        if w.faults.get("tactile_timeout"):
            return _CaptureJob(self, ready, None)
        depth = self.depth_from_finger_mm()
        # how far the object sinks into the gel: the larger of what the depth buffer shows in
        # front of the gel plane (negative depth: the pads' sink into a held part, ~0.45 mm) and
        # the gel's own sink under the squeeze (`gel_sink_mm`: a curved face sinks deeper than a
        # flat one under the same force). The squeeze is the gripper's grip force on a part it
        # holds (pybullet's contact force on the finger reads 1-7 N under a 60 N grip), else
        # that contact force
        finite = np.isfinite(depth)
        seen = float(-np.min(depth[finite])) if finite.any() else 0.0
        squeeze = getattr(w, "gripper_squeeze_n", None)
        force = float(squeeze) if squeeze is not None else self.contact_force()
        pen = min(max(self.gel_sink_mm(depth, force), seen, 0.0), self.gel.max_penetration_mm)
        hmap = gs.press(depth, self.mm_per_pixel, pen, self.gel)
        img = gs.render(hmap, self.mm_per_pixel, self.rng, self.gel)
        frame = TactileFrame(image=img, height_map=hmap, mm_per_pixel=self.mm_per_pixel,
                             stamp=ready)
        return _CaptureJob(self, ready, frame)

    def reference_frame(self) -> np.ndarray:
        """The no-contact image (what the real pipeline records at start-up)."""
        return self.reference

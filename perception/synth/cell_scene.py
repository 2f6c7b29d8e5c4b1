"""Cell-like training scenes: the decaking cell's own stations, camera and rendering.

The domain-randomised bin scenes (scene.py) look unlike what Localize sees in the simulated cell
(docs/perception.md, "In the cell"): there the camera is the cell's Ensenso-like `SimDepthCamera`
(640 x 512, fx 754.7 px, 1.35 m above the table, its fixed lighting and sensor model), the parts
are the insole mesh rendered flat white when caked and darker once brushed, the origin bin is the
cell's blue bin, and after the flip the part lies on the flipper's dark exit tray, larger than the
tray's region of interest. This module builds exactly those stations (sim_drivers.scene
.build_stations from cells/sim.yaml), drops insoles into the origin bin or onto the exit tray,
renders with `SimDepthCamera` (pose jittered inside a range) and cuts the image the way the
segmenter does at run time (perception/window.py): depth blanked outside the station's region
grown by `pad`, a window of the network's aspect at its pixel scale, stored at 320 x 256.

Held-out cell set: other seeds, camera heights outside the training range, the test pool's
powder realisations (plus the CAD mesh, which is what the cell renders).
"""
from __future__ import annotations

import math
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from perception.synth.scene import PartVariant, SceneImage
from perception.window import DEFAULT_PAD_M, region_pixels, window

REPO = Path(__file__).resolve().parents[2]
CELL_YAML = REPO / "cells" / "sim.yaml"
STORE_W, STORE_H = 320, 256          # stored like the other data sets; the network sees 240 x 192
STATIONS = ("origin_bin", "flipper_exit", "brush")   # the regions the decaking tree localizes in


@dataclass(frozen=True)
class CellCameraRange:
    """The cell camera's pose, jittered: height above the table, XY offset of the camera and of
    its look-at point, roll about the optical axis."""

    height: tuple[float, float] = (1.22, 1.42)
    xy_jitter: float = 0.06
    look_jitter: float = 0.04
    roll_deg: tuple[float, float] = (-10.0, 10.0)
    # share of scenes with the cell's own camera position and look-at (height still in `height`,
    # roll 0): at that pose the TinyRenderer z-fights the bin floor with the table top (the
    # streaks in docs/figures/perception_cell_frames.png), which the jittered poses mostly miss
    nominal_share: float = 0.0


TRAIN_CELL_CAMERA = CellCameraRange(nominal_share=0.35)
TEST_CELL_CAMERA = CellCameraRange(height=(1.44, 1.52), xy_jitter=0.03, look_jitter=0.02)


def _station_box(entry: dict) -> tuple[np.ndarray, np.ndarray]:
    """Same box as behaviors.common.station_region: position = floor centre, size = extent."""
    pos = np.asarray(entry["position"], float)
    size = np.asarray(entry.get("size", (0.1, 0.1, 0.1)), float)
    if len(size) == 2:
        size = np.array([size[0], size[1], 0.05])
    return pos - [size[0] / 2, size[1] / 2, 0.0], pos + [size[0] / 2, size[1] / 2, size[2]]


class CellSceneRenderer:
    """A pybullet DIRECT session holding the cell's stations; parts are added and removed per scene."""

    def __init__(self, cell_yaml: Path = CELL_YAML) -> None:
        import pybullet as p
        import yaml

        from sim_drivers.scene import SceneConfig as CellSceneConfig, build_stations

        self.p = p
        self.cid = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=self.cid)
        p.setPhysicsEngineParameter(numSolverIterations=10, fixedTimeStep=1 / 120, physicsClientId=self.cid)
        cfg = yaml.safe_load(Path(cell_yaml).read_text())
        scfg = CellSceneConfig.model_validate(dict(cfg["world"]["scene"], parts={}))
        self.stations = build_stations(self.cid, scfg)
        self.regions = {n: _station_box(cfg["stations"][n]) for n in STATIONS}
        cam = cfg["devices"]["camera"].get("options", {})
        self.cam_position = np.asarray(cam.get("position", (0.42, 0.07, 1.35)), float)
        self.cam_look_at = np.asarray(cam.get("look_at", (0.42, 0.07, 0.0)), float)
        self.cam_up = np.asarray(cam.get("up", (1.0, 0.0, 0.0)), float)
        self.cache: dict = {}
        self._created: list[int] = []

    def close(self) -> None:
        self.p.disconnect(physicsClientId=self.cid)

    def __enter__(self) -> "CellSceneRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def clear(self) -> None:
        for b in self._created:
            self.p.removeBody(b, physicsClientId=self.cid)
        self._created = []

    def _add(self, v: PartVariant, pos, quat, grey: float) -> int:
        p, cid = self.p, self.cid
        if v.visual_path not in self.cache:
            vis = p.createVisualShape(p.GEOM_MESH, fileName=v.visual_path, physicsClientId=cid)
            col = p.createCollisionShape(p.GEOM_MESH, fileName=v.visual_path, physicsClientId=cid)
            self.cache[v.visual_path] = (vis, col)
        vis, col = self.cache[v.visual_path]
        b = p.createMultiBody(v.mass_kg, col, vis, basePosition=list(pos), baseOrientation=list(quat),
                              physicsClientId=cid)
        # the cell colours: caked PA12 powder white (0.93, 0.93, 0.9), printed PA12 dark grey (0.3),
        # in between while brushing (sim_drivers/scene.py shades by the powder left)
        p.changeVisualShape(b, -1, rgbaColor=[grey, grey, grey * 0.97, 1.0], physicsClientId=cid)
        p.changeDynamics(b, -1, lateralFriction=0.5, restitution=0.0, physicsClientId=cid)
        self._created.append(b)
        return b

    def _settle(self, bodies: list[int], steps: int = 240) -> None:
        p, cid = self.p, self.cid
        for step in range(steps):
            p.stepSimulation(physicsClientId=cid)
            if step % 12 == 11:
                if all(np.linalg.norm(p.getBaseVelocity(b, physicsClientId=cid)[0]) < 0.005 and
                       np.linalg.norm(p.getBaseVelocity(b, physicsClientId=cid)[1]) < 0.1 for b in bodies):
                    break

    def _spawn_bin(self, rng, pool: list[PartVariant]) -> list[tuple[int, PartVariant]]:
        p = self.p
        reg = self.stations["origin_bin"].regions["area"]
        lo, hi = np.asarray(reg.lo), np.asarray(reg.hi)
        u = rng.random()
        n = 0 if u < 0.06 else int(rng.integers(1, 11))
        out = []
        for k in range(n):
            v = _choose(rng, pool)
            yaw = float(rng.uniform(-math.pi, math.pi)) if rng.random() < 0.4 else \
                float(rng.uniform(-0.35, 0.35) + (0 if (hi - lo)[0] >= (hi - lo)[1] else math.pi / 2)
                      + (math.pi if rng.random() < 0.5 else 0.0))
            span = np.maximum((hi - lo)[:2] / 2 - 0.06, 0.0)
            c = (lo[:2] + hi[:2]) / 2 + rng.uniform(-1, 1, 2) * span
            roll = (math.pi if rng.random() < 0.3 else 0.0) + float(rng.uniform(-0.25, 0.25))
            q = p.getQuaternionFromEuler([roll, float(rng.uniform(-0.25, 0.25)), yaw])
            grey = _part_grey(rng, caked=0.7)
            out.append((self._add(v, (c[0], c[1], lo[2] + 0.06 + 0.025 * k), q, grey), v))
        return out

    def _spawn_tray(self, rng, pool: list[PartVariant]) -> list[tuple[int, PartVariant]]:
        """An insole on the flipper's exit tray, as the flip leaves it: along the tray, either
        side up, somewhere between the end stop and the chute."""
        p = self.p
        if rng.random() < 0.08:
            return []
        st = self.stations["flipper"]
        reg = st.regions["area"]
        lo, hi = np.asarray(reg.lo), np.asarray(reg.hi)
        exit_lo, exit_hi = self.regions["flipper_exit"]
        v = _choose(rng, pool)
        axis = float(st.params.get("chute_direction_rad", math.pi))
        yaw = axis + (math.pi if rng.random() < 0.5 else 0.0) + float(rng.uniform(-0.25, 0.25))
        # centre: over the exit region's X range +- 5 cm (inside the tray), across: +- 2 cm
        x = float(rng.uniform(max(lo[0] + 0.06, exit_lo[0] - 0.05), min(hi[0] - 0.06, exit_hi[0] + 0.05)))
        y = float((lo[1] + hi[1]) / 2 + rng.uniform(-0.02, 0.02))
        roll = (math.pi if rng.random() < 0.5 else 0.0) + float(rng.uniform(-0.1, 0.1))
        q = p.getQuaternionFromEuler([roll, float(rng.uniform(-0.1, 0.1)), yaw])
        grey = _part_grey(rng, caked=0.35)
        return [(self._add(v, (x, y, lo[2] + 0.05), q, grey), v)]

    def _spawn_brush(self, rng, pool: list[PartVariant]) -> list[tuple[int, PartVariant]]:
        """A part lost on the brush (the tree looks for it there): one insole on the bristles."""
        p = self.p
        if rng.random() < 0.1:
            return []
        reg = self.stations["brush"].regions["area"]
        lo, hi = np.asarray(reg.lo), np.asarray(reg.hi)
        v = _choose(rng, pool)
        c = (lo[:2] + hi[:2]) / 2 + rng.uniform(-1, 1, 2) * np.maximum((hi - lo)[:2] / 2 - 0.05, 0.0)
        roll = (math.pi if rng.random() < 0.5 else 0.0) + float(rng.uniform(-0.15, 0.15))
        q = p.getQuaternionFromEuler([roll, float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-math.pi, math.pi))])
        return [(self._add(v, (c[0], c[1], lo[2] + 0.04), q, _part_grey(rng, caked=0.2)), v)]

    def render(self, seed: int, pool: list[PartVariant], station: str,
               camera: CellCameraRange = TRAIN_CELL_CAMERA, pad: float = DEFAULT_PAD_M,
               px_per_m: float | None = None) -> SceneImage:
        """One scene at `station` ("origin_bin", "flipper_exit" or "brush"), cut to the segmenter's window
        (stored at 320 x 256) at the network's pixel scale `px_per_m` (default: the committed
        model's, ModelConfig with crop-zoom 1.5)."""
        import cv2

        from drivers.types import DepthFrame  # noqa: F401  (the frame type the camera returns)
        from sim_drivers.devices.camera import SimDepthCamera

        if station not in STATIONS:
            raise ValueError(f"station {station!r}: expected one of {STATIONS}")
        if px_per_m is None:
            from perception.models.maskrcnn import TRAIN_PX_PER_M

            px_per_m = TRAIN_PX_PER_M * math.sqrt(1.5)
        rng = np.random.default_rng(seed)
        try:
            spawn = {"origin_bin": self._spawn_bin, "flipper_exit": self._spawn_tray, "brush": self._spawn_brush}
            placed = spawn[station](rng, pool)
            if placed:
                self._settle([b for b, _ in placed])
            # camera: the cell's pose, jittered inside the range
            nominal = rng.random() < camera.nominal_share
            h = float(rng.uniform(*camera.height))
            pos = self.cam_position.copy()
            look = self.cam_look_at.copy()
            r = 0.0
            if nominal:
                h = float(np.clip(pos[2] + rng.uniform(-0.02, 0.02), *camera.height))
            else:
                pos[:2] += rng.uniform(-camera.xy_jitter, camera.xy_jitter, 2)
                look[:2] += rng.uniform(-camera.look_jitter, camera.look_jitter, 2)
                r = math.radians(float(rng.uniform(*camera.roll_deg)))
            pos[2] = h
            up = np.array([self.cam_up[0] * math.cos(r) - self.cam_up[1] * math.sin(r),
                           self.cam_up[0] * math.sin(r) + self.cam_up[1] * math.cos(r), self.cam_up[2]])
            world = types.SimpleNamespace(client=self.cid, child_rng=lambda name: np.random.default_rng([seed, 7]))
            cam = SimDepthCamera.on_world(world, SimDepthCamera.Options(position=tuple(pos), look_at=tuple(look),
                                                                        up=tuple(up)))
            frame = cam.render()
            body = cam.ground_truth(frame)["body_mask"]
            lo, hi = self.regions[station]
            grown = region_pixels(frame.intrinsics, frame.camera_pose, lo, hi, grow=pad, shape=frame.depth.shape)
            depth = np.where(grown, frame.depth, np.nan).astype(np.float32)
            valid = np.isfinite(depth) & (depth > 0)
            scale = px_per_m / (frame.intrinsics.fx / float(np.median(depth[valid])))
            y0, y1, x0, x1 = window(valid, scale)
            sl = (slice(y0, y1), slice(x0, x1))
            g = cv2.resize(frame.image[sl], (STORE_W, STORE_H), interpolation=cv2.INTER_AREA)
            d = cv2.resize(np.nan_to_num(depth[sl], nan=0.0), (STORE_W, STORE_H), interpolation=cv2.INTER_NEAREST)
            d[d <= 0] = np.nan
            bm = cv2.resize(body[sl].astype(np.int32), (STORE_W, STORE_H), interpolation=cv2.INTER_NEAREST)
            inst = np.zeros((STORE_H, STORE_W), np.int32)
            labels, powdered, k = [], [], 0
            region = region_pixels(frame.intrinsics, frame.camera_pose, lo, hi, shape=frame.depth.shape)
            in_region = cv2.resize(region[sl].astype(np.uint8), (STORE_W, STORE_H),
                                   interpolation=cv2.INTER_NEAREST).astype(bool)
            for b, v in placed:
                m = bm == b
                if m.sum() < 30:
                    continue
                k += 1
                inst[m] = k
                labels.append(v.label)
                powdered.append(v.powdered)
            meta = {"seed": int(seed), "style": "cell", "station": station, "pad_m": pad,
                    "camera": {"position": pos.tolist(), "look_at": look.tolist(), "height": h, "nominal": bool(nominal),
                               "roll_deg": math.degrees(r)},
                    "window": [int(y0), int(y1), int(x0), int(x1)], "scale": float(scale),
                    # the focal length of a camera that would have taken the stored image: the
                    # segmenter given it (evaluate.py does) sees the whole stored window, as in training
                    "fx": float(frame.intrinsics.fx * STORE_W / (x1 - x0)),
                    "n_dropped": len(placed), "bodies": [[int(b), v.label] for b, v in placed],
                    "region_px": int(in_region.sum())}
            return SceneImage(np.clip(g, 0, 255).astype(np.uint8), d, inst, labels, powdered, meta)
        finally:
            self.clear()


def _choose(rng, pool: list[PartVariant]) -> PartVariant:
    """The CAD mesh half of the time (the cell renders the CAD mesh), a powdered variant otherwise."""
    cad = [v for v in pool if not v.powdered]
    if cad and rng.random() < 0.5:
        return cad[int(rng.integers(len(cad)))]
    pw = [v for v in pool if v.powdered] or pool
    return pw[int(rng.integers(len(pw)))]


def _part_grey(rng, caked: float) -> float:
    """Caked (powder white) with probability `caked`, otherwise partly brushed (towards dark grey)."""
    if rng.random() < caked:
        return float(rng.uniform(0.86, 0.95))
    return float(rng.uniform(0.3, 0.93))

"""One synthetic bin scene (thesis 4.4.1): drop random parts into a bin, let them settle, render.

pybullet in DIRECT mode with its CPU TinyRenderer: grey image, metric depth and the per-object
segmentation buffer (modal masks, thesis 4.4.2 done in one render instead of one render per object).
Domain randomisation: bin colour / size / yaw, camera pose (inside a given range), number and type
of objects (CAD or powdered variants), start poses, light direction / ambient / diffuse, part grey
level, procedural backgrounds outside the bin, depth-sensor noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drivers.types import CameraIntrinsics
from perception.synth.background import procedural_background
from perception.synth.noise import depth_noise


@dataclass(frozen=True)
class PartVariant:
    """One mesh that may be dropped: a CAD model or one of its powdered models."""

    label: str                        # class name
    visual_path: str                  # STL/OBJ, metres, part frame
    collision_paths: tuple[str, ...]  # convex pieces (OBJ/STL)
    mass_kg: float
    powdered: bool = False


@dataclass(frozen=True)
class CameraRange:
    """Camera pose range: looking down at the bin centre from `height` with some tilt/offset."""

    height: tuple[float, float] = (0.80, 1.05)   # m above the bin floor
    tilt_deg: tuple[float, float] = (0.0, 10.0)  # off-vertical angle
    offset: float = 0.03                          # m, look-at point jitter
    roll_deg: tuple[float, float] = (-180.0, 180.0)


@dataclass(frozen=True)
class SceneConfig:
    intrinsics: CameraIntrinsics = CameraIntrinsics(320, 256, 500.0, 500.0, 160.0, 128.0)
    camera: CameraRange = CameraRange()
    n_objects: tuple[int, int] = (4, 10)          # inclusive range
    bin_size: tuple[tuple[float, float], tuple[float, float]] = ((0.36, 0.50), (0.28, 0.40))
    bin_wall_height: tuple[float, float] = (0.08, 0.14)
    settle_steps: int = 150                       # at 120 Hz: 1.25 s max
    near: float = 0.2
    far: float = 2.0
    depth_noise: bool = True
    backgrounds: bool = True
    extra: dict = field(default_factory=dict)


@dataclass
class SceneImage:
    grey: np.ndarray          # HxW uint8
    depth: np.ndarray         # HxW float32 m, NaN missing
    instance_map: np.ndarray  # HxW int32, 0 = none, i+1 = instance i
    labels: list[str]         # per instance
    powdered: list[bool]
    meta: dict


def _rng_uniform(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def _look_at(eye: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera axes: z forward (to target), and an 'up' vector rotated by roll about z."""
    z = target - eye
    z /= np.linalg.norm(z)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(ref, z); x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return z, -y  # forward, up (image y points down)


def _build_bin(p, cid: int, rng: np.random.Generator, cfg: SceneConfig) -> tuple[list[int], dict]:
    lx = _rng_uniform(rng, cfg.bin_size[0]); ly = _rng_uniform(rng, cfg.bin_size[1])
    h = _rng_uniform(rng, cfg.bin_wall_height)
    t = 0.01
    yaw = float(rng.uniform(-math.pi, math.pi))
    grey = float(rng.uniform(0.05, 0.95))
    tint = np.clip(grey + rng.normal(0, 0.05, 3), 0, 1)
    colour = [*tint, 1.0]
    q = p.getQuaternionFromEuler([0, 0, yaw], physicsClientId=cid)
    boxes = [((lx / 2, ly / 2, t / 2), (0, 0, -t / 2)),
             ((t / 2, ly / 2, h / 2), (lx / 2 + t / 2, 0, h / 2)),
             ((t / 2, ly / 2, h / 2), (-lx / 2 - t / 2, 0, h / 2)),
             ((lx / 2 + t, t / 2, h / 2), (0, ly / 2 + t / 2, h / 2)),
             ((lx / 2 + t, t / 2, h / 2), (0, -ly / 2 - t / 2, h / 2))]
    ids = []
    rot = np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)
    for half, pos in boxes:
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=colour, physicsClientId=cid)
        ids.append(p.createMultiBody(0, col, vis, basePosition=(rot @ np.array(pos)).tolist(),
                                     baseOrientation=q, physicsClientId=cid))
    return ids, {"size": [lx, ly, h], "yaw": yaw, "grey": grey}


def _load_part(p, cid: int, v: PartVariant, pos, quat, grey: float, cache: dict,
               cfg_single_hull: bool = True) -> int:
    key = v.visual_path
    if key not in cache:
        vis = p.createVisualShape(p.GEOM_MESH, fileName=v.visual_path, physicsClientId=cid)
        # One convex hull per part: compound decompositions (15-30 pieces) made creation and
        # stepping ~3x slower, and a pile of hulls looks the same to the camera.
        cols = [v.visual_path] if cfg_single_hull else (list(v.collision_paths) or [v.visual_path])
        if len(cols) == 1:
            col = p.createCollisionShape(p.GEOM_MESH, fileName=cols[0], physicsClientId=cid)
        else:
            col = p.createCollisionShapeArray([p.GEOM_MESH] * len(cols), fileNames=cols,
                                              physicsClientId=cid)
        cache[key] = (vis, col)
    vis, col = cache[key]
    body = p.createMultiBody(v.mass_kg, col, vis, basePosition=pos, baseOrientation=quat,
                             physicsClientId=cid)
    p.changeVisualShape(body, -1, rgbaColor=[grey, grey, grey, 1.0], physicsClientId=cid)
    p.changeDynamics(body, -1, lateralFriction=0.6, restitution=0.05, physicsClientId=cid)
    return body


class SceneRenderer:
    """A pybullet DIRECT session reused across scenes so mesh shapes are parsed only once."""

    def __init__(self) -> None:
        import pybullet as p

        self.p = p
        self.cid = p.connect(p.DIRECT)
        p.setGravity(0, 0, -9.81, physicsClientId=self.cid)
        p.setPhysicsEngineParameter(numSolverIterations=10, fixedTimeStep=1 / 120, physicsClientId=self.cid)
        floor_col = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=self.cid)
        self.floor = p.createMultiBody(0, floor_col, -1, basePosition=(0, 0, -0.01),
                                       physicsClientId=self.cid)
        self.cache: dict = {}

    def close(self) -> None:
        self.p.disconnect(physicsClientId=self.cid)

    def __enter__(self) -> "SceneRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render(self, seed: int, pool: list[PartVariant], cfg: SceneConfig = SceneConfig(),
               keep: bool = False) -> SceneImage:
        """Build, settle and render one scene; deterministic for a given seed, pool and config.
        keep=True leaves the bodies in the session (to render it with another camera); call
        `clear()` afterwards."""
        created: list[int] = []
        try:
            return _render(self.p, self.cid, self.floor, self.cache, created, seed, pool, cfg)
        finally:
            self._created = created
            if not keep:
                self.clear()

    def clear(self) -> None:
        for b in getattr(self, "_created", []):
            self.p.removeBody(b, physicsClientId=self.cid)
        self._created = []


def render_scene(seed: int, pool: list[PartVariant], cfg: SceneConfig = SceneConfig()) -> SceneImage:
    """One scene in a fresh pybullet session (convenience; use SceneRenderer for many)."""
    with SceneRenderer() as r:
        return r.render(seed, pool, cfg)


def _render(p, cid: int, floor: int, cache: dict, created: list[int], seed: int,
            pool: list[PartVariant], cfg: SceneConfig) -> SceneImage:
    if not pool:
        raise ValueError("render_scene: empty part pool")
    rng = np.random.default_rng(seed)
    if True:
        bin_ids, bin_meta = _build_bin(p, cid, rng, cfg)
        created.extend(bin_ids)
        lx, ly, h = bin_meta["size"]
        n = int(rng.integers(cfg.n_objects[0], cfg.n_objects[1] + 1))
        bodies, chosen = [], []
        c, s = math.cos(bin_meta["yaw"]), math.sin(bin_meta["yaw"])
        for i in range(n):
            v = pool[int(rng.integers(len(pool)))]
            bx, by = rng.uniform(-0.3, 0.3) * lx, rng.uniform(-0.3, 0.3) * ly
            pos = [c * bx - s * by, s * bx + c * by, h + 0.04 + 0.035 * i]
            quat = p.getQuaternionFromEuler(rng.uniform(-math.pi, math.pi, 3).tolist())
            grey = float(rng.uniform(0.72, 0.97))  # powder white, slight variation
            bodies.append(_load_part(p, cid, v, pos, quat, grey, cache))
            created.append(bodies[-1])
            chosen.append(v)
        # Settle: step until everything is slow (SD Mask R-CNN criterion) or the step limit.
        for step in range(cfg.settle_steps):
            p.stepSimulation(physicsClientId=cid)
            if step % 15 == 14:
                slow = True
                for b in bodies:
                    lin, ang = p.getBaseVelocity(b, physicsClientId=cid)
                    if np.linalg.norm(lin) > 0.005 or np.linalg.norm(ang) > 0.1:
                        slow = False
                        break
                if slow:
                    break
        # Camera.
        K = cfg.intrinsics
        height = _rng_uniform(rng, cfg.camera.height)
        tilt = math.radians(_rng_uniform(rng, cfg.camera.tilt_deg))
        az = rng.uniform(-math.pi, math.pi)
        target = np.array([*rng.uniform(-cfg.camera.offset, cfg.camera.offset, 2), 0.0])
        eye = target + height * np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az),
                                          math.cos(tilt)])
        roll = math.radians(_rng_uniform(rng, cfg.camera.roll_deg))
        fwd, up = _look_at(eye, target, roll)
        view = p.computeViewMatrix(eye.tolist(), (eye + fwd).tolist(), up.tolist())
        fovy = math.degrees(2 * math.atan(K.height / (2 * K.fy)))
        proj = p.computeProjectionMatrixFOV(fovy, K.width / K.height, cfg.near, cfg.far)
        light_dir = [float(rng.uniform(-1, 1)), float(rng.uniform(-1, 1)), float(rng.uniform(1.0, 2.0))]
        amb, dif, spec = float(rng.uniform(0.35, 0.7)), float(rng.uniform(0.3, 0.7)), float(rng.uniform(0.0, 0.3))
        _, _, rgba, zbuf, seg = p.getCameraImage(
            K.width, K.height, view, proj, lightDirection=light_dir, shadow=int(rng.integers(0, 2)),
            lightAmbientCoeff=amb, lightDiffuseCoeff=dif, lightSpecularCoeff=spec,
            renderer=p.ER_TINY_RENDERER, flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
            physicsClientId=cid)
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(K.height, K.width, 4)
        zbuf = np.asarray(zbuf, dtype=np.float64).reshape(K.height, K.width)
        seg = np.asarray(seg, dtype=np.int64).reshape(K.height, K.width)
        obj = np.where(seg >= 0, seg & ((1 << 24) - 1), -1)
        # Perspective z-buffer -> distance along the optical axis (m).
        depth = (cfg.far * cfg.near / (cfg.far - (cfg.far - cfg.near) * zbuf)).astype(np.float32)
        grey = (0.299 * rgba[..., 0] + 0.587 * rgba[..., 1] + 0.114 * rgba[..., 2]).astype(np.float32)
        bg = (obj == floor) | (obj < 0)
        if cfg.backgrounds:
            tex = procedural_background(rng, K.height, K.width)
            grey[bg] = tex[bg]
        # Sensor noise on the image (shot-like) and on depth (Ensenso-like, see noise.py).
        grey = np.clip(grey * rng.uniform(0.8, 1.15) + rng.normal(0, rng.uniform(1, 5), grey.shape), 0, 255)
        if cfg.depth_noise:
            depth = depth_noise(depth, rng)
        inst = np.zeros(obj.shape, np.int32)
        labels, powdered = [], []
        k = 0
        for b, v in zip(bodies, chosen):
            m = obj == b
            if m.sum() < 30:  # fully hidden or a sliver: not a trainable instance
                continue
            k += 1
            inst[m] = k
            labels.append(v.label)
            powdered.append(v.powdered)
        # The bin opening in pixels (the cell knows its bin station, so Localize may blank the
        # depth outside it; the classical segmenter expects that).
        right = np.cross(fwd, up); down = -up
        cy, sy = math.cos(bin_meta["yaw"]), math.sin(bin_meta["yaw"])
        poly = []
        for bx, by in ((lx / 2, ly / 2), (-lx / 2, ly / 2), (-lx / 2, -ly / 2), (lx / 2, -ly / 2)):
            pw = np.array([cy * bx - sy * by, sy * bx + cy * by, h]) - eye
            zc = float(pw @ fwd)
            poly.append([K.fx * float(pw @ right) / zc + K.cx, K.fy * float(pw @ down) / zc + K.cy])
        bin_meta = dict(bin_meta, opening_px=poly)
        meta = {"seed": int(seed), "bin": bin_meta,
                "bodies": [[int(b), v.label] for b, v in zip(bodies, chosen)], "camera": {"eye": eye.tolist(), "target": target.tolist(),
                "height": height, "tilt_deg": math.degrees(tilt)}, "n_dropped": n}
        return SceneImage(grey.astype(np.uint8), depth, inst, labels, powdered, meta)

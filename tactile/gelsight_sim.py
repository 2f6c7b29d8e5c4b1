"""Simulated GelSight Mini: gel indentation from an object's depth map, and the RGB image.

Pure numpy / OpenCV (no GL context). The two public functions keep stable signatures (another
module calibrates a photometric-stereo model on this renderer):

    press(depth_from_finger_mm, mm_per_pixel=..., penetration_mm=..., ...) -> height_map_mm
    render(height_map_mm, mm_per_pixel, rng, ...) -> rgb uint8 (H, W, 3)

Sensor model (values: docs/sortpack.md and /work/shared/reference/protocols.md section 5):
- Processed frame 320 x 240 px at 0.0634 mm/px (gs_sdk's scale for the Mini at 320x240), which
  gives a 20.3 x 15.2 mm view; 25 frames per second.
- Sensor frame: origin at the centre of the undeformed gel surface, x_s along image columns (to
  the right), y_s along rows (down), z_s out of the gel towards the object. Pixel (row r, col c)
  is at x = (c - (W-1)/2) * mm_per_pixel, y = (r - (H-1)/2) * mm_per_pixel.
- `depth_from_finger_mm[r, c]`: distance along z_s from the undeformed gel surface to the object's
  surface (NaN or inf where the ray misses the object). This is what a camera inside the finger,
  looking out through the gel, sees of the object before the gel deforms.
- Height map: gel indentation in mm (>= 0, pushed into the finger), as `TactileFrame.height_map`.

Physics, simplified as TACTO / Taxim do (sim_perception.md section 1): the object is advanced
until its closest point is `penetration_mm` into the gel (capped by the gel's maximum penetration);
raw indentation = clip(penetration - (depth - min depth), 0, ...). The elastomer spreads the load:
the indentation is smoothed by two Gaussians (a sharp and a wide one, Taxim-like pyramid) and the
contact core is re-imposed (where the rigid object touches, the gel is exactly at its surface).
Shading: Lambertian under three coloured lights (red, green, blue at azimuths 30, 150, 270 deg,
TACTO's layout) from the height-map normals, on a vignetted background; compression of the
elastomer between the lit acrylic and the coating brightens pressed areas (`contact_gain`), which
is what makes a flat contact visible; then a 7x7 blur and Gaussian noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

WIDTH_PX = 320
HEIGHT_PX = 240
MM_PER_PIXEL = 0.0634
FPS = 25.0
GEL_THICKNESS_MM = 2.0        # assumption: the Mini's gel is a few mm thick; we take 2 mm
MAX_PENETRATION_MM = 1.0      # beyond this the object would bottom out on the acrylic
DEFAULT_PENETRATION_MM = 0.4  # a firm grasp (Hand-E ~ 60 N on a 20 x 15 mm pad)


@dataclass(frozen=True)
class GelParams:
    """Elastomer and optics of the simulated gel (defaults for the GelSight Mini model)."""

    gel_thickness_mm: float = GEL_THICKNESS_MM
    max_penetration_mm: float = MAX_PENETRATION_MM
    sigma_sharp_mm: float = 0.10   # near-field spreading of the elastomer
    sigma_wide_mm: float = 0.35    # far-field spreading
    wide_weight: float = 0.2       # share of the wide kernel
    light_elevation_deg: float = 35.0
    light_azimuth_deg: tuple[float, float, float] = (30.0, 150.0, 270.0)
    shading_gain: float = 220.0    # grey levels per unit change of n . l
    contact_gain: float = 110.0    # grey levels per mm of indentation (gel compression brightening)
    blur_px: int = 7               # sensor blur kernel (TACTO: 7 x 7)
    noise_std: float = 3.0         # grey levels (TACTO uses 7 on its calibrated images)


DEFAULT_GEL = GelParams()


def sensor_grid(shape: tuple[int, int] = (HEIGHT_PX, WIDTH_PX),
                mm_per_pixel: float = MM_PER_PIXEL) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) mm of every pixel centre in the sensor frame, each of `shape`."""
    h, w = shape
    xs = (np.arange(w) - (w - 1) / 2) * mm_per_pixel
    ys = (np.arange(h) - (h - 1) / 2) * mm_per_pixel
    return np.meshgrid(xs, ys)


def press(depth_from_finger_mm: np.ndarray, mm_per_pixel: float = MM_PER_PIXEL,
          penetration_mm: float = DEFAULT_PENETRATION_MM, gel: GelParams = DEFAULT_GEL
          ) -> np.ndarray:
    """Height map (mm, >= 0) of the gel pressed by the object whose surface is at
    `depth_from_finger_mm` from the undeformed gel (NaN/inf: no object on that pixel).

    The object is advanced until its nearest point is `penetration_mm` into the gel (capped at
    `gel.max_penetration_mm`); returns zeros when nothing is in view.
    """
    depth = np.asarray(depth_from_finger_mm, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth_from_finger_mm must be 2-D, got shape {depth.shape}")
    if mm_per_pixel <= 0:
        raise ValueError(f"mm_per_pixel must be > 0, got {mm_per_pixel}")
    finite = np.isfinite(depth)
    if not finite.any() or penetration_mm <= 0:
        return np.zeros(depth.shape, dtype=np.float32)
    pen = min(float(penetration_mm), gel.max_penetration_mm)
    d0 = float(depth[finite].min())
    raw = np.where(finite, pen - (depth - d0), 0.0)
    raw = np.clip(raw, 0.0, gel.gel_thickness_mm)
    s1 = max(gel.sigma_sharp_mm / mm_per_pixel, 0.3)
    s2 = max(gel.sigma_wide_mm / mm_per_pixel, 0.3)
    soft = ((1 - gel.wide_weight) * cv2.GaussianBlur(raw, (0, 0), s1, borderType=cv2.BORDER_REPLICATE)
            + gel.wide_weight * cv2.GaussianBlur(raw, (0, 0), s2, borderType=cv2.BORDER_REPLICATE))
    # the rigid object fixes the gel where it touches; elsewhere the elastomer sags smoothly
    return np.maximum(raw, soft).astype(np.float32)


def _light_dirs(gel: GelParams) -> np.ndarray:
    el = math.radians(gel.light_elevation_deg)
    return np.array([[math.cos(el) * math.cos(math.radians(a)),
                      math.cos(el) * math.sin(math.radians(a)), math.sin(el)]
                     for a in gel.light_azimuth_deg])


def background(shape: tuple[int, int] = (HEIGHT_PX, WIDTH_PX)) -> np.ndarray:
    """No-contact image (float, 0..255) of the simulated Mini: a greenish-grey field lit more
    strongly from each light's side (vignetting), deterministic."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    u = (xx - (w - 1) / 2) / (w / 2)
    v = (yy - (h - 1) / 2) / (h / 2)
    base = np.array([118.0, 128.0, 122.0])
    img = np.empty((h, w, 3))
    for k, az in enumerate((30.0, 150.0, 270.0)):
        a = math.radians(az)
        ramp = 0.5 * (u * math.cos(a) + v * math.sin(a))
        img[..., k] = base[k] * (1.0 + 0.18 * ramp - 0.12 * (u * u + v * v))
    return img


def render(height_map_mm: np.ndarray, mm_per_pixel: float = MM_PER_PIXEL,
           rng: np.random.Generator | None = None, gel: GelParams = DEFAULT_GEL) -> np.ndarray:
    """RGB image (uint8, H x W x 3) of the gel with indentation `height_map_mm` (mm, >= 0).

    `rng` draws the sensor noise; pass None for a noise-free image (calibration references).
    """
    h = np.asarray(height_map_mm, dtype=np.float64)
    if h.ndim != 2:
        raise ValueError(f"height_map_mm must be 2-D, got shape {h.shape}")
    gy, gx = np.gradient(h, mm_per_pixel)
    # the gel surface is displaced by -h along z_s; its outward normal seen from the camera
    normal = np.stack([gx, gy, np.ones_like(h)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    lights = _light_dirs(gel)
    flat = lights[:, 2]                        # n . l of the undeformed gel
    shade = normal @ lights.T - flat           # change of Lambertian term per channel
    img = background(h.shape) + gel.shading_gain * shade + gel.contact_gain * h[..., None]
    k = gel.blur_px | 1
    img = cv2.GaussianBlur(img, (k, k), 0)
    if rng is not None and gel.noise_std > 0:
        img = img + rng.normal(0.0, gel.noise_std, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def reference_image(shape: tuple[int, int] = (HEIGHT_PX, WIDTH_PX),
                    gel: GelParams = DEFAULT_GEL) -> np.ndarray:
    """Noise-free no-contact frame, the background every capture is compared with (the real
    sensor's pipeline records one at start-up)."""
    return render(np.zeros(shape), MM_PER_PIXEL, None, gel)


def flat_face_depth(shape: tuple[int, int] = (HEIGHT_PX, WIDTH_PX),
                    mm_per_pixel: float = MM_PER_PIXEL, top_edge_y_mm: float | None = None,
                    recess: np.ndarray | None = None, recess_depth_mm: float = 1.0
                    ) -> np.ndarray:
    """Depth map of a flat part face touching the gel (for tests and benchmarks without pybullet):
    0 on the face, NaN above its top edge (y < top_edge_y_mm), `recess_depth_mm` where the boolean
    `recess` mask is set."""
    depth = np.zeros(shape, dtype=np.float64)
    if recess is not None:
        depth[np.asarray(recess, dtype=bool)] = recess_depth_mm
    if top_edge_y_mm is not None:
        _, y = sensor_grid(shape, mm_per_pixel)
        depth[y < top_edge_y_mm] = np.nan
    return depth


def pattern_face_depth(tri_xy_mm: np.ndarray, centre_mm: tuple[float, float], angle_rad: float,
                       top_edge_y_mm: float | None, size_mm: float = 5.0, depth_mm: float = 1.0,
                       shape: tuple[int, int] = (HEIGHT_PX, WIDTH_PX),
                       mm_per_pixel: float = MM_PER_PIXEL) -> np.ndarray:
    """Depth map of a flat face carrying a pattern cut (tests, benchmarks): the pattern's grid
    square centre at `centre_mm` (sensor x, y), rotated by `angle_rad` about it, the face's top
    edge at sensor y = `top_edge_y_mm` (NaN above it)."""
    from tactile.patterns import rasterise

    h, w = shape
    half = np.array([(w - 1) / 2, (h - 1) / 2]) * mm_per_pixel
    pts = np.asarray(tri_xy_mm, dtype=float) - size_mm / 2 + np.asarray(centre_mm) + half
    recess = rasterise(pts, mm_per_pixel, shape, angle_rad=angle_rad,
                       centre_mm=tuple(np.asarray(centre_mm) + half)) > 0
    return flat_face_depth(shape, mm_per_pixel, top_edge_y_mm, recess, depth_mm)


def simulate_capture(depth_from_finger_mm: np.ndarray, rng: np.random.Generator | None,
                     mm_per_pixel: float = MM_PER_PIXEL,
                     penetration_mm: float = DEFAULT_PENETRATION_MM, supersample: int = 1,
                     gel: GelParams = DEFAULT_GEL) -> tuple[np.ndarray, np.ndarray]:
    """press() then render(): (rgb uint8, height map mm) at the sensor's resolution. With
    `supersample` > 1 the depth map is at that many times the resolution and the height map is
    area-averaged down before rendering (anti-aliased edges, as a real optical system gives)."""
    hmap = press(depth_from_finger_mm, mm_per_pixel / supersample, penetration_mm, gel)
    if supersample > 1:
        hh, ww = hmap.shape[0] // supersample, hmap.shape[1] // supersample
        hmap = hmap[:hh * supersample, :ww * supersample].reshape(
            hh, supersample, ww, supersample).mean(axis=(1, 3)).astype(np.float32)
    return render(hmap, mm_per_pixel, rng, gel), hmap

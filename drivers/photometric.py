"""Height map from a GelSight image: learned photometric stereo + Poisson integration.

The method is the one both GelSight code bases use (shared/reference/protocols.md section 5):
a small per-pixel model maps colour (relative to a no-contact reference frame) and position to the
surface gradients (dh/dx, dh/dy); gradients outside the contact are zeroed; the gradient field is
integrated into a height map by solving the Poisson equation. Differences from them, and why:
- the model is a polynomial (degree 3 in the three colour differences, plus position terms),
  fitted by ridge least squares, not an MLP: it fits in milliseconds on a CPU, is deterministic,
  and a 28-coefficient model per gradient is enough for a three-light sensor;
- the Poisson solve uses a DST-I (zero height on the frame border, where the gel is free) instead
  of a DCT with Neumann boundary: contacts do not reach the border of the 20 x 15 mm view in our
  use, and Dirichlet fixes the integration constant without a separate offset step.

Calibration is from ball presses, as gs_sdk does with a 4-9 mm ball (about 50 presses). On the real
sensor those are recorded images with a known ball; here `calibrate_on_renderer` presses balls on
the simulated sensor (tactile.gelsight_sim.press/render), so one pipeline serves both, and
`evaluate` measures the reconstruction error on held-out presses.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from scipy.fft import dstn, idstn

_POWERS = [(i, j, k) for i in range(4) for j in range(4) for k in range(4) if 0 < i + j + k <= 3]


def _columns(diff: np.ndarray, x: np.ndarray, y: np.ndarray, scale: float):
    """The model's feature columns for colour differences `diff` (N x 3) at normalised pixel
    positions x, y in [-1, 1] (N each): 1, colour monomials up to degree 3, x, y, x*d, y*d."""
    d = [diff[:, c] / scale for c in range(3)]
    pw = [[np.ones_like(d[c]), d[c], d[c] * d[c], d[c] * d[c] * d[c]] for c in range(3)]
    yield np.ones_like(d[0])
    for i, j, k in _POWERS:
        yield pw[0][i] * pw[1][j] * pw[2][k]
    yield x
    yield y
    for c in range(3):
        yield x * d[c]
    for c in range(3):
        yield y * d[c]


def _positions(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    return (xx.ravel() / max(w - 1, 1) * 2 - 1), (yy.ravel() / max(h - 1, 1) * 2 - 1)


def _features(diff: np.ndarray, x: np.ndarray, y: np.ndarray, scale: float) -> np.ndarray:
    return np.stack(list(_columns(diff, x, y, scale)), axis=1)


N_FEATURES = 1 + len(_POWERS) + 2 + 6


def poisson_integrate(gx: np.ndarray, gy: np.ndarray, mm_per_pixel: float) -> np.ndarray:
    """Height (mm) whose gradient is (gx, gy) (dimensionless slopes along columns and rows) in the
    least-squares sense, with zero height on the border. DST-I diagonalises the 5-point Laplacian
    with Dirichlet boundary, so this is an exact discrete solve in O(N log N)."""
    gx = np.asarray(gx, dtype=np.float64) * mm_per_pixel  # slope -> mm per pixel step
    gy = np.asarray(gy, dtype=np.float64) * mm_per_pixel
    h, w = gx.shape
    # divergence with backward differences (the adjoint of the forward-difference gradient)
    f = np.zeros((h, w))
    f[:, 1:] += gx[:, 1:] - gx[:, :-1]
    f[1:, :] += gy[1:, :] - gy[:-1, :]
    inner = f[1:-1, 1:-1]
    m, n = inner.shape
    ky = 2.0 * np.cos(np.pi * np.arange(1, m + 1) / (m + 1)) - 2.0
    kx = 2.0 * np.cos(np.pi * np.arange(1, n + 1) / (n + 1)) - 2.0
    denom = ky[:, None] + kx[None, :]
    sol = idstn(dstn(inner, type=1) / denom, type=1)
    out = np.zeros((h, w))
    out[1:-1, 1:-1] = sol
    return out


@dataclass
class PhotometricModel:
    """Colour difference + position -> gradients; then height by Poisson integration."""

    coef: np.ndarray                      # F x 2 (gx, gy)
    reference: np.ndarray                 # H x W x 3 float, no-contact frame
    mm_per_pixel: float
    colour_scale: float = 50.0
    contact_threshold: float = 12.0       # sum |colour difference| above this: contact
    info: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.reference.shape[:2]

    def contact_mask(self, image: np.ndarray) -> np.ndarray:
        import cv2

        diff = np.abs(image.astype(np.float64) - self.reference).sum(axis=-1)
        mask = (diff > self.contact_threshold).astype(np.uint8)
        return cv2.dilate(mask, np.ones((5, 5), np.uint8)).astype(bool)

    def gradients(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        img = np.asarray(image)
        if img.shape != self.reference.shape:
            raise ValueError(f"image shape {img.shape} does not match the calibration "
                             f"{self.reference.shape}")
        diff = (img.astype(np.float32) - self.reference.astype(np.float32)).reshape(-1, 3)
        x, y = _positions(self.shape)
        # accumulate column by column: no N x F matrix, and no BLAS call (whose thread pool
        # thrashes on a loaded machine; a 28-term sum is a few ms either way)
        gx = np.zeros(diff.shape[0], np.float32)
        gy = np.zeros(diff.shape[0], np.float32)
        coef = self.coef.astype(np.float32)
        for k, col in enumerate(_columns(diff, x.astype(np.float32), y.astype(np.float32),
                                         self.colour_scale)):
            gx += coef[k, 0] * col
            gy += coef[k, 1] * col
        gx = gx.reshape(self.shape).astype(np.float64)
        gy = gy.reshape(self.shape).astype(np.float64)
        mask = self.contact_mask(img)
        gx[~mask] = 0.0
        gy[~mask] = 0.0
        return gx, gy

    def height_map(self, image: np.ndarray) -> np.ndarray:
        """Indentation (mm, >= 0) from an RGB image of the calibrated shape."""
        gx, gy = self.gradients(image)
        return np.clip(poisson_integrate(gx, gy, self.mm_per_pixel), 0.0, None).astype(np.float32)

    # --- persistence ---------------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, coef=self.coef, reference=self.reference.astype(np.float32),
                            mm_per_pixel=self.mm_per_pixel, colour_scale=self.colour_scale,
                            contact_threshold=self.contact_threshold)
        return path

    @staticmethod
    def load(path: str | Path) -> "PhotometricModel":
        try:
            z = np.load(path)
            return PhotometricModel(coef=z["coef"], reference=z["reference"].astype(np.float64),
                                    mm_per_pixel=float(z["mm_per_pixel"]),
                                    colour_scale=float(z["colour_scale"]),
                                    contact_threshold=float(z["contact_threshold"]))
        except (OSError, KeyError, ValueError) as e:
            raise ValueError(f"{path}: not a photometric model file ({e})") from e


# --- calibration --------------------------------------------------------------------------------
def ball_depth(shape: tuple[int, int], mm_per_pixel: float, centre_mm: tuple[float, float],
               radius_mm: float) -> np.ndarray:
    """Distance (mm) from the undeformed gel to a ball touching it at `centre_mm` (sensor frame,
    mm from the image centre), NaN where the ball is not above the pixel."""
    h, w = shape
    xs = (np.arange(w) - (w - 1) / 2) * mm_per_pixel
    ys = (np.arange(h) - (h - 1) / 2) * mm_per_pixel
    x, y = np.meshgrid(xs, ys)
    r2 = (x - centre_mm[0]) ** 2 + (y - centre_mm[1]) ** 2
    d = np.full(shape, np.nan)
    inside = r2 < radius_mm ** 2
    d[inside] = radius_mm - np.sqrt(radius_mm ** 2 - r2[inside])
    return d


@dataclass
class Press:
    image: np.ndarray       # H x W x 3 uint8
    height: np.ndarray      # ground truth indentation (mm)


def render_presses(n: int, seed: int = 0, radii_mm: Sequence[float] = (2.0, 2.5, 3.0, 4.0),
                   depth_range_mm: tuple[float, float] = (0.15, 0.8),
                   renderer: Callable | None = None, press_fn: Callable | None = None,
                   shape: tuple[int, int] | None = None, mm_per_pixel: float | None = None
                   ) -> list[Press]:
    """Ball presses on the simulated sensor (tactile.gelsight_sim by default)."""
    if renderer is None or press_fn is None or shape is None or mm_per_pixel is None:
        from tactile import gelsight_sim as gs

        renderer = renderer or gs.render
        press_fn = press_fn or gs.press
        shape = shape or (gs.HEIGHT_PX, gs.WIDTH_PX)
        mm_per_pixel = mm_per_pixel or gs.MM_PER_PIXEL
    rng = np.random.default_rng(seed)
    h, w = shape
    out = []
    for _ in range(n):
        r = float(rng.choice(radii_mm))
        margin = r + 1.0
        cx = rng.uniform(-w / 2 * mm_per_pixel + margin, w / 2 * mm_per_pixel - margin)
        cy = rng.uniform(-h / 2 * mm_per_pixel + margin, h / 2 * mm_per_pixel - margin)
        hmap = press_fn(ball_depth(shape, mm_per_pixel, (cx, cy), r), mm_per_pixel,
                        penetration_mm=float(rng.uniform(*depth_range_mm)))
        out.append(Press(renderer(hmap, mm_per_pixel, rng), np.asarray(hmap, np.float64)))
    return out


def fit(presses: Sequence[Press], reference: np.ndarray, mm_per_pixel: float,
        pixels_per_press: int = 6000, ridge: float = 1e-3, seed: int = 0,
        colour_scale: float = 50.0, contact_threshold: float = 12.0) -> PhotometricModel:
    """Fit the colour+position -> gradient polynomial on `presses` (images with known heights)."""
    import cv2

    rng = np.random.default_rng(seed)
    ref = np.asarray(reference, dtype=np.float64)
    shape = ref.shape[:2]
    xs, ys = [], []
    px, py = _positions(shape)
    for p in presses:
        # the image is blurred by the optics: fit against the equally blurred true gradient
        hb = cv2.GaussianBlur(p.height, (7, 7), 0)
        gy, gx = np.gradient(hb, mm_per_pixel)
        diff = (p.image.astype(np.float64) - ref).reshape(-1, 3)
        contact = (p.height > 1e-3).ravel()
        idx_c = np.flatnonzero(contact)
        idx_f = np.flatnonzero(~contact)
        k = min(len(idx_c), pixels_per_press * 3 // 4)
        pick = np.concatenate([rng.choice(idx_c, k, replace=False) if k else idx_c[:0],
                               rng.choice(idx_f, min(len(idx_f), pixels_per_press - k),
                                          replace=False)])
        xs.append(_features(diff[pick], px[pick], py[pick], colour_scale))
        ys.append(np.stack([gx.ravel()[pick], gy.ravel()[pick]], axis=1))
    a = np.concatenate(xs)
    b = np.concatenate(ys)
    lhs = a.T @ a + ridge * len(a) * np.eye(a.shape[1])
    coef = np.linalg.solve(lhs, a.T @ b)
    resid = a @ coef - b
    return PhotometricModel(coef=coef, reference=ref, mm_per_pixel=mm_per_pixel,
                            colour_scale=colour_scale, contact_threshold=contact_threshold,
                            info={"presses": len(presses), "pixels": len(a),
                                  "gradient_rmse": float(np.sqrt(np.mean(resid ** 2)))})


def calibrate_on_renderer(n_presses: int = 40, seed: int = 0) -> PhotometricModel:
    """Calibrate on ball presses rendered by tactile.gelsight_sim (the simulated Mini)."""
    from tactile import gelsight_sim as gs

    presses = render_presses(n_presses, seed=seed)
    return fit(presses, gs.reference_image().astype(np.float64), gs.MM_PER_PIXEL, seed=seed)


def evaluate(model: PhotometricModel, presses: Sequence[Press]) -> dict:
    """Height-map error on presses not used for fitting: RMSE over the contact (mm), error of
    the maximum depth (mm), and RMSE over the whole frame (mm)."""
    rmse_c, peak, rmse_all = [], [], []
    for p in presses:
        est = model.height_map(p.image)
        c = p.height > 1e-3
        rmse_c.append(math.sqrt(float(np.mean((est[c] - p.height[c]) ** 2))))
        peak.append(abs(float(est.max()) - float(p.height.max())))
        rmse_all.append(math.sqrt(float(np.mean((est - p.height) ** 2))))
    return {"contact_rmse_mm": float(np.mean(rmse_c)), "peak_depth_error_mm": float(np.mean(peak)),
            "frame_rmse_mm": float(np.mean(rmse_all)), "presses": len(presses)}


# --- labelling recorded presses (real sensor) ----------------------------------------------------
@dataclass
class BallFit:
    centre_px: tuple[float, float]   # (column, row)
    contact_radius_px: float
    depth_mm: float                  # how far the ball is pressed in


def fit_ball_press(image: np.ndarray, reference: np.ndarray, ball_radius_mm: float,
                   mm_per_pixel: float, threshold: float = 12.0,
                   relative_threshold: float = 0.4) -> BallFit | None:
    """Locate a ball press in a recorded image: the contact region (colour difference to the
    no-contact reference above max(`threshold`, `relative_threshold` x its peak), largest
    connected blob), its centroid and equivalent-circle radius a, and the press depth d from the
    ball geometry a^2 = 2 R d - d^2. None when no contact is visible. This labels real
    calibration presses (gs_sdk's calibration fits the circle by hand), so `fit` can learn from
    real images. The elastomer's spreading makes the visible blob larger than the true contact;
    0.4 of the peak gives depths within 5 % (std 1.4 %) on the simulated sensor, which is where it
    was tuned: check it against a stage-measured press depth on a real gel."""
    import cv2

    diff = np.abs(np.asarray(image, np.float64) - reference).sum(axis=-1)
    peak = float(diff.max())
    if peak <= threshold:
        return None
    mask = (diff > max(threshold, relative_threshold * peak)).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, cents = cv2.connectedComponentsWithStats(mask)
    if n <= 1:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = float(stats[k, cv2.CC_STAT_AREA])
    a_mm = math.sqrt(area / math.pi) * mm_per_pixel
    r = float(ball_radius_mm)
    a_mm = min(a_mm, r * 0.999)
    depth = r - math.sqrt(r * r - a_mm * a_mm)
    return BallFit((float(cents[k][0]), float(cents[k][1])), a_mm / mm_per_pixel, depth)


def ball_height(shape: tuple[int, int], mm_per_pixel: float, fit_: BallFit,
                ball_radius_mm: float) -> np.ndarray:
    """Indentation (mm) of a rigid ball pressed `fit_.depth_mm` deep at `fit_.centre_px`: the
    spherical cap (the gel's spreading outside the contact is ignored)."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((xx - fit_.centre_px[0]) ** 2 + (yy - fit_.centre_px[1]) ** 2) * mm_per_pixel ** 2
    r = float(ball_radius_mm)
    cap = fit_.depth_mm - (r - np.sqrt(np.clip(r * r - r2, 0.0, None)))
    return np.clip(cap, 0.0, None)


def presses_from_images(images: Sequence[np.ndarray], reference: np.ndarray,
                        ball_radius_mm: float, mm_per_pixel: float, threshold: float = 12.0,
                        relative_threshold: float = 0.4) -> list[Press]:
    """Label recorded ball presses (one ball size) for `fit`; images without contact are
    skipped."""
    ref = np.asarray(reference, np.float64)
    out = []
    for img in images:
        f = fit_ball_press(img, ref, ball_radius_mm, mm_per_pixel, threshold,
                           relative_threshold)
        if f is not None:
            out.append(Press(np.asarray(img), ball_height(ref.shape[:2], mm_per_pixel, f,
                                                          ball_radius_mm)))
    return out


def main(argv: list[str] | None = None) -> int:
    """Calibrate a model file for the gelsight.uvc adapter's `model_path`.

    From the simulated sensor:   python -m drivers.photometric --sim --out model.npz
    From recorded ball presses:  python -m drivers.photometric --images DIR --reference REF.png
                                     --ball-radius-mm 3.0 [--mm-per-pixel 0.0634] --out model.npz
    Images are 320x240 processed frames (PNG/JPG, RGB as the adapter delivers, saved with
    cv2.imwrite(path, cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))); REF is a no-contact frame.
    """
    import argparse

    import cv2

    ap = argparse.ArgumentParser(description="calibrate the GelSight photometric model")
    ap.add_argument("--sim", action="store_true", help="ball presses on the simulated sensor")
    ap.add_argument("--presses", type=int, default=40)
    ap.add_argument("--images", type=Path)
    ap.add_argument("--reference", type=Path)
    ap.add_argument("--ball-radius-mm", type=float, default=3.0)
    ap.add_argument("--mm-per-pixel", type=float, default=0.0634)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    if args.sim:
        model = calibrate_on_renderer(args.presses)
    else:
        if args.images is None or args.reference is None:
            ap.error("give --sim, or --images and --reference")

        def read(p: Path) -> np.ndarray:
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if img is None:
                raise SystemExit(f"{p}: not an image OpenCV can read")
            return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

        ref = read(args.reference).astype(np.float64)
        files = sorted(f for f in args.images.iterdir()
                       if f.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"))
        images = [read(f) for f in files]
        bad = [f.name for f, im in zip(files, images) if im.shape != ref.shape]
        if bad:
            raise SystemExit(f"{args.images}: {len(bad)} image(s) differ in size from the "
                             f"reference {ref.shape}: {bad[:5]}")
        presses = presses_from_images(images, ref, args.ball_radius_mm, args.mm_per_pixel)
        if len(presses) < 5:
            raise SystemExit(f"{args.images}: only {len(presses)} image(s) show a press; "
                             "need at least 5 (gs_sdk uses about 50)")
        model = fit(presses, ref, args.mm_per_pixel)
    path = model.save(args.out)
    print(f"wrote {path} ({model.info})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Identification of an imprint against the pattern library by the IoU loss of eq 6.1.

    L = min_j (1 - |I n P_j| / |I u P_j|)

1. `imprint_mask(image, reference)`: the pattern mask from the tactile image alone (threshold of
   the colour change against the no-contact reference frame, morphology): pressed gel is the
   contact region; the pattern is cut into the part, so the gel is not pressed there; the mask is
   the set of holes of the contact region (regions not pressed and not connected to the image
   border, i.e. not beyond the part's edge).
2. `Identifier`: library masks are rasterised at the sensor's mm/pixel into a fixed canvas centred
   on their bounding box and dilated with an elliptical element (as the thesis does, to mimic the
   rounded corners of a real imprint). The imprint is centred the same way, then a coarse search
   over rotations and shifts scores every library pattern at once (one matrix product, float32),
   and a fine search re-scores the best few. Robust to in-hand shift (bounding-box centring) and
   in-plane rotation (the angle search).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from tactile.gelsight_sim import MM_PER_PIXEL
from tactile.patterns import PatternLibrary, rasterise


def _fill_holes(mask: np.ndarray) -> np.ndarray:
    """Pixels of the background (not `mask`) that are not connected to the image border."""
    inv = (~mask).astype(np.uint8)
    n, labels = cv2.connectedComponents(inv, connectivity=4)
    border = set(np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]])))
    holes = np.isin(labels, [k for k in range(1, n) if k not in border])
    return holes


def imprint_mask(image: np.ndarray, reference: np.ndarray, threshold: float | None = None,
                 min_area_px: int = 30) -> np.ndarray:
    """Boolean pattern mask (H, W) from an RGB tactile image and the no-contact reference frame.

    The mean colour change against the reference is thresholded at `threshold` grey levels
    (default: half the typical contact level, at least 8); an opening removes noise,
    a closing seals the contact region; the holes of the contact region larger than `min_area_px`
    are the imprint. Returns an all-False mask when there is no contact or no imprint.
    """
    if image.shape != reference.shape or image.ndim != 3:
        raise ValueError(f"image {image.shape} and reference {reference.shape} must be equal HxWx3")
    # mean over the three channels: the three lights' azimuths are 120 deg apart, so the shading
    # of a slope cancels in the mean (to first order) and what is left is the brightening of the
    # compressed gel, i.e. contact; slopes at the pattern's walls do not leak into the contact.
    diff = (image.astype(np.float32) - reference.astype(np.float32)).mean(axis=2)
    diff = cv2.GaussianBlur(diff, (5, 5), 0)
    if threshold is None:
        level = float(np.percentile(diff, 90))
        threshold = max(8.0, 0.5 * level)
    contact = diff > threshold
    if contact.mean() < 0.02:  # nothing pressed
        return np.zeros(contact.shape, dtype=bool)
    k3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
    contact = cv2.morphologyEx(contact.astype(np.uint8), cv2.MORPH_OPEN, k3).astype(bool)
    holes = _fill_holes(contact).astype(np.uint8)
    holes = cv2.morphologyEx(holes, cv2.MORPH_OPEN, k3)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(holes, connectivity=8)
    keep = [k for k in range(1, n) if stats[k, cv2.CC_STAT_AREA] >= min_area_px]
    return np.isin(labels, keep)


def bbox_centre(mask: np.ndarray) -> tuple[float, float]:
    """(x, y) pixel centre of the mask's bounding box (columns, rows)."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        raise ValueError("empty mask has no bounding box")
    return ((xs.min() + xs.max()) / 2.0, (ys.min() + ys.max()) / 2.0)


@dataclass(frozen=True)
class Match:
    """Result of identification. `loss` is eq 6.1's L; `margin` the gap to the next pattern.
    The pose maps pattern mm to sensor pixels: p_px = R(angle) (x_mm / mm_pp - b_px - shift)
    + c_px, with b the pattern's bounding-box centre and c the imprint's (see `pattern_to_px`)."""

    pattern_id: int
    loss: float
    margin: float
    angle_rad: float
    shift_px: tuple[float, float]
    imprint_centre_px: tuple[float, float]
    pattern_bbox_centre_mm: tuple[float, float]
    ranking: tuple[tuple[int, float], ...]  # best few (id, loss)

    def pattern_to_sensor_mm(self, mm_per_pixel: float, shape: tuple[int, int],
                             use_shift: bool = True) -> np.ndarray:
        """3x3 homogeneous 2-D transform from pattern mm to sensor-frame mm (x_s, y_s)."""
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        rot = np.array([[c, -s], [s, c]])
        b = np.asarray(self.pattern_bbox_centre_mm) / mm_per_pixel
        sh = np.asarray(self.shift_px) if use_shift else np.zeros(2)
        cpx = np.asarray(self.imprint_centre_px)
        h, w = shape
        half = np.array([(w - 1) / 2, (h - 1) / 2])
        m = np.eye(3)
        m[:2, :2] = rot
        m[:2, 2] = (cpx - rot @ (b + sh) - half) * mm_per_pixel
        return m


class Identifier:
    """Vectorised eq 6.1 search over a whole library (built once, reused for every imprint)."""

    def __init__(self, library: PatternLibrary, mm_per_pixel: float = MM_PER_PIXEL,
                 canvas_px: int = 96, dilate_px: int = 3, max_angle_deg: float = 6.0,
                 coarse_step_deg: float = 2.0, fine_step_deg: float = 0.5, top_k: int = 8):
        self.library = library
        self.mm_per_pixel = mm_per_pixel
        self.canvas_px = canvas_px
        need = library.params.size_mm * math.sqrt(2) / mm_per_pixel
        if canvas_px < need * 0.8:
            raise ValueError(f"canvas_px={canvas_px} too small for a {library.params.size_mm} mm "
                             f"pattern at {mm_per_pixel} mm/px (need about {need:.0f})")
        self.max_angle = math.radians(max_angle_deg)
        self.coarse_angles = np.radians(np.arange(-max_angle_deg, max_angle_deg + 1e-9,
                                                  coarse_step_deg))
        self.fine_step = math.radians(fine_step_deg)
        self.top_k = top_k
        c = canvas_px
        m = (c - 1) / 2
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (dilate_px, dilate_px)) \
            if dilate_px > 1 else None
        canv = np.empty((len(library), c, c), dtype=np.float32)
        self.bbox_centres = np.empty((len(library), 2))
        for i in range(len(library)):
            tri = library.triangles_mm(i)
            lo, hi = tri.reshape(-1, 2).min(0), tri.reshape(-1, 2).max(0)
            b = (lo + hi) / 2
            self.bbox_centres[i] = b
            img = rasterise(tri, mm_per_pixel, (c, c), origin_mm=tuple(b - m * mm_per_pixel))
            if kernel is not None:
                img = cv2.dilate(img, kernel)
            canv[i] = img > 0
        self.canvases = canv.reshape(len(library), -1)
        self.areas = self.canvases.sum(1)
        self.coarse = self._downsample(canv).reshape(len(library), -1)
        self.coarse_areas = self.coarse.sum(1)

    @staticmethod
    def _downsample(a: np.ndarray) -> np.ndarray:
        n, h, w = a.shape
        return a.reshape(n, h // 2, 2, w // 2, 2).mean(axis=(2, 4)).astype(np.float32)

    def _warp(self, mask_u8: np.ndarray, centre: tuple[float, float], angle: float,
              pad: int) -> np.ndarray:
        """Imprint resampled into a (C + 2 pad)^2 canvas: canvas q -> p = c + R (q - m - pad);
        an integer shift s of the fine search is then the crop starting at (pad + s)."""
        c = self.canvas_px + 2 * pad
        m = (self.canvas_px - 1) / 2 + pad
        ca, sa = math.cos(angle), math.sin(angle)
        rot = np.array([[ca, -sa], [sa, ca]])
        t = np.asarray(centre) - rot @ np.array([m, m])
        M = np.hstack([rot, t[:, None]])
        return cv2.warpAffine(mask_u8, M, (c, c),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP).astype(np.float32) / 255.0

    @staticmethod
    def _iou_loss(lib: np.ndarray, lib_area: np.ndarray, var: np.ndarray) -> np.ndarray:
        flat = var.reshape(len(var), -1)
        inter = lib @ flat.T                                  # (K, V)
        union = lib_area[:, None] + flat.sum(1)[None, :] - inter
        return 1.0 - inter / np.maximum(union, 1e-6)

    def identify(self, mask: np.ndarray) -> Match:
        """Best library pattern for a boolean imprint mask (sensor pixels). Raises ValueError for
        an empty mask."""
        if not mask.any():
            raise ValueError("empty imprint mask: no pattern in contact with the sensor")
        mask_u8 = mask.astype(np.uint8) * 255
        centre = bbox_centre(mask)
        c = self.canvas_px
        # coarse: every pattern, all angles, shifts of 0 / +-2 px, at half resolution
        crops, keys = [], []
        for a in self.coarse_angles:
            big = self._downsample(self._warp(mask_u8, centre, float(a), 2)[None])[0]
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    # crop at offset 1 + d: canvas q_small = crop index + 1 + d -> shift 2 d px
                    crops.append(big[1 + dy:1 + dy + c // 2, 1 + dx:1 + dx + c // 2])
                    keys.append((float(a), (-2.0 * dx, -2.0 * dy)))
        loss = self._iou_loss(self.coarse, self.coarse_areas, np.stack(crops))
        best_per = loss.min(1)
        cand = np.argsort(best_per)[: self.top_k]
        # fine: the best candidates, fine angles around each one's best coarse angle, 1 px shifts
        pad = 3
        cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        ones = np.ones((c, c), dtype=np.float32)
        results = []
        for i in cand:
            a0 = keys[int(np.argmin(loss[i]))][0]
            templ = self.canvases[i].reshape(c, c)
            best = (math.inf, 0.0, (0.0, 0.0))
            for a in a0 + self.fine_step * np.arange(-2, 3):
                key = round(float(a), 9)
                if key not in cache:
                    w = self._warp(mask_u8, centre, float(a), pad)
                    cache[key] = (w, cv2.matchTemplate(w, ones, cv2.TM_CCORR))
                w, area = cache[key]
                inter = cv2.matchTemplate(w, templ, cv2.TM_CCORR)       # (2 pad + 1)^2 shifts
                fl = 1.0 - inter / np.maximum(self.areas[i] + area - inter, 1e-6)
                j = np.unravel_index(int(np.argmin(fl)), fl.shape)
                if fl[j] < best[0]:
                    best = (float(fl[j]), float(a), (float(pad - j[1]), float(pad - j[0])))
            results.append((best[0], int(i), (best[1], best[2])))
        results.sort()
        best_loss, best_id, (ang, sh) = results[0]
        margin = results[1][0] - best_loss if len(results) > 1 else math.inf
        return Match(best_id, best_loss, margin, ang, sh, centre,
                     tuple(self.bbox_centres[best_id]),
                     tuple((r[1], r[0]) for r in results))

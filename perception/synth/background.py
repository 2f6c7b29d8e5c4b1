"""Procedural grey backgrounds for the area around the bin.

The thesis stitched COCO photographs around the bin; no outside data set is reachable here, so we
generate clutter-like textures: smooth multi-scale noise, stripes/gratings and random shapes.
"""
from __future__ import annotations

import numpy as np


def _smooth_noise(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    import cv2

    out = np.zeros((h, w), np.float32)
    for cell in (4, 12, 40):
        small = rng.random((max(2, h // cell), max(2, w // cell))).astype(np.float32)
        out += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC) * rng.uniform(0.3, 1.0)
    out -= out.min()
    return out / max(float(out.max()), 1e-6)


def procedural_background(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """HxW float32 grey texture in [0, 255]."""
    import cv2

    kind = int(rng.integers(3))
    if kind == 0:
        img = _smooth_noise(rng, h, w)
    elif kind == 1:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        ang = rng.uniform(0, np.pi)
        period = rng.uniform(6, 60)
        img = 0.5 + 0.5 * np.sin((xx * np.cos(ang) + yy * np.sin(ang)) * 2 * np.pi / period)
        img = 0.6 * img + 0.4 * _smooth_noise(rng, h, w)
    else:
        img = np.full((h, w), rng.random(), np.float32)
        for _ in range(int(rng.integers(5, 25))):
            c = float(rng.random())
            x, y = int(rng.integers(w)), int(rng.integers(h))
            if rng.random() < 0.5:
                cv2.circle(img, (x, y), int(rng.integers(5, max(6, w // 4))), c, -1)
            else:
                cv2.rectangle(img, (x, y), (x + int(rng.integers(5, w // 3)), y + int(rng.integers(5, h // 3))), c, -1)
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 2.5))
    lo, hi = sorted(rng.uniform(0, 255, 2))
    return (lo + (hi - lo + 30) * img).clip(0, 255).astype(np.float32)

"""Localize's stillness test on the grey image (`image_still`): a part lying still passes whatever
the segmenter makes of it, a sliding or arriving one does not; sensor noise is not motion."""
from __future__ import annotations

import numpy as np

from behaviors.decaking import image_still

H, W = 120, 200


def _tray(rng: np.random.Generator, part_at: int | None, sigma: float = 2.0) -> np.ndarray:
    """Grey image of the dark tray (30) with a bright insole-like slab (180) from column
    `part_at` on (None: no part), with the camera's grey noise."""
    g = np.full((H, W), 30.0)
    if part_at is not None:
        g[30:90, part_at:part_at + 120] = 180.0
    g += rng.normal(scale=sigma, size=g.shape)
    return np.clip(g, 0, 255).astype(np.uint8)


def test_a_part_lying_still_is_still_and_one_sliding_or_arriving_is_not() -> None:
    rng = np.random.default_rng(0)
    mask = np.ones((H, W), bool)
    assert image_still(_tray(rng, 40), _tray(rng, 40), mask, 30, 0.01)
    # 3 px of travel (~3 mm here): the slab's leading and trailing edges change
    assert not image_still(_tray(rng, 40), _tray(rng, 43), mask, 30, 0.01)
    assert not image_still(_tray(rng, None), _tray(rng, 40), mask, 30, 0.01)


def test_nothing_to_compare_is_not_still() -> None:
    rng = np.random.default_rng(1)
    mask = np.ones((H, W), bool)
    now = _tray(rng, 40)
    assert not image_still(None, now, mask, 30, 0.01)
    assert not image_still(now[:, :100], now, mask, 30, 0.01)         # another frame size
    assert not image_still(now, now, np.zeros((H, W), bool), 30, 0.01)  # no region in view

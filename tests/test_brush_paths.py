import numpy as np
import pytest

from planning.brush_paths import clip_to_area, path_length, rectangle_path, spiral_path


def test_spiral_reaches_radius_then_circles():
    p = spiral_path((0.5, 0.1), max_radius=0.04, pitch=0.01, speed=0.05, duration=20)
    r = np.linalg.norm(p - (0.5, 0.1), axis=1)
    assert r.max() == pytest.approx(0.04, abs=1e-6)
    assert path_length(p) == pytest.approx(1.0, rel=0.01)
    # after reaching the radius it stays there
    first = np.argmax(r > 0.0399)
    assert np.all(r[first:] > 0.0399)
    assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) < 0.0025


def test_rectangle_has_extent_and_direction():
    p = rectangle_path((0, 0), 0.06, 0.02, np.pi / 2, speed=0.05, duration=5)
    assert np.ptp(p[:, 1]) == pytest.approx(0.06, abs=1e-9)
    assert np.ptp(p[:, 0]) == pytest.approx(0.02, abs=1e-9)
    assert path_length(p) >= 0.25


def test_clip_and_bad_input():
    p = spiral_path((0, 0), 0.05, 0.01, 0.05, 10)
    c = clip_to_area(p, (-0.03, -0.03), (0.03, 0.03), margin=0.005)
    assert np.all(np.abs(c) <= 0.025 + 1e-12)
    with pytest.raises(ValueError):
        spiral_path((0, 0), -1, 0.01, 0.05, 10)

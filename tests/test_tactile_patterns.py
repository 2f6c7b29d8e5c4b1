"""Pattern library: grid, annealing, dispersion (eqs 6.2, 6.3), determinism, persistence."""
import json

import numpy as np
import pytest

from tactile.patterns import (PatternLibrary, PatternParams, anneal, connectivity, dispersion,
                              cross2, generate, log_hu, rasterise, staggered_grid)


@pytest.fixture(scope="module")
def small_lib():
    return generate(PatternParams(size=40), seed=3)


def test_grid_is_staggered_delaunay_of_the_square():
    g = staggered_grid(4, 5.0)
    assert g.points.min() == 0.0 and g.points.max() == 5.0
    # rows alternate 5 and 6 points (shifted rows keep the square's edge points)
    ys = np.unique(g.points[:, 1])
    assert [int((g.points[:, 1] == y).sum()) for y in ys] == [5, 6, 5, 6, 5]
    areas = [abs(cross2(b - a, c - a)) / 2 for a, b, c in g.triangle_xy(range(len(g.triangles)))]
    assert sum(areas) == pytest.approx(25.0)          # triangles tile the square
    assert len(g.triangles) >= 20                      # room for N up to 20


def test_connectivity_counts_largest_edge_connected_group():
    g = staggered_grid(4, 5.0)
    t0 = 0
    n0 = g.neighbours[t0][0]
    far = next(t for t in range(len(g.triangles))
               if t not in g.neighbours[t0] and t not in g.neighbours[n0] and t not in (t0, n0))
    assert connectivity([t0, n0], g.neighbours) == 2
    assert connectivity([t0, n0, far], g.neighbours) == 2
    assert connectivity([], g.neighbours) == 0


def test_anneal_meets_the_target_connectivity():
    g = staggered_grid(4, 5.0)
    rng = np.random.default_rng(0)
    for n, target in ((10, 10), (15, 13), (20, 19)):
        sel = anneal(g, n, target, rng)
        assert sel is not None and len(sel) == n == len(set(sel))
        assert connectivity(sel, g.neighbours) == target


def test_dispersion_is_eq_6_2():
    h_i = np.array([1.0, 2.0, -4.0, 5.0, 6.0, 7.0, -8.0])
    h_j = np.array([1.5, 2.0, -3.0, 5.0, 6.0, 7.0, 8.0])
    expected = 0.5 / 1 + 1 / 4 + 16 / 8
    assert dispersion(h_i, h_j[None])[0] == pytest.approx(expected)


def test_hu_moments_are_rotation_invariant_and_log_scaled():
    g = staggered_grid(4, 5.0)
    tri = g.triangle_xy([0, 1, 2, 5, 9])
    a = log_hu(rasterise(tri, 5.0 / 256, (256, 256)))
    b = log_hu(rasterise(tri, 5.0 / 256, (256, 256), angle_rad=np.pi / 2, centre_mm=(2.5, 2.5)))
    assert np.all(np.abs(a) > 0.1)  # log10 of moments << 1
    assert dispersion(a, b[None])[0] < 0.05


def test_library_is_deterministic_for_a_seed_and_keeps_dispersion(small_lib):
    again = generate(PatternParams(size=40), seed=3)
    other = generate(PatternParams(size=40), seed=4)
    assert again.patterns == small_lib.patterns
    assert other.patterns != small_lib.patterns
    assert len(set(small_lib.patterns)) == 40
    assert all(10 <= len(p) <= 20 for p in small_lib.patterns)
    assert small_lib.min_dispersion() > 0.1
    assert small_lib.generation_time_s > 0


def test_alpha_rejects_candidates_and_fails_clearly_when_impossible():
    lib = generate(PatternParams(size=30, alpha=1.0), seed=0)
    assert lib.candidates_tried > 30  # strict alpha discards candidates
    with pytest.raises(RuntimeError, match="too strict"):
        generate(PatternParams(size=50, alpha=50.0, max_candidates=300), seed=0)
    with pytest.raises(ValueError, match="n_max"):
        generate(PatternParams(n_max=60))


def test_save_load_roundtrip_and_bad_file(tmp_path, small_lib):
    p = small_lib.save(tmp_path / "lib.json")
    back = PatternLibrary.load(p)
    assert back.patterns == small_lib.patterns and np.allclose(back.hu, small_lib.hu)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="bad.json"):
        PatternLibrary.load(bad)


def test_outputs_mask_solid_cloud(small_lib):
    mask = small_lib.mask(0, 128)
    area_mm2 = (mask > 0).sum() * (5.0 / 128) ** 2
    tri = small_lib.triangles_mm(0)
    exact = sum(abs(cross2(b - a, c - a)) / 2 for a, b, c in tri)
    assert area_mm2 == pytest.approx(exact, rel=0.05)
    solid = small_lib.solid(0)
    assert solid.is_watertight
    assert solid.volume == pytest.approx(exact * 1.0, rel=1e-6)  # 1 mm deep
    cloud = small_lib.point_cloud(0)
    assert cloud.shape[1] == 3 and len(cloud) > 500
    assert cloud[:, 2].min() >= -1e-6 and cloud[:, 2].max() <= 1.0 + 1e-6

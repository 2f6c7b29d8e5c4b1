"""Powder layer: seeding (masses, concave bias, repeatability) and Preston removal."""
from __future__ import annotations

import numpy as np
import pytest

from sim_drivers import powder as pw


def test_insole_caked_mass_in_thesis_range_and_seeded():
    for s in range(5):
        layer = pw.insole_layer(np.random.default_rng(s))
        total_g = layer.report()["mass_before_g"]
        assert 45.0 <= total_g <= 50.0                     # Table 3.1 / issue 4
        assert layer.clean_mass_kg == pytest.approx(0.022, abs=1e-4)
    a = pw.insole_layer(np.random.default_rng(7)).mass
    b = pw.insole_layer(np.random.default_rng(7)).mass
    c = pw.insole_layer(np.random.default_rng(8)).mass
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_more_powder_in_concave_cells():
    cells = pw.cells_for("pump_base_housing")            # deep pocket: high occlusion inside
    mass = pw.seed_powder(cells, 0.03, np.random.default_rng(0), sigma=0.0)
    dens = mass / cells.areas
    occ = cells.occlusion
    assert occ.max() > 0.5 and occ.min() < 0.2
    assert dens[occ > 0.5].mean() > 1.5 * dens[occ < 0.2].mean()


def test_cells_split_top_and_bottom_of_the_insole():
    cells = pw.cells_for("insole")
    top_area = cells.areas[cells.top].sum()
    bottom_area = cells.areas[~cells.top].sum()
    assert top_area == pytest.approx(bottom_area, rel=0.15)
    assert cells.n > 100


def test_preston_removal_is_k_p_v_a_dt_and_clipped():
    layer = pw.insole_layer(np.random.default_rng(0))
    idx = np.array([0, 1, 2])
    before = layer.mass[idx].copy()
    k, p, v, dt = 1e-4, np.array([500.0, 1000.0, 0.0]), np.array([0.05, 0.05, 0.05]), 0.1
    removed = layer.apply_preston(idx, p, v, dt, k)
    expect = k * p * v * layer.cells.areas[idx] * dt
    assert removed == pytest.approx(expect.sum())
    assert np.allclose(before - layer.mass[idx], expect)
    # a huge dose empties the cell but never goes negative
    layer.apply_preston(idx, np.full(3, 1e9), np.full(3, 1.0), 1.0, k)
    assert np.all(layer.mass[idx] == 0.0)
    rep = layer.report()
    assert rep["removed_top_g"] + rep["removed_bottom_g"] == pytest.approx(rep["powder_removed_g"])


def test_winkler_contact_carries_the_force_and_only_facing_cells():
    cells = pw.cells_for("insole")
    pts = cells.centroids.copy()
    idx, pr = pw.settle_on_bed(pts, cells.normals, cells.areas, 10.0, 2e5, (-1, -1), (1, 1))
    assert float(np.sum(pr * cells.areas[idx])) == pytest.approx(10.0, rel=1e-6)
    assert np.all(cells.normals[idx, 2] < -0.3)       # only the bottom touches the bed
    # outside the bed rectangle: no contact
    idx2, _ = pw.winkler_contact(pts, cells.normals, cells.areas, pts[:, 2].min() + 0.003,
                                 (5, 5), (6, 6), normal_force=10.0)
    assert idx2.size == 0


def test_calibrated_coefficient_reproduces_thesis_removal():
    """20 s per side at the calibration conditions removes ~42 % (thesis Table 3.2) on average."""
    reps = pw.kinematic_removal(pw.PRESTON_K, seeds=[100, 101, 102])
    mean = np.mean([r["powder_removed_pct"] for r in reps])
    assert 36.0 < mean < 48.0
    for r in reps:
        assert r["removed_top_g"] > 0 and r["removed_bottom_g"] > 0

"""Artificial powder (thesis 4.3): push-length laws and the command on a small concave part."""
import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("open3d")

from perception import powder_sim as ps  # noqa: E402


@pytest.fixture(scope="module")
def channel():
    """U-channel 60 x 40 x 35 mm (metres): a concave part with a known hull gap of 25 mm."""
    a = trimesh.creation.box((0.06, 0.04, 0.01))
    b = trimesh.creation.box((0.01, 0.04, 0.03)).apply_translation((0.025, 0, 0.015))
    c = b.copy().apply_translation((-0.05, 0, 0))
    m = trimesh.boolean.union([a, b, c])
    assert m.is_watertight
    return m


def test_naive_push_interval():
    rng = np.random.default_rng(0)
    d = ps.naive_displacement(5000, 0.10, 0.3, 0.005, rng)
    assert d.min() >= 0.025 and d.max() <= 0.030 and d.std() > 0.001
    d = ps.naive_displacement(1000, 0.01, 0.3, 0.005, rng)  # p*D < 5 mm: lower bound clamps at 0
    assert d.min() >= 0.0 and d.max() <= 0.003


def test_hull_distance_of_channel_floor(channel):
    pts, nrm = ps._sample(channel.vertices, channel.faces, 1500, seed=1)
    pq = ps.hull_distances(pts, nrm, channel.vertices, channel.faces)
    floor = (np.abs(pts[:, 2] - 0.005) < 1e-6) & (nrm[:, 2] > 0.9) & (np.abs(pts[:, 0]) < 0.019)
    outside = (np.abs(pts[:, 2] + 0.005) < 1e-6) & (nrm[:, 2] < -0.9)  # bottom face: on the hull
    assert floor.sum() > 20 and outside.sum() > 20
    np.testing.assert_allclose(pq[floor], 0.025, atol=1e-4)  # floor is 25 mm below the hull
    assert np.all(pq[outside] < 1e-4)


def test_enhanced_law():
    rng = np.random.default_rng(0)
    pq = np.array([0.0, 0.0, 0.02, 0.04])
    d = ps.enhanced_displacement(pq, 0.3, 0.2, 1.0, rng)
    assert np.all(d[:2] < 0.004)                                  # hull points: small push only
    assert np.all((d[2:] >= 0.3 * pq[2:]) & (d[2:] <= (0.3 + ps.K_MAX) * pq[2:]))


@pytest.mark.parametrize("method,amount", [("naive", 0.05), ("enhanced", 0.5)])
def test_powder_stl_command(channel, tmp_path, method, amount):
    src = tmp_path / "channel.stl"
    channel.export(src)
    out = tmp_path / f"{method}.stl"
    res = ps.powder_stl(src, out, method, amount, seed=3, preview=tmp_path / "p.png", n_points=1200)
    m = trimesh.load_mesh(out)
    assert len(m.faces) > 500 and (tmp_path / "p.png").stat().st_size > 1000
    assert m.volume > channel.volume * 1.05  # powder adds material
    if method == "enhanced":  # concavity fills: floor samples moved up by ~(f+k)*25 mm
        assert res.displacement.max() > 0.5 * 0.025 * 0.9
    # deterministic for a seed
    res2 = ps.powder_mesh(channel.vertices, channel.faces, method, amount, seed=3, n_points=1200)
    np.testing.assert_allclose(res.displacement, res2.displacement)


def test_bad_input_messages(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such mesh"):
        ps.powder_stl(tmp_path / "missing.stl", tmp_path / "o.stl", "naive", 0.1)
    with pytest.raises(ValueError, match="method"):
        ps.powder_mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), "fluffy", 0.1)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        ps.powder_mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), "naive", 3.0)

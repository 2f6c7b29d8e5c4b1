"""Simulated GelSight Mini, augmentation, identification (eq 6.1) and refinement."""
import math

import numpy as np
import pytest
import trimesh

from drivers.types import Pose
from tactile import gelsight_sim as gs
from tactile.augment import augment, placement, read_labels, write_labels
from tactile.identify import Identifier, imprint_mask
from tactile.patterns import PatternParams, generate
from tactile.refine import part_in_gripper, refine

SS = 4  # supersampling of the synthetic depth maps


@pytest.fixture(scope="module")
def lib():
    return generate(PatternParams(size=120), seed=11)


@pytest.fixture(scope="module")
def ident(lib):
    return Identifier(lib)


def capture(lib, i, centre, angle, rng, pen=0.4):
    d = gs.pattern_face_depth(lib.triangles_mm(i), centre, angle, centre[1] - 3.5,
                              shape=(gs.HEIGHT_PX * SS, gs.WIDTH_PX * SS),
                              mm_per_pixel=gs.MM_PER_PIXEL / SS)
    return gs.simulate_capture(d, rng, penetration_mm=pen, supersample=SS)


# --- gel model ---------------------------------------------------------------------------------
def test_press_reaches_the_penetration_and_spares_recess_and_gaps():
    depth = np.full((60, 80), np.nan)
    depth[20:, :] = 0.0
    depth[35:45, 30:50] = 1.0            # a 1 mm deep recess
    h = gs.press(depth, penetration_mm=0.4)
    assert h.max() == pytest.approx(0.4, abs=1e-6)
    assert h[50, 10] == pytest.approx(0.4, abs=1e-3)       # flat contact
    assert h[40, 40] < 0.15                                  # gel sags only a little into the cut
    assert h[2, 40] == pytest.approx(0.0, abs=1e-3)        # beyond the part's edge
    assert gs.press(depth, penetration_mm=5.0).max() == pytest.approx(gs.MAX_PENETRATION_MM)
    assert not gs.press(np.full((10, 10), np.nan)).any()
    with pytest.raises(ValueError, match="2-D"):
        gs.press(np.zeros(5))


def test_render_is_the_reference_without_contact_and_seeded_noise():
    flat = gs.render(np.zeros((gs.HEIGHT_PX, gs.WIDTH_PX)), gs.MM_PER_PIXEL, None)
    assert flat.shape == (240, 320, 3) and flat.dtype == np.uint8
    assert np.array_equal(flat, gs.reference_image())
    h = np.zeros((240, 320))
    h[100:140, 140:180] = 0.3
    a = gs.render(h, gs.MM_PER_PIXEL, np.random.default_rng(5))
    b = gs.render(h, gs.MM_PER_PIXEL, np.random.default_rng(5))
    assert np.array_equal(a, b)
    # pressed gel is brighter than the background; its edges are coloured by the lights
    assert a[120, 160].astype(int).mean() > flat[120, 160].astype(int).mean() + 20
    edge = a[100, 160].astype(int) - flat[100, 160].astype(int)
    assert edge.max() - edge.min() > 20


def test_sensor_constants_are_the_mini():
    assert (gs.WIDTH_PX, gs.HEIGHT_PX) == (320, 240)
    assert gs.MM_PER_PIXEL == pytest.approx(0.0634)
    x, y = gs.sensor_grid()
    assert x.max() - x.min() == pytest.approx(319 * 0.0634)


# --- augmentation ------------------------------------------------------------------------------
def test_augment_cuts_the_pattern_below_the_top_edge(lib, tmp_path):
    cube = trimesh.creation.box((0.0302,) * 3)
    cube.apply_translation((0, 0, 0.0151))
    out, pl = augment(cube, lib.triangles_mm(0), face="-x")
    assert out.is_watertight
    assert cube.volume - out.volume == pytest.approx(lib.solid(0).volume * 1e-9, rel=1e-3)
    from scipy.spatial import cKDTree

    dist, _ = cKDTree(cube.vertices).query(out.vertices)
    new_v = out.vertices[dist > 1e-6]                     # vertices the cut created
    assert new_v[:, 0].max() <= -0.0151 + 0.001 + 1e-9           # 1 mm deep on the -x face
    assert new_v[:, 2].max() <= 0.0302 - 0.001 + 1e-9             # >= 1 mm below the top edge
    assert new_v[:, 2].min() >= 0.0302 - 0.006 - 1e-9
    assert abs(new_v[:, 1].mean()) < 0.0026                       # centred on the face
    assert pl.face == "-x" and np.allclose(pl.w, (1, 0, 0))
    write_labels(tmp_path / "labels.json", [{"pattern_id": 0, "part": "cube",
                                             "placement": pl.to_dict()}])
    assert read_labels(tmp_path / "labels.json")[0]["part"] == "cube"
    (tmp_path / "bad.json").write_text('{"format": "tactile-labels/1", "labels": [{}]}')
    with pytest.raises(ValueError, match="entry 0"):
        read_labels(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="face"):
        placement(cube, face="+q")


def test_augment_a_cylinder_side(lib):
    cyl = trimesh.creation.cylinder(radius=0.0151, height=0.0302, sections=64)
    cyl.apply_translation((0, 0, 0.0151))
    out, pl = augment(cyl, lib.triangles_mm(1), face="+y")
    assert out.is_watertight and out.volume < cyl.volume


# --- identification and refinement -------------------------------------------------------------
def test_identifies_shifted_rotated_imprints(lib, ident):
    rng = np.random.default_rng(2)
    ref = gs.reference_image()
    for _ in range(6):
        i = int(rng.integers(len(lib)))
        centre = (rng.uniform(-3, 3), rng.uniform(-1, 1))
        angle = math.radians(rng.uniform(-4, 4))
        img, h = capture(lib, i, centre, angle, rng)
        m = imprint_mask(img, ref)
        match = ident.identify(m)
        assert match.pattern_id == i
        assert match.margin > 0.05
        reg = refine(m, h, match, lib, gs.MM_PER_PIXEL)
        assert np.allclose(reg.pattern_centre_mm(), centre, atol=0.05)
        assert abs(reg.angle_rad - angle) < math.radians(1.0)
        assert reg.transform[2, 3] == pytest.approx(-0.4, abs=0.02)


def test_no_contact_gives_an_empty_mask_and_a_clear_error(ident):
    ref = gs.reference_image()
    img = gs.render(np.zeros((240, 320)), gs.MM_PER_PIXEL, np.random.default_rng(0))
    m = imprint_mask(img, ref)
    assert not m.any()
    with pytest.raises(ValueError, match="empty imprint"):
        ident.identify(m)


def test_in_hand_pose_composes_sensor_pattern_and_placement(lib):
    """A cube whose centre is 1.5 mm along y_G from the gripper origin: the estimate says so."""
    cube = trimesh.creation.box((0.0302,) * 3)
    cube.apply_translation((0, 0, 0.0151))
    pl = placement(cube, "-x")
    # gripper frame: z_G down, sensor on the -x_G finger looking along +x_G; sensor axes
    # x_s = y_G, y_s = z_G, z_s = x_G (docs/sortpack.md)
    r_gs = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=float)
    sensor = Pose.from_matrix(np.block([[r_gs, np.array([[-0.0151 - 0.0004], [0], [0]])],
                                        [np.zeros((1, 3)), np.ones((1, 1))]]))
    # part frame in gripper: origin at the cube's bottom centre; part z up = -z_G, x_part = x_G
    y_true = 0.0015
    t_gp = np.eye(4)
    t_gp[:3, :3] = np.diag([1.0, -1.0, -1.0])
    t_gp[:3, 3] = (0.0, y_true, 0.0302 - 0.004)
    # the pattern in the sensor, mm: sensor <- part <- pattern
    t_pat = pl.matrix().copy()
    t_pat[:3, :3] /= 1e-3
    t_sp = np.linalg.inv(sensor.as_matrix()) @ t_gp @ t_pat
    t_sp[:3, 3] *= 1e3
    from tactile.refine import Registration

    reg = Registration(0, t_sp, t_sp, 1.0, 0.0, 1, 1)
    est = part_in_gripper(reg, pl, sensor)
    assert est.y_ref == pytest.approx(y_true, abs=1e-9)
    assert est.x_off == pytest.approx(0.0, abs=1e-9)
    assert est.yaw == pytest.approx(0.0, abs=1e-9)

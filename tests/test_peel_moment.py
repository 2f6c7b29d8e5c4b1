"""What keeps a held part on the cup while brushing: picks near the part's centroid, and the part's
face presented level to the bristles (the brushing force then acts near the cup, not at one end)."""
import numpy as np

from behaviors.common import tool_down
from behaviors.decaking import levelled
from perception.localize import LocalizeParams, _best_patch


def _rot(axis, angle):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def test_levelled_points_the_part_normal_up():
    pose = tool_down((0.4, 0.1, 0.2), yaw=0.7)
    # the part hangs 6 deg off square: its normal in the tool frame is -z turned by 6 deg
    v = _rot((1, 0.3, 0), np.radians(6)) @ np.array([0.0, 0.0, -1.0])
    out = levelled(pose, v.tolist(), np.radians(12))
    R = out.as_matrix()[:3, :3]
    assert np.allclose(R @ v, [0, 0, 1], atol=1e-9)
    assert np.allclose(out.position, pose.position)
    # the tool turned by the part's tilt, no more
    tool_axis = R[:, 2]
    assert abs(np.degrees(np.arccos(-tool_axis[2])) - 6.0) < 1e-6


def test_levelled_caps_the_tilt_and_ignores_missing_input():
    pose = tool_down((0.4, 0.1, 0.2), yaw=0.0)
    v = _rot((0, 1, 0), np.radians(25)) @ np.array([0.0, 0.0, -1.0])
    out = levelled(pose, v.tolist(), np.radians(10))
    tilt = np.degrees(np.arccos(-out.as_matrix()[2, 2]))
    assert abs(tilt - 10.0) < 1e-6
    assert np.allclose(levelled(pose, None, 0.2).as_matrix(), pose.as_matrix())
    assert np.allclose(levelled(pose, [0, 0, 0], 0.2).as_matrix(), pose.as_matrix())
    # already level: unchanged
    assert np.allclose(levelled(pose, [0, 0, -1], 0.2).as_matrix(), pose.as_matrix())


def _plate_with_curved_middle(k: float):
    """A 250 x 90 mm plate along x: curved (z = k x^2) within 40 mm of its centre, planar beyond
    (tangent continuation): the centre patch is off flat by ~k r^2 / 2, patches 75 mm out are flat."""
    L = 0.04
    x, y = np.meshgrid(np.arange(-0.125, 0.125, 0.002), np.arange(-0.045, 0.045, 0.002))
    x, y = x.ravel(), y.ravel()
    ax = np.abs(x)
    z = np.where(ax < L, k * x * x, k * L * L + 2 * k * L * (ax - L))
    return np.column_stack([x, y, z])


def _pick(k: float):
    pts = _plate_with_curved_middle(k)
    centroid = np.array([0.0, 0.0, float(pts[:, 2].mean())])
    return _best_patch(pts, centroid, LocalizeParams(cup_radius_m=0.025), axis=np.array([1.0, 0.0, 0.0]))


def test_a_patch_that_seals_well_near_the_centroid_beats_a_flatter_far_one():
    pick, flat = _pick(2.0)  # centre patch ~0.6 mm off flat: seals well
    assert flat <= LocalizeParams().good_flatness_m
    assert np.hypot(*pick[:2]) < 0.015, pick


def test_seal_first_when_the_centre_is_too_curved():
    pick, flat = _pick(4.0)  # centre ~1.9 mm off flat: pickable (< 2.2 mm) but a poorer seal
    assert np.hypot(*pick[:2]) > 0.02, pick  # the nearest patch that seals well instead
    assert flat <= LocalizeParams().good_flatness_m

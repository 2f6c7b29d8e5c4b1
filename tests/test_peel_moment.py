"""Brush presents the held part's face level to the bristles (the brushing force then spreads over
the face instead of acting at its low end, far from the cup); bench/brush_peel.py measures it."""
import numpy as np

from behaviors.common import tool_down
from behaviors.decaking import levelled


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


def test_centre_of_mass_from_the_wrist_torque():
    from behaviors.decaking import com_from_torque
    from drivers.types import Wrench

    m, g = 0.047, 9.81
    x, y = -0.06, 0.012  # the part's centre of mass in the tool frame (tool z down, load +z)
    # tau = r x F with F = (0, 0, m g): tau_x = y m g, tau_y = -x m g; F_z reads low in the sim
    samples = [Wrench((0.01, -0.02, -0.2), (y * m * g + 1e-4 * k, -x * m * g, 0.0)) for k in (-1, 1)]
    com = com_from_torque(samples, m)
    assert np.allclose(com, [x, y], atol=1e-3)
    # something still touches the part: a side force, or an offset no part of this size has
    assert com_from_torque([Wrench((1.5, 0.0, 0.4), (0.01, 0.02, 0.0))], m) is None
    assert com_from_torque([Wrench((0.0, 0.0, 0.4), (0.0, 0.2, 0.0))], m) is None
    assert com_from_torque([], m) is None

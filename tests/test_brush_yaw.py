"""Brush lays the held part along the brush's longer side (`along_brush`): the yaw picked for
tool X, the nearest of the two ways round, and what it does to the part's footprint."""
from __future__ import annotations

import math

import numpy as np
import pytest

from behaviors.decaking import yaw_along_longer_side
from perception.localize import Region

BRUSH = Region((0.27, 0.06, 0.06), (0.57, 0.26, 0.11))      # cells/sim.yaml: 300 x 200 mm
TALL = Region((0.0, 0.0, 0.0), (0.1, 0.3, 0.05))


def _wrapped(a: float) -> float:
    return float(np.angle(np.exp(1j * a)))


@pytest.mark.parametrize("current", np.radians([-179, -135, -91, -89, -45, 0, 30, 89, 91, 135, 179]))
def test_tool_x_along_the_longer_side_turning_at_most_90_deg(current):
    yaw = yaw_along_longer_side(BRUSH, current)
    assert abs(math.sin(yaw)) < 1e-12                       # along world X
    assert abs(_wrapped(yaw - current)) <= math.pi / 2 + 1e-12
    yaw = yaw_along_longer_side(TALL, current)
    assert abs(math.cos(yaw)) < 1e-12                       # along world Y
    assert abs(_wrapped(yaw - current)) <= math.pi / 2 + 1e-12


def test_a_part_held_along_the_brush_keeps_clear_of_the_origin_bin():
    """The insole (250 x 92 mm) held 90 mm off its centre along its long axis, cup at the brush
    centre: laid across the brush (as it came from the pick) its far end reached over the origin
    bin's wall (inner edge y = -0.04); along the brush it stays over y > 0.06."""
    half_len, half_w, off = 0.125, 0.046, 0.09
    cx, cy = 0.42, 0.16
    for yaw in (math.pi / 2 - 0.2, yaw_along_longer_side(BRUSH, math.pi / 2 - 0.2)):
        axis = np.array([math.cos(yaw), math.sin(yaw)])
        across = np.array([-axis[1], axis[0]])
        centre = np.array([cx, cy]) - off * axis
        corners = [centre + a * half_len * axis + b * half_w * across for a in (-1, 1) for b in (-1, 1)]
        lowest_y = min(c[1] for c in corners)
        if yaw == math.pi / 2 - 0.2:
            assert lowest_y < -0.04
        else:
            assert lowest_y > 0.06

"""Cleaning paths of thesis 3.4.2 (Fig 3.8): a spiral about the centroid out to a maximum radius, then
circling at that radius; and a rectangular path of given width, height and direction.

Paths are N x 2 arrays of XY waypoints in metres (world frame), spaced no more than `step` apart, so
the driver's hybrid force/position loop can follow them at constant speed. They are clipped to the
brush area so the part never leaves the bristles.
"""
from __future__ import annotations

import numpy as np


def spiral_path(centre: tuple[float, float], max_radius: float, pitch: float, speed: float,
                duration: float, step: float = 0.002) -> np.ndarray:
    """Archimedean spiral r = pitch * theta / 2pi out to max_radius, then circles at max_radius until
    the path is long enough for `duration` seconds at `speed`."""
    if max_radius <= 0 or pitch <= 0 or speed <= 0 or duration <= 0:
        raise ValueError("spiral needs positive radius, pitch, speed and duration")
    length = speed * duration
    pts = [(0.0, 0.0)]
    travelled, theta = 0.0, 0.0
    while travelled < length:
        r = min(pitch * theta / (2 * np.pi), max_radius)
        # angle increment that keeps the chord near `step`: ds^2 = (r dtheta)^2 + (dr)^2
        dr_dtheta = pitch / (2 * np.pi) if r < max_radius else 0.0
        dtheta = step / np.hypot(r, dr_dtheta)
        theta += dtheta
        r_new = min(pitch * theta / (2 * np.pi), max_radius)
        p = (r_new * np.cos(theta), r_new * np.sin(theta))
        travelled += float(np.hypot(p[0] - pts[-1][0], p[1] - pts[-1][1]))
        pts.append(p)
    return np.asarray(pts) + np.asarray(centre)


def rectangle_path(centre: tuple[float, float], width: float, height: float, direction: float,
                   speed: float, duration: float, step: float = 0.002) -> np.ndarray:
    """Back-and-forth rectangle (width along `direction` (rad), height across), repeated for
    `duration` seconds at `speed`, starting and ending at the centre."""
    if width <= 0 or height <= 0:
        raise ValueError("rectangle needs positive width and height")
    hw, hh = width / 2, height / 2
    corners = np.array([(0, 0), (hw, 0), (hw, hh), (-hw, hh), (-hw, -hh), (hw, -hh), (hw, 0)])
    loop = _densify(np.vstack([corners, corners[1:]]), step)
    length_loop = float(np.sum(np.linalg.norm(np.diff(loop, axis=0), axis=1)))
    repeats = max(1, int(np.ceil(speed * duration / max(length_loop, 1e-9))))
    path = np.vstack([loop] * repeats)
    c, s = np.cos(direction), np.sin(direction)
    rot = np.array([[c, -s], [s, c]])
    return path @ rot.T + np.asarray(centre)


def _densify(corners: np.ndarray, step: float) -> np.ndarray:
    out = [corners[0]]
    for a, b in zip(corners[:-1], corners[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        for k in range(1, n + 1):
            out.append(a + (b - a) * k / n)
    return np.asarray(out)


def clip_to_area(path: np.ndarray, lo: tuple[float, float], hi: tuple[float, float],
                 margin: float = 0.0) -> np.ndarray:
    """Keep every waypoint inside the brush area [lo, hi] (shrunk by margin)."""
    lo_a = np.asarray(lo) + margin
    hi_a = np.asarray(hi) - margin
    if np.any(lo_a >= hi_a):
        raise ValueError("brush area smaller than the margin")
    return np.clip(path, lo_a, hi_a)


def path_length(path: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))

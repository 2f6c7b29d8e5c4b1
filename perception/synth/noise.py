"""Depth noise for synthetic training images.

Uses the simulated Ensenso camera's noise function (sim_drivers/devices/camera.py) when it exists,
so that the network is trained on the depth it will see at run time; otherwise an equivalent
stereo model: axial sigma growing with z^2, missing pixels at depth discontinuities (occlusion
shadows of the projector/second camera) and random dropouts.
"""
from __future__ import annotations

import numpy as np

SIGMA_AT_1M = 0.0008   # m, axial noise at 1 m (structured-light stereo, ~z^2)
EDGE_JUMP = 0.01       # m, depth step that counts as a discontinuity
DROPOUT = 0.01         # fraction of random missing pixels


def fallback_depth_noise(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    d = depth.astype(np.float32).copy()
    d += rng.normal(0.0, 1.0, d.shape).astype(np.float32) * SIGMA_AT_1M * d * d
    gx = np.abs(np.diff(depth, axis=1, prepend=depth[:, :1]))
    gy = np.abs(np.diff(depth, axis=0, prepend=depth[:1, :]))
    edge = (gx > EDGE_JUMP) | (gy > EDGE_JUMP)
    edge &= rng.random(d.shape) < 0.7
    d[edge] = np.nan
    d[rng.random(d.shape) < DROPOUT] = np.nan
    return d


def depth_noise(depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of an ideal depth image (m), NaN = missing."""
    fn = _sim_camera_noise()
    if fn is not None:
        return fn(depth, rng)
    return fallback_depth_noise(depth, rng)


def _sim_camera_noise():
    try:
        from sim_drivers.devices import camera  # written by the simulation helper
    except Exception:
        return None
    return getattr(camera, "apply_depth_noise", None)

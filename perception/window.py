"""The image window the network is run on around a station's region of interest.

Shared by inference (`Predictor.predict`, called from Localize) and by the cell-like training data
(`perception/synth/cell_scene.py`), so the network sees at run time exactly the kind of window it
was trained on:

- the region (a station's box in the world, e.g. the origin bin or the flipper's exit tray) is
  grown by `pad` metres in XY and projected into the image: depth outside it is blanked (NaN);
  a part that sticks out of a small region (an insole on the 144 mm exit tray) keeps its depth;
- the window is a rectangle of the network's aspect (240 x 192 at its input) centred on that
  blanked area, at least as large as the area, and otherwise as large as the network's input at
  its pixel scale (`px_per_m`): grey is kept everywhere in the window (the real camera image);
- detections count for the region only when their mask's centroid is inside the (ungrown) region;
  their masks are then clipped to it, which is what the classical segmenter's masks look like.

Pure geometry: arrays and intrinsics in, arrays out.
"""
from __future__ import annotations

import math

import numpy as np

NET_W, NET_H = 240, 192   # network input (ModelConfig.max_size, min_size)
DEFAULT_PAD_M = 0.05


def region_pixels(intrinsics, camera_pose, lo, hi, grow: float = 0.0, shape=None) -> np.ndarray:
    """HxW bool: pixels whose line of sight meets the floor rectangle of box (lo, hi) grown by
    `grow` metres in XY (negative shrinks). Same projection as behaviors.decaking.roi_mask."""
    import cv2

    lo = np.asarray(lo, float) - [grow, grow, 0]
    hi = np.asarray(hi, float) + [grow, grow, 0]
    corners = np.array([[x, y, lo[2]] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    cam_inv = camera_pose.inverse().as_matrix()
    pc = corners @ cam_inv[:3, :3].T + cam_inv[:3, 3]
    k = intrinsics
    uv = np.stack([k.fx * pc[:, 0] / pc[:, 2] + k.cx, k.fy * pc[:, 1] / pc[:, 2] + k.cy], axis=1)
    h, w = shape if shape is not None else (k.height, k.width)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(mask, cv2.convexHull(np.round(uv).astype(np.int32)), 1)
    return mask.astype(bool)


def window(valid: np.ndarray, scale: float | None, margin: int = 8,
           net_hw: tuple[int, int] = (NET_H, NET_W)) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1) of the window around the True pixels of `valid`.

    `scale`: network-input pixels per image pixel (px_per_m / (fx / depth)); None: the bounding
    box of `valid` plus `margin` only (no fixed-size window). The window has the network's
    aspect (`net_hw`, its input height and width), covers the box and is at least that many
    network pixels; it is
    shifted to stay inside the image and clipped where the image is smaller."""
    h, w = valid.shape
    ys, xs = np.nonzero(valid)
    by0, by1 = max(0, ys.min() - margin), min(h, ys.max() + 1 + margin)
    bx0, bx1 = max(0, xs.min() - margin), min(w, xs.max() + 1 + margin)
    if scale is None:
        return int(by0), int(by1), int(bx0), int(bx1)
    wh, ww = net_hw[0] / scale, net_hw[1] / scale
    f = max(1.0, (by1 - by0) / wh, (bx1 - bx0) / ww)
    wh, ww = min(h, math.ceil(wh * f)), min(w, math.ceil(ww * f))
    cy, cx = (by0 + by1) / 2, (bx0 + bx1) / 2
    y0 = int(min(max(0, round(cy - wh / 2)), h - wh))
    x0 = int(min(max(0, round(cx - ww / 2)), w - ww))
    return y0, y0 + int(wh), x0, x0 + int(ww)


def centroid_inside(mask: np.ndarray, region: np.ndarray) -> bool:
    """True when the mask's pixel centroid lies on a True pixel of `region`."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return False
    y, x = int(round(ys.mean())), int(round(xs.mean()))
    return bool(region[min(max(y, 0), region.shape[0] - 1), min(max(x, 0), region.shape[1] - 1)])


def capture_box(intrinsics, camera_pose, lo, hi, grow: float, px_per_m: float,
                net_hw: tuple[int, int] = (NET_H, NET_W), margin: int = 16,
                shape=None) -> tuple[int, int, int, int]:
    """(y0, y1, x0, x1): the pixels a camera must match (its area of interest) so that the
    network's window around the region (`window`, as `Predictor.predict` cuts it) lies inside,
    whatever the scene.

    The window's size follows the median depth of the region's pixels, which is not known
    before the capture: the nearest corner of the region's box (its top, nearest the camera)
    gives the largest window any scene in it can ask for; `margin` pixels around cover a window
    centred a few pixels off (a bounding box shrunk by pixels without depth)."""
    h, w = shape if shape is not None else (intrinsics.height, intrinsics.width)
    grown = region_pixels(intrinsics, camera_pose, lo, hi, grow=grow, shape=(h, w))
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])], float)
    cam_inv = camera_pose.inverse().as_matrix()
    nearest = float(np.min(corners @ cam_inv[:3, :3].T[:, 2] + cam_inv[2, 3]))
    y0, y1, x0, x1 = window(grown, px_per_m * nearest / intrinsics.fx, net_hw=net_hw)
    return max(0, y0 - margin), min(h, y1 + margin), max(0, x0 - margin), min(w, x1 + margin)

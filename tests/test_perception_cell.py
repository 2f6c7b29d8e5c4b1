"""The segmenter's window around a station (perception/window.py), Localize's use of the network
(padded region, centroid rule, clipping) and the cell-like training scenes (synth/cell_scene.py)."""
import numpy as np
import pytest

from drivers.types import CameraIntrinsics, Pose
from perception.window import centroid_inside, region_pixels, window

K = CameraIntrinsics(640, 512, 754.7, 754.7, 319.5, 255.5)


def _down_camera(x=0.2, y=0.1, z=1.35) -> Pose:
    # looking straight down, image top = world +x (as cells/sim.yaml's camera)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = [0, -1, 0], [-1, 0, 0], [0, 0, -1], [x, y, z]
    return Pose.from_matrix(m)


def test_region_pixels_grow_and_projection():
    cam = _down_camera()
    lo, hi = (0.15, 0.05, 0.0), (0.25, 0.15, 0.05)
    r0 = region_pixels(K, cam, lo, hi)
    r1 = region_pixels(K, cam, lo, hi, grow=0.05)
    # a 0.1 m square seen from 1.35 m: ~56 px a side; grown by 5 cm each side: ~112 px
    assert 50 < np.sqrt(r0.sum()) < 62 and 105 < np.sqrt(r1.sum()) < 118
    assert np.all(r1[r0])                                   # the grown region contains the region
    ys, xs = np.nonzero(r0)
    assert abs(ys.mean() - 255.5) < 2 and abs(xs.mean() - 319.5) < 2   # centred below the camera


def test_window_aspect_size_and_bounds():
    valid = np.zeros((512, 640), bool); valid[200:260, 300:380] = True
    y0, y1, x0, x1 = window(valid, 0.9)
    assert (y1 - y0, x1 - x0) == (round(192 / 0.9 + 0.5), round(240 / 0.9 + 0.5)) or \
        abs((x1 - x0) / (y1 - y0) - 1.25) < 0.01
    assert y0 <= 200 - 8 and y1 >= 260 + 8 and x0 <= 300 - 8 and x1 >= 380 + 8
    big = np.zeros((512, 640), bool); big[10:500, 100:300] = True      # taller than the window
    y0, y1, x0, x1 = window(big, 0.9)
    assert y0 == 2 and y1 == 508 and abs((x1 - x0) / (y1 - y0) - 1.25) < 0.01
    edge = np.zeros((512, 640), bool); edge[480:510, 600:640] = True    # shifted inside the image
    y0, y1, x0, x1 = window(edge, 0.9)
    assert y1 == 512 and x1 == 640 and y0 >= 0 and x0 >= 0
    assert window(valid, None) == (192, 268, 292, 388)                 # no fx: box + 8 px


def test_centroid_inside():
    region = np.zeros((50, 50), bool); region[10:30, 10:30] = True
    m = np.zeros((50, 50), bool); m[12:40, 12:20] = True     # centroid row 25.5: inside
    assert centroid_inside(m, region)
    m2 = np.zeros((50, 50), bool); m2[25:49, 12:20] = True   # centroid row 36.5: outside
    assert not centroid_inside(m2, region) and not centroid_inside(np.zeros_like(m), region)


class _FakeNet:
    """Returns fixed instances; records what it was given."""
    accepts_fx = True

    def __init__(self, instances):
        self.instances, self.calls = instances, []

    def segment(self, grey, depth, fx=None, around_valid=None):
        self.calls.append((np.isfinite(depth).copy(), fx, around_valid))
        return self.instances


def test_localize_network_instances_pad_centroid_clip_and_classes():
    from behaviors.decaking import Localize, roi_mask
    from drivers.types import DepthFrame
    from perception.localize import Region
    from perception.segmenter import Instance

    cam = _down_camera()
    region = Region((0.15, 0.05, 0.0), (0.25, 0.15, 0.05))
    frame = DepthFrame(np.zeros((512, 640), np.uint8), np.full((512, 640), 1.3, np.float32), K, cam)
    roi = roi_mask(frame, region, margin=0.01)
    ys, xs = np.nonzero(roi)
    cy, cx = int(ys.mean()), int(xs.mean())
    big = np.zeros((512, 640), bool); big[cy - 70:cy + 70, cx - 20:cx + 20] = True   # sticks out of the region
    away = np.zeros((512, 640), bool); away[cy + 60:cy + 120, cx - 20:cx + 20] = True  # mostly outside
    pump = np.zeros((512, 640), bool); pump[cy - 5:cy + 5, cx - 5:cx + 5] = True
    net = _FakeNet([Instance.from_mask(big, 0.9, "insole"), Instance.from_mask(away, 0.8, "insole"),
                    Instance.from_mask(pump, 0.95, "pump_vane")])
    loc = Localize.__new__(Localize)
    loc.params = Localize.Params()
    out = loc._network_instances(net, frame, frame.image, region, roi)
    assert len(out) == 1 and out[0].label == "insole"
    assert np.all(out[0].mask <= roi) and out[0].area == int((big & roi).sum())   # clipped to the region
    seen, fx, around_valid = net.calls[0]
    assert around_valid is True          # a window around the region, in a cropped frame too
    assert fx == pytest.approx(754.7)
    assert seen.sum() > 1.5 * roi.sum() and np.all(seen[roi])    # the network saw the grown region


def test_cell_scene_renders_both_stations():
    pytest.importorskip("pybullet")
    from perception.synth.cell_scene import STORE_H, STORE_W, CellSceneRenderer
    from perception.synth.parts import build_pool

    pool = build_pool("clean", "insole")
    with CellSceneRenderer() as r:
        bin_sc = r.render(3, pool, "origin_bin")
        tray_sc = next(s for s in (r.render(k, pool, "flipper_exit") for k in range(10, 20)) if s.labels)
        brush_sc = next(s for s in (r.render(k, pool, "brush") for k in range(10, 20)) if s.labels)
        with pytest.raises(ValueError, match="station"):
            r.render(1, pool, "destination_bin")
    for sc in (bin_sc, tray_sc, brush_sc):
        assert sc.grey.shape == (STORE_H, STORE_W) and sc.depth.shape == (STORE_H, STORE_W)
        assert set(np.unique(sc.instance_map)) - {0} == set(range(1, len(sc.labels) + 1))
        valid = np.isfinite(sc.depth)
        assert 0.05 < valid.mean() < 0.9                     # depth blanked outside the grown region
        assert sc.meta["fx"] > 0 and sc.meta["station"] in ("origin_bin", "flipper_exit", "brush")
    # the insole on the tray is seen (a 250 x ~90 mm insole would cover two thirds of the 265 x
    # 130 mm tray region the decaking cell looks at since session 8; the scenes place it along the
    # tray, partly past the region's ends) and at the cell's height
    m = tray_sc.instance_map == 1
    assert m.sum() > 0.45 * tray_sc.meta["region_px"]
    assert 1.1 < np.nanmedian(tray_sc.depth[m]) < 1.45
    # parts are the cell's colours: caked white or brushed grey, brighter than the dark tray
    assert np.median(tray_sc.grey[m]) > 60

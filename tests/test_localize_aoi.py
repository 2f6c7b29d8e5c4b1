"""Localize's area-of-interest capture: the camera matches only the region's pixels, Localize
analyses only that box, and the parts it finds are the ones the whole frame gives."""
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from behaviors.decaking import AOI_MARGIN_PX, Localize, region_mask
from cell.cellconfig import build_cell, close_cell, load_cell_config
from cell.clock import SimClock
from cell.demo import derived_cell
from drivers.job import CompletedJob
from drivers.safety import SafeCamera, SafetySupervisor
from drivers.types import DepthFrame, JobState, PixelBox, Pose
from perception.localize import Region


def _localize(params=None):
    from perception.classical import ClassicalSegmenter
    loc = Localize.__new__(Localize)
    loc.params = Localize.Params(**(params or {}))
    services = {}
    loc.context = SimpleNamespace(
        recorder=SimpleNamespace(enabled=False),
        service=lambda name, cls: services.setdefault(name, cls()))
    return loc


def _wait(world, job):
    while job.poll() is JobState.RUNNING:
        world.substep()
    assert job.poll() is JobState.SUCCEEDED, job.error
    return job.result


def _settled_pile(tmp_path: Path):
    """The demo cell with 4 insoles, the pile settled: (config, devices, resources, camera)."""
    cfg = load_cell_config(derived_cell(4, tmp_path))
    devices, res = build_cell(cfg, SimClock(0.02), seed=3)
    cam = devices["camera"]
    cam = getattr(cam, "_inner", cam)
    for _ in range(400):
        cam.world.substep()
    return cfg, devices, res, cam


def test_area_of_interest_finds_the_parts_the_whole_frame_finds(tmp_path: Path):
    cfg, devices, res, cam = _settled_pile(tmp_path)
    try:
        world = cam.world
        st = cfg.stations["origin_bin"]
        pos, size = np.asarray(st.position, float), np.asarray(st.size, float)
        region = Region(tuple(pos - [size[0] / 2, size[1] / 2, 0]),
                        tuple(pos + [size[0] / 2, size[1] / 2, size[2]]))
        k = cam.intrinsics
        box = PixelBox.around(region_mask(k, cam.pose, region, margin=0.01), margin=AOI_MARGIN_PX)
        assert box.width * box.height < 0.35 * k.width * k.height     # most of the frame is not read
        # noise off: the two frames then differ only where the sub-window rasterises differently
        # (with noise, each draws its own realisation and a near-tie of pick patches may flip)
        cam.options = cam.options.model_copy(update={"noise": False})
        whole = _wait(world, cam.capture())
        part = _wait(world, cam.capture(roi=box))
        assert part.roi == box
        found_whole, n_whole = _localize().analyse(whole, region)
        found_part, n_part = _localize().analyse(part, region)
        assert n_whole == n_part >= 3
        assert len(found_whole) == len(found_part)
        for a in found_whole:   # the same parts (the order of near-equal areas may differ)
            b = min(found_part, key=lambda c: np.linalg.norm(c.centroid - a.centroid))
            assert np.linalg.norm(a.centroid - b.centroid) < 0.001
            assert np.linalg.norm(a.pick_point - b.pick_point) < 0.002
            assert a.pickable == b.pickable
            assert abs(a.exposed_area_m2 - b.exposed_area_m2) < 0.01 * a.exposed_area_m2
    finally:
        close_cell(devices, res)


def test_safety_judges_an_area_of_interest_frame_on_its_area():
    class Cam:
        kind = "camera"

        def __init__(self, frame):
            self.frame = frame

        def capture(self, roi=None):
            return CompletedJob("capture", self.frame)

    from drivers.types import CameraIntrinsics
    k = CameraIntrinsics(200, 100, 150.0, 150.0, 99.5, 49.5)
    depth = np.full((100, 200), np.nan, np.float32)
    depth[10:40, 20:60] = 1.2                    # 6 % of the frame, all of the box
    box = PixelBox(20, 10, 60, 40)
    sup = SafetySupervisor(None)
    for roi, ok in ((box, True), (None, False)):
        frame = DepthFrame(np.zeros((100, 200), np.uint8), depth, k, Pose((0, 0, 1), (0, 0, 0, 1)),
                           roi=roi)
        job = SafeCamera(Cam(frame), "camera", sup).capture(roi=box)
        while job.poll() is JobState.RUNNING:
            pass
        assert (job.poll() is JobState.SUCCEEDED) is ok, job.error
        if not ok:
            assert "empty frame" in str(job.error)


def _region(cfg, name):
    st = cfg.stations[name]
    pos, size = np.asarray(st.position, float), np.asarray(st.size, float)
    return Region(tuple(pos - [size[0] / 2, size[1] / 2, 0]),
                  tuple(pos + [size[0] / 2, size[1] / 2, size[2]]))


def test_network_area_of_interest_holds_its_window_and_finds_the_whole_frames_parts(tmp_path: Path):
    """With the network, the camera matches only the largest window the network is run on around
    the region: every window `Predictor.predict` cuts from a whole frame lies inside it, and the
    parts found are those of the whole frame."""
    pytest.importorskip("torch")
    from perception.window import region_pixels, window
    cfg, devices, res, cam = _settled_pile(tmp_path)
    try:
        world = cam.world
        cam.options = cam.options.model_copy(update={"noise": False})
        whole = _wait(world, cam.capture())
        loc = _localize({"segmenter": "maskrcnn"})
        loc.device = lambda name: cam
        net = loc._segmenter().config
        k = cam.intrinsics
        for name in ("origin_bin", "flipper_exit", "brush"):
            region = _region(cfg, name)
            box = loc._area_of_interest(region)
            assert box.width * box.height < 0.4 * k.width * k.height, name
            grown = region_pixels(k, cam.pose, region.lo, region.hi, grow=loc.params.network_pad)
            valid = grown & np.isfinite(whole.depth)
            scale = net.px_per_m / (k.fx / float(np.median(whole.depth[valid])))
            y0, y1, x0, x1 = window(valid, scale, net_hw=(net.min_size, net.max_size))
            assert box.u0 <= x0 and x1 <= box.u1 and box.v0 <= y0 and y1 <= box.v1, (name, box)
        region = _region(cfg, "origin_bin")
        part = _wait(world, cam.capture(roi=loc._area_of_interest(region)))
        found_whole, n_whole = loc.analyse(whole, region)
        found_part, n_part = loc.analyse(part, region)
        assert n_whole == n_part >= 3
        assert len(found_whole) == len(found_part)
        for a in found_whole:
            b = min(found_part, key=lambda c: np.linalg.norm(c.centroid - a.centroid))
            assert np.linalg.norm(a.centroid - b.centroid) < 0.002
            assert a.pickable == b.pickable
    finally:
        close_cell(devices, res)

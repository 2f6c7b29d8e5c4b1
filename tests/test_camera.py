"""Simulated Ensenso-like camera: projection round trip, noise model, latency, ground truth."""
from __future__ import annotations

import math

import numpy as np
import pybullet as p
import pytest

from drivers.job import Job
from drivers.types import JobState
from sim_drivers.devices.camera import SimDepthCamera, ensenso_n35_intrinsics, look_at_pose
from test_stations_fakeworld import FakeWorld


@pytest.fixture
def world():
    w = FakeWorld(seed=2)
    plane = p.createCollisionShape(p.GEOM_BOX, halfExtents=[1, 1, 0.01], physicsClientId=w.client)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[1, 1, 0.01], physicsClientId=w.client)
    p.createMultiBody(0, plane, vis, basePosition=(0, 0, -0.01), physicsClientId=w.client)
    yield w
    w.close()


def _sphere(w, pos, r=0.02):
    col = p.createCollisionShape(p.GEOM_SPHERE, radius=r, physicsClientId=w.client)
    vis = p.createVisualShape(p.GEOM_SPHERE, radius=r, rgbaColor=(1, 1, 1, 1), physicsClientId=w.client)
    return p.createMultiBody(0, col, vis, basePosition=pos, physicsClientId=w.client)


def test_intrinsics_are_stated_ensenso_n35_like():
    k = ensenso_n35_intrinsics(2)
    assert (k.width, k.height) == (640, 512)
    assert k.fx == pytest.approx(8e-3 / 10.6e-6)
    full = ensenso_n35_intrinsics(1)
    assert (full.width, full.height) == (1280, 1024)


def test_look_at_pose_axes():
    pose = look_at_pose((0, 0, 1.5), (0, 0, 0), up=(1, 0, 0))
    r = pose.rotation_matrix()
    assert np.allclose(r[:, 2], [0, 0, -1])          # optical axis down
    assert np.allclose(r[:, 1], [-1, 0, 0])          # image rows grow towards world -x
    assert np.allclose(np.cross(r[:, 0], r[:, 1]), r[:, 2])


@pytest.mark.parametrize("target", [(0.0, 0.0, 0.05), (0.25, -0.18, 0.1), (-0.3, 0.3, 0.0)])
def test_point_projects_to_the_right_pixel_and_back(world, target):
    cam = SimDepthCamera.on_world(world, SimDepthCamera.Options(
        noise=False, position=(0.05, -0.02, 1.4), look_at=(0.0, 0.0, 0.0)))
    r = 0.015
    body = _sphere(world, target, r)
    frame = cam.render()
    mask = cam.ground_truth(frame)["body_mask"] == body
    assert mask.sum() > 20
    v, u = np.nonzero(mask)
    m = np.linalg.inv(cam.pose.as_matrix())
    p_cam = m[:3, :3] @ np.asarray(target) + m[:3, 3]
    u_exp, v_exp = cam.intrinsics.project(p_cam)
    # the sphere's silhouette centre is the projected centre to within a pixel
    assert abs(u.mean() - u_exp) < 1.0 and abs(v.mean() - v_exp) < 1.0
    # back: the pixel nearest the projection deprojects onto the sphere's front surface
    ui, vi = int(round(u_exp)), int(round(v_exp))
    back = cam.intrinsics.deproject(ui, vi, float(frame.depth[vi, ui]))
    world_pt = cam.pose.as_matrix() @ np.append(back, 1.0)
    assert np.linalg.norm(world_pt[:3] - np.asarray(target)) == pytest.approx(r, abs=1.5e-3)
    # and DepthFrame.points_world agrees for the whole sphere mask
    pts = frame.points_world(mask)
    d = np.linalg.norm(pts - np.asarray(target), axis=1)
    assert np.median(d) == pytest.approx(r, abs=2e-3)


def test_depth_noise_grows_with_distance_and_edges_go_missing(world):
    near_cam = SimDepthCamera.on_world(world, SimDepthCamera.Options(position=(0, 0, 0.8), look_at=(0, 0, 0)))
    far_cam = SimDepthCamera.on_world(world, SimDepthCamera.Options(position=(0, 0, 2.0), look_at=(0, 0, 0)),
                                      name="cam2")
    stds = []
    for cam, h in ((near_cam, 0.8), (far_cam, 2.0)):
        f = cam.render()
        centre = f.depth[200:300, 270:370]
        stds.append(np.nanstd(centre))
        assert np.nanmean(centre) == pytest.approx(h, abs=0.01)
    assert stds[1] > 3 * stds[0]          # ~ z^2: (2.0/0.8)^2 = 6.25
    # a box on the floor: its vertical step makes missing pixels along the silhouette
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.06, 0.06, 0.05], physicsClientId=world.client)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[0.06, 0.06, 0.05], physicsClientId=world.client)
    p.createMultiBody(0, col, vis, basePosition=(0, 0, 0.05), physicsClientId=world.client)
    f = near_cam.render()
    gt = near_cam.ground_truth(f)["body_mask"]
    box = gt == gt[256, 320]
    edge = box ^ np.roll(box, 1, axis=1)
    assert np.isnan(f.depth[edge]).mean() > 0.5
    assert np.isnan(f.depth[200:300, 270:370]).mean() < 0.05


def test_capture_is_a_job_with_sim_time_latency(world):
    cam = SimDepthCamera.on_world(world)
    job = cam.capture()
    assert isinstance(job, Job) and job.poll() is JobState.RUNNING
    t0 = world.time
    lat = cam.options.exposure_s + cam.options.processing_s
    while world.time < t0 + lat - 2 * world.dt_phys:
        world.substep()
        assert job.poll() is JobState.RUNNING
    for _ in range(4):
        world.substep()
    assert job.poll() is JobState.SUCCEEDED
    frame = job.result
    assert frame.stamp == pytest.approx(t0 + cam.options.exposure_s, abs=world.dt_phys)
    assert frame.image.dtype == np.uint8 and frame.depth.dtype == np.float32
    # cancelled jobs never deliver
    job2 = cam.capture()
    job2.cancel()
    world.run(lat + 0.05)
    assert job2.poll() is JobState.CANCELLED and job2.result is None


def test_injected_disconnect_fails_capture(world):
    cam = SimDepthCamera.on_world(world)
    world.faults["camera.disconnected"] = True
    job = cam.capture()
    assert job.poll() is JobState.FAILED and "does not answer" in str(job.error)


def test_camera_is_created_from_the_cell_config_like_any_adapter():
    """`sim.camera` through the registry, on the shared world of the cell's resources."""
    from cell.clock import SimClock
    from drivers.registry import CellResources, create_device

    cfg = {"seed": 4, "world": {"physics_hz": 250, "scene": {"parts": {"insole": 2}}}}
    res = CellResources(SimClock(), cfg, seed=4)
    try:
        cam = create_device("camera", "sim.camera", {"exposure_s": 0.02}, res)
        assert cam.intrinsics.width == 640
        job = cam.capture()
        for _ in range(40):
            res.clock.wait_tick(0.02)
        assert job.poll() is JobState.SUCCEEDED
        gt = cam.ground_truth(job.result)
        seen = {gt["part_ids"][b] for b in np.unique(gt["body_mask"]) if b in gt["part_ids"]}
        assert seen == {"insole_0", "insole_1"}       # the default pose sees the origin bin
        with pytest.raises(Exception, match="exposur"):
            create_device("camera", "sim.camera", {"exposur_s": 0.02}, res)
    finally:
        res.close()


def _until_done(world, job, limit=2.0):
    t0 = world.time
    while job.poll() is JobState.RUNNING:
        assert world.time - t0 < limit
        world.substep()
    return world.time - t0


def test_area_of_interest_capture_renders_only_the_box_and_matches_the_whole_frame(world):
    from drivers.types import PixelBox

    for x, y in ((0.1, 0.05), (-0.1, 0.0), (0.05, -0.12)):
        _sphere(world, (x, y, 0.03))
    cam = SimDepthCamera.on_world(world, SimDepthCamera.Options(position=(0, 0, 1.2),
                                                                look_at=(0, 0, 0), noise=False))
    whole = cam.capture()
    t_whole = _until_done(world, whole)
    box = PixelBox(200, 150, 440, 350)
    part = cam.capture(roi=box)
    t_part = _until_done(world, part)
    a, b = whole.result, part.result
    assert b.roi == box and a.roi is None
    assert b.depth.shape == a.depth.shape and b.intrinsics == a.intrinsics   # full size, same camera
    rows, cols = box.slices()
    outside = np.ones(a.depth.shape, bool)
    outside[rows, cols] = False
    assert np.isnan(b.depth[outside]).all() and not b.image[outside].any()
    both = np.isfinite(a.depth[rows, cols]) & np.isfinite(b.depth[rows, cols])
    assert both.mean() > 0.9
    # a sub-window of the same camera: the same surfaces to within rasterisation at edges
    assert np.max(np.abs(a.depth[rows, cols][both] - b.depth[rows, cols][both])) < 1e-4
    assert np.mean(np.abs(a.image[rows, cols].astype(int) - b.image[rows, cols]) > 8) < 0.05
    truth = cam.ground_truth(b)["body_mask"]
    assert (truth[outside] == -1).all() and (truth[rows, cols] >= 0).any()
    # matching a quarter of the image takes less of the processing time
    o = cam.options
    share = box.width * box.height / (a.depth.size)
    expect = o.exposure_s + o.processing_s * (o.processing_fixed_share
                                              + (1 - o.processing_fixed_share) * share)
    assert t_part == pytest.approx(expect, abs=2 * world.dt_phys) and t_part < t_whole - 0.2
    # a box off the image is refused, one partly off it is clipped
    off = cam.capture(roi=PixelBox(700, 600, 800, 700))
    assert off.poll() is JobState.FAILED and "outside the image" in str(off.error)
    edge = cam.capture(roi=PixelBox(600, 500, 700, 600))
    _until_done(world, edge)
    assert edge.result.roi == PixelBox(600, 500, 640, 512)


def test_pixel_box_and_cropped_frame():
    from drivers.types import DepthFrame, PixelBox, Pose

    with pytest.raises(ValueError, match="empty"):
        PixelBox(5, 5, 5, 9)
    mask = np.zeros((40, 60), bool)
    mask[10:20, 30:45] = True
    assert PixelBox.around(mask) == PixelBox(30, 10, 45, 20)
    assert PixelBox.around(mask, margin=20) == PixelBox(10, 0, 60, 40)      # clipped to the image
    assert PixelBox.around(np.zeros((4, 4), bool)) is None
    k = ensenso_n35_intrinsics(2)
    rng = np.random.default_rng(1)
    depth = (1.2 + 0.1 * rng.random((k.height, k.width))).astype(np.float32)
    frame = DepthFrame(np.zeros((k.height, k.width), np.uint8), depth, k,
                       Pose((0.1, 0.2, 1.3), (1.0, 0.0, 0.0, 0.0)))
    box = PixelBox(100, 80, 260, 200)
    sub = frame.cropped(box)
    m = np.zeros(depth.shape, bool)
    m[100:150, 120:240] = True
    rows, cols = box.slices()
    # the same pixels give the same world points through the shifted principal point
    assert np.allclose(sub.points_world(m[rows, cols]), frame.points_world(m), atol=1e-9)

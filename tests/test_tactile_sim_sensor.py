"""sim.tactile in the sort-and-pack world: a pattern-augmented cube squeezed by the Hand-E-like
gripper is seen by the simulated GelSight Mini, identified and located; latency and faults."""
import numpy as np
import pybullet as p
import pytest
import trimesh
import yaml

from cell.clock import SimClock
from drivers.errors import DeviceTimeout, Disconnected
from drivers.registry import CellResources, create_device
from drivers.types import JobState, Pose
from tactile.augment import augment
from tactile.identify import Identifier, imprint_mask
from tactile.patterns import PatternParams, generate
from tactile.refine import refine


def run(clock, job, ticks=100):
    for _ in range(ticks):
        if job.poll() is not JobState.RUNNING:
            return job
        clock.wait_tick(0.02)
    return job


@pytest.fixture(scope="module")
def cell():
    cfg = yaml.safe_load(open("cells/sortpack_sim.yaml"))
    cfg["world"]["scene"] = None
    clock = SimClock()
    res = CellResources(clock, cfg, seed=1)
    grip = create_device("gripper", "sim.gripper", {}, res)
    tac = create_device("tactile", "sim.tactile", {}, res)
    yield clock, grip, tac
    res.close()


def test_grasped_pattern_is_identified_and_located(cell):
    clock, grip, tac = cell
    w = tac.world
    lib = generate(PatternParams(size=60), seed=2)
    # no contact: the frame is the reference (plus noise), no imprint
    job = run(clock, tac.capture())
    assert job.state is JobState.SUCCEEDED
    assert not imprint_mask(job.result.image, tac.reference_frame()).any()
    assert run(clock, grip.move_to(0.05, 0.15, 60)).state is JobState.SUCCEEDED
    cube = trimesh.creation.box((0.0302,) * 3)
    cube.apply_translation((0, 0, 0.0151))
    aug, _ = augment(cube, lib.triangles_mm(7), face="-x")
    m = tac.sensor_matrix()
    x_s, y_s, z_s = m[:3, 0], m[:3, 1], m[:3, 2]
    gel_closed = w.tcp_pose()[:3, 3] - z_s * 0.0151
    rot = np.column_stack([z_s, np.cross(-y_s, z_s), -y_s])  # part -x face towards the gel
    shift = 0.0012                                            # part 1.2 mm along x_s
    centre = gel_closed + z_s * 0.0151 + (-y_s) * (0.0035 - 0.0151) + x_s * shift
    vis = p.createVisualShape(p.GEOM_MESH, vertices=(aug.vertices - [0, 0, 0.0151]).tolist(),
                              indices=aug.faces.ravel().tolist(), physicsClientId=w.client)
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.0151] * 3, physicsClientId=w.client)
    m4 = np.eye(4)
    m4[:3, :3] = rot
    body = p.createMultiBody(0, col, vis, basePosition=centre.tolist(),
                             baseOrientation=Pose.from_matrix(m4).quaternion,
                             physicsClientId=w.client)
    try:
        job = run(clock, grip.move_to(0.0, 0.05, 60))
        assert job.state is JobState.SUCCEEDED and job.result.object_detected
        t0 = w.time
        cap = tac.capture()
        assert cap.poll() is JobState.RUNNING      # a frame takes a frame period + transfer
        run(clock, cap)
        assert cap.state is JobState.SUCCEEDED
        assert w.time - t0 >= 0.015
        frame = cap.result
        assert frame.image.shape == (240, 320, 3) and frame.mm_per_pixel == pytest.approx(0.0634)
        # the gel sinks by the pad's contact force on 150 N/mm (60 N: 0.4 mm); the gripper
        # regulates the mean of the two pads at 60 N, and pybullet splits it unevenly (and
        # step to step differently) between them against a fixed body
        assert 0.2 < frame.height_map.max() < 0.7
        mask = imprint_mask(frame.image, tac.reference_frame())
        match = Identifier(lib).identify(mask)
        assert match.pattern_id == 7
        reg = refine(mask, frame.height_map, match, lib, frame.mm_per_pixel)
        assert reg.pattern_centre_mm() == pytest.approx([shift * 1e3, 0.0], abs=0.1)
    finally:
        p.removeBody(body, physicsClientId=w.client)


def test_faults(cell):
    clock, _, tac = cell
    tac.world.faults["tactile_disconnected"] = True
    job = tac.capture()
    assert job.state is JobState.FAILED and isinstance(job.error, Disconnected)
    del tac.world.faults["tactile_disconnected"]
    tac.world.faults["tactile_timeout"] = True
    job = run(clock, tac.capture(), ticks=60)
    assert job.state is JobState.FAILED and isinstance(job.error, DeviceTimeout)
    del tac.world.faults["tactile_timeout"]

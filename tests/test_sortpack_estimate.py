"""The depth camera's estimate of the sort-and-pack parts before the grasp
(perception/sortpack_pose.py, EstimatePartPose): against the simulator's truth on seeded scenes of
cells/sortpack_sim.yaml, the parts' symmetry resolved by the feeding convention, and the typed
errors (nothing seen, area hidden, unknown shape) on synthetic top-down frames."""
import math

import numpy as np
import py_trees
import pytest
import yaml
from py_trees.common import Status

import behaviors.sortpack as sp
from cell.clock import SimClock
from cell.context import RunContext
from drivers.interfaces import DepthCamera
from drivers.job import CompletedJob
from drivers.types import DepthFrame
from perception import sortpack_pose as spp
from sim_drivers.devices.camera import ensenso_n35_intrinsics, look_at_pose
from tactile.augment import write_labels
from executive_fakes import tick_until_done as _tick

CAM = (-0.45, -0.15, 0.70)
LO, HI = (-0.52, -0.32, 0.0), (-0.38, 0.04, 0.08)
STAIRS_GRASP = np.array([[0.0, -1.0, 0.0, 0.0154], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0]])        # tall step, pattern on -y (the scene's)


@pytest.fixture(scope="module")
def catalogue():
    return spp.catalogue_from_labels([{"part": "cube", "grasp_frame": np.eye(4).tolist()},
                                      {"part": "cylinder", "grasp_frame": np.eye(4).tolist()},
                                      {"part": "stairs", "grasp_frame": STAIRS_GRASP.tolist()}])


# --- synthetic top-down frames: exact footprints, a pinhole camera looking straight down ---------

def _height(name, q):
    """Top height (m) of a part at part-frame XY points q (Nx2), 0 outside."""
    x, y = q[:, 0], q[:, 1]
    if name == "cube":
        return np.where((abs(x) <= 0.0151) & (abs(y) <= 0.0151), 0.0302, 0.0)
    if name == "cylinder":
        return np.where(np.hypot(x, y) <= 0.0151, 0.0302, 0.0)
    if name == "stairs":        # three 15.4 mm steps, 10 / 20 / 30 mm, tall at +x
        inside = (abs(x) <= 0.0231) & (abs(y) <= 0.01015)
        step = np.clip(np.floor((x + 0.0231) / 0.0154), 0, 2)
        return np.where(inside, 0.01 * (step + 1), 0.0)
    if name == "plate":         # a 60 x 60 x 10 mm plate: no known part
        return np.where((abs(x) <= 0.03) & (abs(y) <= 0.03), 0.01, 0.0)
    if name == "post":          # a 150 mm post (the arm's wrist in the view)
        return np.where((abs(x) <= 0.02) & (abs(y) <= 0.02), 0.15, 0.0)
    raise KeyError(name)


def synthetic_frame(parts, noise=0.0003, seed=0):
    """A DepthFrame of the table (z = 0) with `parts` [(name, x, y, yaw)] seen from CAM."""
    k = ensenso_n35_intrinsics(2)
    pose = look_at_pose(CAM, (CAM[0], CAM[1], 0.0), (1.0, 0.0, 0.0))
    r = pose.rotation_matrix()
    v, u = np.mgrid[0:k.height, 0:k.width].astype(float)
    ray = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1).reshape(-1, 3) @ r.T
    top = np.zeros(len(ray))
    for name, x0, y0, yaw in parts:   # a surface at height h is seen where the ray meets it
        c, s = math.cos(yaw), math.sin(yaw)
        for h in (0.15, 0.0302, 0.03, 0.02, 0.01):
            t = (CAM[2] - h) / -ray[:, 2]
            xy = np.asarray(CAM[:2]) + ray[:, :2] * t[:, None] - (x0, y0)
            q = np.stack([c * xy[:, 0] + s * xy[:, 1], -s * xy[:, 0] + c * xy[:, 1]], 1)
            hit = np.isclose(_height(name, q), h) & (top < h)
            top[hit] = h
    depth = (CAM[2] - top).reshape(k.height, k.width)   # the optical axis is straight down
    depth = depth + np.random.default_rng(seed).normal(0, noise, depth.shape)
    return DepthFrame(np.zeros(depth.shape, np.uint8), depth.astype(np.float32), k, pose)


def _estimate(frame, cat, heading=0.0):
    return spp.estimate_parts(frame, LO, HI, list(cat.shapes), cat.grasp_heading(), heading)


# --- symmetry and the feeding convention ----------------------------------------------------------

def test_symmetric_and_asymmetric_yaws(catalogue):
    # cube turned 80 deg: its square footprint says -10 deg as well, the convention (0 deg)
    # takes that; the stairs turned 170 deg: its steps tell it from -10 deg; the cylinder's yaw
    # cannot be seen: the convention's
    parts = [("cube", -0.455, -0.25, math.radians(80)), ("cylinder", -0.44, -0.15, 0.3),
             ("stairs", -0.46, -0.06, math.radians(170))]
    found, rejected = _estimate(synthetic_frame(parts), catalogue)
    assert not rejected
    by = {e.part: e for e in found}
    assert set(by) == {"cube", "cylinder", "stairs"}
    for name, x, y, _ in parts:
        assert by[name].pose.position[:2] == pytest.approx((x, y), abs=0.0012), name
    assert math.degrees(by["cube"].yaw) == pytest.approx(-10.0, abs=1.0)
    assert by["cube"].candidates == 4 and by["cube"].yaw_observable
    assert math.degrees(by["stairs"].yaw) % 360 == pytest.approx(170.0, abs=1.0)
    assert by["stairs"].candidates == 1
    assert not by["cylinder"].yaw_observable and by["cylinder"].yaw == pytest.approx(0.0, abs=1e-9)
    # another convention turns the cube's answer, not the stairs'
    found, _ = _estimate(synthetic_frame(parts), catalogue, heading=math.radians(90))
    by = {e.part: e for e in found}
    assert math.degrees(by["cube"].yaw) == pytest.approx(80.0, abs=1.0)
    assert math.degrees(by["stairs"].yaw) % 360 == pytest.approx(170.0, abs=1.0)


def test_a_stripe_of_missing_pixels_across_the_stairs_is_bridged(catalogue):
    frame = synthetic_frame([("stairs", -0.46, -0.06, 0.2)])
    d = frame.depth.copy()
    # 10 mm of the lowest step lost (NaN): the arm hid such a strip before it waited aside
    pts = frame.points_world()
    bad = np.zeros(d.shape, bool)
    v, u = np.nonzero(np.isfinite(d))
    c, s = math.cos(0.2), math.sin(0.2)
    q = (pts[:, 0] + 0.46) * c + (pts[:, 1] + 0.06) * s
    bad[v[q < -0.013], u[q < -0.013]] = True
    d[bad] = np.nan
    frame = DepthFrame(frame.image, d, frame.intrinsics, frame.camera_pose)
    (e,), _ = _estimate(frame, catalogue)
    assert e.part == "stairs"
    assert e.pose.position[:2] == pytest.approx((-0.46, -0.06), abs=0.0015)
    assert e.yaw == pytest.approx(0.2, abs=math.radians(1.5))


# --- typed errors ---------------------------------------------------------------------------------

def test_typed_errors(catalogue):
    with pytest.raises(spp.NoPartSeen, match="no part on the pick area"):
        _estimate(synthetic_frame([]), catalogue)
    with pytest.raises(spp.AreaOccluded, match="hides it"):
        _estimate(synthetic_frame([("cube", -0.45, -0.25, 0.0), ("post", -0.45, -0.12, 0.0)]),
                  catalogue)
    with pytest.raises(spp.UnknownShape, match="matches no known part"):
        _estimate(synthetic_frame([("plate", -0.45, -0.15, 0.0)]), catalogue)
    # an unknown blob beside a known part is reported, the part still found
    found, rejected = _estimate(synthetic_frame([("plate", -0.45, -0.15, 0.0),
                                                 ("cube", -0.45, -0.27, 0.1)]), catalogue)
    assert [e.part for e in found] == ["cube"] and len(rejected) == 1
    with pytest.raises(ValueError, match="different grasp frames"):
        spp.catalogue_from_labels([{"part": "cube", "grasp_frame": np.eye(4).tolist()},
                                   {"part": "cube", "grasp_frame": STAIRS_GRASP.tolist()}])


# --- the behaviour --------------------------------------------------------------------------------

class FakeCamera(DepthCamera):
    def __init__(self, frame):
        super().__init__("camera")
        self.frame = frame

    def capture(self):
        return CompletedJob("capture", self.frame)

    @property
    def intrinsics(self):
        return self.frame.intrinsics

    @property
    def pose(self):
        return self.frame.camera_pose


def _behaviour(tmp_path, frame):
    py_trees.blackboard.Blackboard.clear()
    labels = tmp_path / "labels.json"
    write_labels(labels, [{"pattern_id": 7, "part": "cube", "grasp_frame": np.eye(4).tolist()},
                          {"pattern_id": 862, "part": "stairs", "grasp_frame": STAIRS_GRASP.tolist()}])
    stations = {"pick_table": {"position": [-0.45, -0.14, 0.0], "size": [0.14, 0.36, 0.08]}}
    ctx = RunContext({"camera": FakeCamera(frame), "arm": object()}, SimClock(), stations=stations,
                     seed=0)
    n = sp.EstimatePartPose("EstimatePartPose", sp.EstimatePartPose.Params(labels=str(labels)), ctx)
    return n




def test_behaviour_writes_the_grasp_frame_of_the_next_part_and_fails_on_an_empty_area(tmp_path):
    bb = py_trees.blackboard.Blackboard
    frame = synthetic_frame([("cube", -0.45, -0.25, 0.2), ("stairs", -0.46, -0.06, 0.5)])
    n = _behaviour(tmp_path, frame)
    assert _tick(n) == Status.SUCCESS
    t = bb.get("/target")                      # the cube first (lowest y): its part frame
    assert t.position[:2] == pytest.approx((-0.45, -0.25), abs=0.0012)
    assert sp._yaw(t) == pytest.approx(0.2, abs=math.radians(1.0))
    assert bb.get("/index") == 1 and bb.get("/empty") is False
    # the cube is still there (say its grasp failed): the stairs comes first now; its grasp frame
    # is 15.4 mm along its x from its centre, turned 90 deg
    n = sp.EstimatePartPose("EstimatePartPose", n.params, n.context)
    assert _tick(n) == Status.SUCCESS
    t = bb.get("/target")
    c, s = math.cos(0.5), math.sin(0.5)
    assert t.position[:2] == pytest.approx((-0.46 + 0.0154 * c, -0.06 + 0.0154 * s), abs=0.0015)
    assert sp._yaw(t) == pytest.approx(0.5 + math.pi / 2, abs=math.radians(1.0))
    assert bb.get("/index") == 2 and len(bb.get("/tried")) == 2
    n = _behaviour(tmp_path, synthetic_frame([]))
    assert _tick(n) == Status.FAILURE and "no part on the pick area" in n.failure_reason
    assert bb.get("/empty") is True and bb.get("/index") == 1


# --- against the simulator's truth on the cell's scene --------------------------------------------

@pytest.mark.parametrize("seed", [0, 3])
def test_estimate_against_the_truth_of_seeded_scenes(tmp_path, seed):
    from sim_drivers.devices.camera import SimDepthCamera
    from sim_drivers.world import SimWorld
    from tactile.augment import read_labels

    cell = yaml.safe_load(open("cells/sortpack_sim.yaml"))
    wc = dict(cell["world"])
    scn = dict(wc["scene"])
    scn["patterned"] = dict(scn["patterned"], labels_file=str(tmp_path / "labels.json"))
    wc["scene"] = scn
    w = SimWorld(wc, SimClock(), seed=seed, stations=cell["stations"])
    try:
        cam = SimDepthCamera.on_world(w, SimDepthCamera.Options(**cell["devices"]["camera"]["options"]))
        cat = spp.catalogue_from_labels(list(read_labels(tmp_path / "labels.json").values()))
        st = cell["stations"]["pick_table"]
        lo = (st["position"][0] - st["size"][0] / 2, st["position"][1] - st["size"][1] / 2, 0.0)
        hi = (st["position"][0] + st["size"][0] / 2, st["position"][1] + st["size"][1] / 2, 0.08)
        found, rejected = spp.estimate_parts(cam.render(), lo, hi, list(cat.shapes),
                                             cat.grasp_heading(), 0.0)
        assert not rejected
        truth = {pt.model.name: pt.pose() for pt in w.scene.parts.values()}
        assert sorted(e.part for e in found) == sorted(truth)
        for e in found:
            tp = truth[e.part]
            # the parts lie where the seed put them, not at their stations
            assert np.linalg.norm(np.subtract(e.pose.position[:2], tp.position[:2])) < 0.0015
            if e.yaw_observable:
                r = tp.rotation_matrix()
                dyaw = math.remainder(e.yaw - math.atan2(r[1, 0], r[0, 0]), 2 * math.pi)
                assert abs(math.degrees(dyaw)) < 1.0, e.part
    finally:
        w.close()


def test_a_regrasp_follows_the_same_part_where_the_failed_grasp_left_it(tmp_path):
    bb = py_trees.blackboard.Blackboard
    n = _behaviour(tmp_path, synthetic_frame([("cube", -0.45, -0.25, 0.2), ("stairs", -0.46, -0.06, 0.5)]))
    assert _tick(n) == Status.SUCCESS and bb.get("/estimate").part == "cube"
    # the failed grasp pushed the cube 6 mm and turned it 4 deg: the regrasp goes there, it does
    # not count as another part tried, and does not move on to the stairs
    moved = synthetic_frame([("cube", -0.444, -0.25, 0.2 + math.radians(4)), ("stairs", -0.46, -0.06, 0.5)])
    params = sp.EstimatePartPose.Params(labels=n.params.labels, count=False, follow=True)
    n.context.devices["camera"].frame = moved
    n2 = sp.EstimatePartPose("EstimatePartPose", params, n.context)
    assert _tick(n2) == Status.SUCCESS
    t = bb.get("/target")
    assert t.position[:2] == pytest.approx((-0.444, -0.25), abs=0.0012)
    assert sp._yaw(t) == pytest.approx(0.2 + math.radians(4), abs=math.radians(1.0))
    assert bb.get("/index") == 1 and len(bb.get("/tried")) == 1
    # gone (fell off, or taken): a clear failure, not the next part
    n.context.devices["camera"].frame = synthetic_frame([("stairs", -0.46, -0.06, 0.5)])
    n3 = sp.EstimatePartPose("EstimatePartPose", params, n.context)
    assert _tick(n3) == Status.FAILURE and "no longer within 30 mm" in n3.failure_reason

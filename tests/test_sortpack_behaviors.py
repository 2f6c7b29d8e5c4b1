"""Sort-and-pack behaviours on fake devices (interfaces only): a cube held with an unknown in-hand
offset is identified from its simulated imprint, refined, brought over its box and inserted;
without refinement it jams; Insert's search motion recovers a small miss."""
import math

import numpy as np
import py_trees
import pytest
from py_trees.common import Status

import behaviors.sortpack as sp
from cell.clock import SimClock
from cell.context import RunContext
from drivers.interfaces import Arm, Gripper, TactileSensor
from drivers.job import CompletedJob
from drivers.types import ArmState, ContactResult, GripperState, Pose, TactileFrame, Wrench
from tactile import gelsight_sim as gs
from tactile.patterns import PatternParams, generate
from executive_fakes import tick_until_done as tick

CUBE = 0.0302
LIB = generate(PatternParams(size=80), seed=5)
BOX = (-0.45, 0.20, 0.05)   # hole centre at the box top


class FakeWorld:
    """The held part's true offset along x_tool, the hole, and a record of the descents."""

    def __init__(self, y_true: float, hole: float = 0.0316, pattern: int = 12):
        self.y_true, self.hole, self.pattern = y_true, hole, pattern
        self.tcp = Pose.from_xyz_rpy(-0.45, -0.15, 0.3, math.pi, 0, 0)
        self.descents = []
        self.path = [self.tcp]

    def __setattr__(self, name, value):
        if name == "tcp" and "path" in self.__dict__:
            self.path.append(value)
        super().__setattr__(name, value)

    def part_xy(self, tcp: Pose) -> np.ndarray:
        return tcp.transform_point((self.y_true, 0.0, 0.0))[:2]


class FakeArm(Arm):
    """Kinematics-faithful fake: its "joint space" is the TCP pose's (x, y, z, roll, pitch, yaw),
    so inverse_kinematics, move_joints and forward_kinematics agree; guarded moves go along any
    direction and stop where the held part's bottom meets the shadow box (when it is over the
    box and does not fit the hole) or the hole floor, the table, or at max_distance."""

    TABLE_Z = 0.0
    PART_BELOW_TCP = CUBE - 0.004          # grasp 4 mm below the part top (GraspParams default)
    HOLE_DEPTH = 0.025

    def __init__(self, w):
        super().__init__("arm")
        self.w = w
        self.moves: list[str] = []

    def _q(self, pose: Pose) -> tuple:
        return tuple(float(v) for v in (*pose.position, *pose.rpy()))

    def state(self):
        return ArmState(self.w.tcp, self._q(self.w.tcp), (0.0,) * 6, 0.0, False)

    def move_linear(self, pose, speed, accel):
        self.moves.append("linear")
        self.w.tcp = pose
        return CompletedJob("move")

    def move_joints(self, q, speed, accel):
        self.moves.append("joints")
        self.w.tcp = self.forward_kinematics(q)
        return CompletedJob("j")

    def inverse_kinematics(self, pose, seed=None):
        return np.array(self._q(pose))

    def forward_kinematics(self, q):
        return Pose.from_xyz_rpy(*[float(v) for v in q])

    def _floor_below(self, tcp: Pose) -> tuple[float, bool]:
        """z of whatever the part's bottom meets first going down, and whether it is a jam."""
        err = np.abs(self.w.part_xy(tcp) - BOX[:2])
        over_box = np.all(err < 0.045)
        if not over_box:
            return self.TABLE_Z, True
        if np.all(err + CUBE / 2 <= self.w.hole / 2):
            return BOX[2] - self.HOLE_DEPTH, False
        return BOX[2], True

    def guarded_move(self, direction, speed, max_distance, force_threshold):
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        travelled = max_distance
        contact = False
        if d[2] < -0.99:                      # straight down: the part may land on something
            floor, jam = self._floor_below(self.w.tcp)
            room = self.w.tcp.position[2] - self.PART_BELOW_TCP - floor
            if room < max_distance:
                travelled, contact = max(room, 0.0), True
                if jam:
                    self.w.descents.append(False)
            if not contact or not jam:
                self.w.descents.append(True)
        self.w.tcp = Pose(tuple(np.asarray(self.w.tcp.position) + d * travelled),
                          self.w.tcp.quaternion)
        force = 12.0 if contact else 0.0
        return CompletedJob("guarded", ContactResult(contact, self.w.tcp,
                                                     Wrench((0, 0, force)), travelled))

    def execute_trajectory(self, trajectory): raise AssertionError("no planning in this cell")
    def force_path(self, *a, **k): raise AssertionError("not used by sort-and-pack")
    def stop(self): pass


class FakeGripper(Gripper):
    def __init__(self, w):
        super().__init__("gripper")
        self.width = 0.045

    def move_to(self, width, speed=0.05, force=60.0):
        self.width = max(width, CUBE)
        return CompletedJob("grip", self.state())

    def state(self):
        return GripperState(self.width, self.width <= CUBE + 1e-9, False)


class FakeTactile(TactileSensor):
    """Renders the imprint of the held cube's pattern with the true in-hand offset."""

    def __init__(self, w, gripper):
        super().__init__("tactile")
        self.w, self.g, self.rng = w, gripper, np.random.default_rng(0)

    def capture(self):
        if self.g.width > CUBE + 1e-6:   # open: nothing touches the gel
            img = gs.render(np.zeros((240, 320)), gs.MM_PER_PIXEL, self.rng)
            return CompletedJob("cap", TactileFrame(img, np.zeros((240, 320), np.float32), gs.MM_PER_PIXEL))
        # sensor x_s = x_tool: the pattern centre is at x_s = y_true; top edge 4 mm above centre
        d = gs.pattern_face_depth(LIB.triangles_mm(self.w.pattern), (self.w.y_true * 1e3, 0.5),
                                  0.0, -4.0, shape=(960, 1280), mm_per_pixel=gs.MM_PER_PIXEL / 4)
        img, h = gs.simulate_capture(d, self.rng, supersample=4)
        return CompletedJob("cap", TactileFrame(img, h, gs.MM_PER_PIXEL))




def make(w):
    py_trees.blackboard.Blackboard.clear()  # the blackboard is process-global
    grip = FakeGripper(w)
    devices = {"arm": FakeArm(w), "gripper": grip, "tactile": FakeTactile(w, grip)}
    stations = {"pick_area": {"position": [-0.45, -0.15, 0.05]},
                "shadow_box": {"position": list(BOX)}}
    ctx = RunContext(devices, SimClock(), stations=stations, seed=3)
    ctx.services["tactile.library::1095:0"] = (LIB, __import__("tactile.identify", fromlist=["x"]).Identifier(LIB))
    return ctx


def node(cls, ctx, **params):
    return cls(cls.behavior_name, cls.Params(**params), ctx)


def run_job(y_true, hole, use_refinement=True, search_points=8):
    w = FakeWorld(y_true, hole)
    ctx = make(w)
    seq = [node(sp.TactileReference, ctx), node(sp.Grasp, ctx), node(sp.TactileIdentify, ctx),
           node(sp.Refine, ctx), node(sp.MoveToShadowBox, ctx, use_refinement=use_refinement),
           node(sp.Insert, ctx, search_points=search_points), node(sp.Release, ctx)]
    for n in seq:
        st = tick(n)
        if st != Status.SUCCESS:
            return n, ctx, w
    return None, ctx, w


def test_refined_insertion_succeeds_where_the_unrefined_one_jams():
    failed, ctx, w = run_job(0.0021, 0.0307)
    assert failed is None, failed and failed.failure_reason
    ident = [d for k, d in ctx.events if k == "identified"][0]
    assert ident["pattern_id"] == 12 and ident["label"] == "pattern-12"
    refined = [d for k, d in ctx.events if k == "refined"][0]
    assert refined["y_ref_mm"] == pytest.approx(2.1, abs=0.1)
    assert w.descents == [True]
    # the shared transit (behaviors/motion.py): every move across the cell is made at the transit
    # height, never dragging the part across the table or the box
    for a, b in zip(w.path, w.path[1:]):
        if np.linalg.norm(np.subtract(b.position[:2], a.position[:2])) > 0.01:
            assert min(a.position[2], b.position[2]) >= sp.SortPackMotion().transit_z - 1e-6
    failed, ctx, w = run_job(0.0021, 0.0307, use_refinement=False)
    assert isinstance(failed, sp.Insert) and "jammed" in failed.failure_reason
    assert len(w.descents) == 1 + 8          # first try, then one search round


def test_search_motion_recovers_a_small_miss():
    # unrefined with a 0.7 mm offset in a 31.6 mm hole (0.7 mm allowance): the first descent just
    # fits; with 0.9 mm it jams and the 0.8 mm search circle brings it in
    failed, ctx, w = run_job(0.0009, 0.0316, use_refinement=False)
    assert failed is None
    assert w.descents[0] is False and w.descents[-1] is True
    assert [k for k, _ in ctx.events].count("jam") == 1


def test_identify_without_reference_or_imprint_fails_clearly():
    w = FakeWorld(0.0, 0.0316)
    ctx = make(w)
    n = node(sp.TactileIdentify, ctx)
    assert tick(n) == Status.FAILURE and "reference" in n.failure_reason
    tick(node(sp.TactileReference, ctx))
    n = node(sp.TactileIdentify, ctx)            # fingers open: no imprint
    assert tick(n) == Status.FAILURE and "no pattern imprint" in n.failure_reason


def test_select_pick_walks_the_stations_then_fails():
    w = FakeWorld(0.0, 0.0316)
    ctx = make(w)
    ctx.stations.update({"pick_1": {"position": [-0.45, -0.25, 0.0]},
                         "pick_3": {"position": [-0.45, -0.05, 0.0], "rpy_deg": [180, 0, 90]}})
    targets = []
    for _ in range(2):
        n = node(sp.SelectPick, ctx, stations=["pick_1", "pick_3"])
        assert tick(n) == Status.SUCCESS
        targets.append(py_trees.blackboard.Blackboard.get("/target"))
    assert py_trees.blackboard.Blackboard.get("/index") == 2
    assert targets[0].position == pytest.approx((-0.45, -0.25, 0.0))
    assert math.degrees(sp._yaw(targets[1])) == pytest.approx(90.0)
    n = node(sp.SelectPick, ctx, stations=["pick_1", "pick_3"])
    assert tick(n) == Status.FAILURE and "all 2 pick stations used" in n.failure_reason


def test_insert_start_puts_the_part_frame_on_the_hole_for_a_turned_grasp_frame():
    # the stairs: held in its grasp frame (x = +y_part, 15.4 mm along the part's x from its
    # centre); the part frame, not the grasp frame, must land on the box frame
    import trimesh as tm

    import workpieces
    from tactile.augment import augment, grasp_frame

    mesh = tm.load(workpieces.get("stairs").mesh_path, force="mesh")
    _, pl = augment(mesh, LIB.triangles_mm(3), face="-y", offset_mm=15.4)
    g = grasp_frame(mesh, pl)
    part_in_grasp = Pose.from_matrix(np.linalg.inv(g))
    box = Pose.from_xyz_rpy(-0.45, 0.32, 0.045, 0, 0, 0)
    y_ref, h, pad, clr = 0.0012, 0.0302, 0.004, 0.005
    tcp = sp.insert_start_pose(box, y_ref, h, pad, clr, part_in_grasp)
    t_tool_grasp = np.eye(4)
    t_tool_grasp[:3, :3] = sp.R_TOOL_PART
    t_tool_grasp[:3, 3] = (y_ref, 0.0, h - pad)
    part = tcp.as_matrix() @ t_tool_grasp @ part_in_grasp.as_matrix()
    assert part[:3, 3] == pytest.approx((-0.45, 0.32, 0.05), abs=1e-9)
    assert part[:3, 0] == pytest.approx((1, 0, 0), abs=1e-9)     # lengthwise along the hole
    # the tool is turned 90 deg from the cube's: the fingers close across the stairs' width
    cube_tcp = sp.insert_start_pose(box, y_ref, h, pad, clr)
    assert abs(math.degrees(sp._yaw(tcp) - sp._yaw(cube_tcp))) % 180 == pytest.approx(90.0, abs=1e-6)

"""The benchmark's insertion rig is the cell's own simulated devices (sim.arm, sim.gripper,
sim.tactile of cells/sortpack_sim.yaml): a perturbed grasp is centred and turned flush by the
gripper, its imprint is identified and refined, the refined part goes into the 30.7 mm hole, and
the same part placed without Y_ref jams on the rim (decided by contact and the arm's force guard,
no geometric shortcut)."""
import importlib.util
import math
import sys
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location(
    "bench_sortpack", Path(__file__).resolve().parents[1] / "bench" / "sortpack.py")
bench = importlib.util.module_from_spec(spec)
sys.modules["bench_sortpack"] = bench      # dataclasses look their module up
spec.loader.exec_module(bench)


@pytest.fixture(scope="module")
def rig():
    lib = bench.generate(bench.PatternParams(size=60), seed=3)
    r = bench.CellRig(lib, seed=2)
    yield r, lib
    r.close()


def test_cell_rig_grasp_refine_insert(rig):
    r, lib = rig
    ref = r.reference()
    pl = r.spawn(11)
    # the gripper off by 1.2 and 1.6 mm (world x, y), turned 2.5 deg
    state = r.grasp(0.0012, -0.0016, math.radians(2.5))
    assert state.object_detected and 0.029 < state.width < 0.0302
    truth = bench.in_hand_summary(r.part_in_tool())
    assert abs(truth["closing_offset_mm"]) < 0.1           # the fingers centre the part
    assert abs(truth["yaw_in_hand_deg"]) < 0.3              # and turn it flush with the pads
    assert 1.0 < abs(truth["y_in_hand_mm"]) < 3.5          # off along the pad: what Y_ref measures
    est, match, reg, _ = r.estimate(bench.Identifier(lib), ref, pl, state.width)
    assert match.pattern_id == 11
    assert est.y_ref * 1e3 == pytest.approx(truth["y_in_hand_mm"], abs=0.1)
    ok = r.insert(0.0307, est.y_ref)
    assert ok["first_ok"] and not ok["first_jam"] and ok["depth_mm"] > 13
    assert ok["in_hand_shift_mm"] < 0.05
    miss = r.insert(0.0307, 0.0)                           # > 1 mm off, 0.25 mm allowance
    assert not miss["first_ok"] and miss["first_jam"] and miss["first_force_n"] > 10
    assert not miss["ok"]                                  # the 0.8 mm search cannot reach it

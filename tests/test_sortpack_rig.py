"""The benchmark's pybullet rig: a perturbed parallel grasp centres and aligns the cube; an
aligned cube goes into the 30.7 mm hole, one 1 mm off jams on the rim (no geometric shortcut)."""
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

spec = importlib.util.spec_from_file_location(
    "bench_sortpack", Path(__file__).resolve().parents[1] / "bench" / "sortpack.py")
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)


@pytest.fixture(scope="module")
def rig():
    r = bench.Rig()
    yield r
    r.close()


def test_grasp_centres_and_aligns_the_cube(rig):
    t_gp = rig.grasp(0.0015, -0.002, math.radians(2.5))
    assert abs(t_gp[0, 3]) < 0.0005                       # centred between the fingers
    # gripper 2 mm towards -y_world: the cube sits 2 mm towards +y_world = -y_G; it stays there
    assert t_gp[1, 3] == pytest.approx(-0.002, abs=0.0008)
    yaw = math.degrees(math.atan2(-t_gp[1, 0], t_gp[0, 0]))
    assert abs(yaw) < 0.6                                  # turned flush with the pads


def test_insertion_is_decided_by_contact(rig):
    rig.build_box(0.0307)
    t_gp = bench.nominal_t_gp(0.001)
    ok = rig.insert(t_gp, 0.001)
    assert ok["success"] and not ok["jam"] and ok["depth_mm"] > 13
    miss = rig.insert(t_gp, 0.0)                           # 1 mm off, 0.25 mm allowance
    assert not miss["success"] and miss["jam"] and miss["peak_force_n"] > 10
    rig.build_box(0.0316)
    assert rig.insert(bench.nominal_t_gp(0.0005), 0.0)["success"]   # 0.5 mm < 0.7 mm allowance

"""Place's place_point: the held part's whole outline inside the bin, whatever the grid slot and
wherever the cup holds it (behaviors/decaking.py)."""
import itertools

import numpy as np
import pytest

from behaviors.decaking import place_point
from perception.localize import Region
from planning.cell_moves import INSOLE_HALF


def _outline(cx, cy, yaw, held):
    """World xy corners of the part's 250 x 92 mm outline for the cup at (cx, cy, yaw)."""
    c, s = np.cos(yaw), np.sin(yaw)
    X, Y = np.array([c, s]), np.array([s, -c])          # tool X, Y of tool_down(yaw)
    centroid = np.array([cx, cy]) + held[0] * X + held[1] * Y
    hx, hy = INSOLE_HALF[:2]
    return np.array([centroid + a * hx * X + b * hy * Y for a in (-1, 1) for b in (-1, 1)])


def test_outline_inside_the_destination_bin_for_every_slot_and_offset():
    region = Region(np.array([-0.42, -0.36, 0.0]), np.array([-0.14, -0.08, 0.10]))  # 280 x 280
    for k, held, yaw0 in itertools.product(range(9), ([0, 0, 0], [0.03, -0.01, 0], [-0.04, 0.01, 0]),
                                           (0.0, 2.0, -2.5)):
        grid = np.array([((k % 3) - 1) * 0.05, (((k // 3) % 3) - 1) * 0.05])
        cx, cy, yaw = place_point(region, grid, held, yaw0, 0.01)
        pts = _outline(cx, cy, yaw, held)
        assert np.all(pts >= region.lo[:2] + 0.01 - 1e-9) and np.all(pts <= region.hi[:2] - 0.01 + 1e-9), (k, held)


def test_cup_placement_alone_would_have_hit_the_wall():
    """The old rule (cup on centre + grid, radial yaw) puts a part held 40 mm off centre over the wall."""
    region = Region(np.array([-0.42, -0.36, 0.0]), np.array([-0.14, -0.08, 0.10]))
    held, grid = [-0.04, 0.0, 0.0], np.array([-0.05, -0.05])
    want = (region.lo[:2] + region.hi[:2]) / 2 + grid
    old = _outline(want[0], want[1], float(np.arctan2(want[1], want[0])), held)
    assert np.any(old < region.lo[:2]) or np.any(old > region.hi[:2])
    cx, cy, yaw = place_point(region, grid, held, 0.0, 0.01)
    new = _outline(cx, cy, yaw, held)
    assert np.all(new >= region.lo[:2]) and np.all(new <= region.hi[:2])


def test_a_bin_smaller_than_the_part_gets_it_centred_on_its_best_yaw():
    region = Region(np.array([-0.07, -0.51, 0.0]), np.array([0.15, -0.33, 0.08]))   # 220 x 180
    cx, cy, yaw = place_point(region, np.zeros(2), [0, 0, 0], 0.0, 0.01)
    assert np.allclose([cx, cy], (region.lo[:2] + region.hi[:2]) / 2)
    assert abs(np.cos(yaw)) > 0.9            # the long axis along the bin's longer side


def test_pick_point_keeps_clear_of_the_region_walls():
    """Localize's pick point stays wall_clearance_m inside the region (a part lying against the
    exit tray's wall was picked 9 mm from it: the cup's descent could not clear the wall)."""
    from perception.localize import LocalizeParams, _best_patch
    prm = LocalizeParams()
    rng = np.random.default_rng(0)
    # a flat part 52 mm wide (an insole's heel) lying along x, its edge 3 mm from the +y wall
    region = Region(np.array([-0.01, 0.295, 0.0]), np.array([0.134, 0.425, 0.05]))
    x = rng.uniform(-0.06, 0.19, 20000)
    y = rng.uniform(0.422 - 0.052, 0.422, 20000)
    pts = np.c_[x, y, np.full_like(x, 0.02)]
    centroid = pts.mean(axis=0)
    free, _ = _best_patch(pts, centroid, prm, np.array([1.0, 0, 0]))
    kept, flat = _best_patch(pts, centroid, prm, np.array([1.0, 0, 0]), keep_in=region)
    assert np.isfinite(flat)
    assert kept[1] <= region.hi[1] - prm.wall_clearance_m + 1e-9
    assert kept[0] >= region.lo[0] + prm.wall_clearance_m - 1e-9
    assert free[1] > region.hi[1] - prm.wall_clearance_m or free[0] < region.lo[0] + prm.wall_clearance_m


def test_other_patches_further_from_the_wall_are_offered():
    """A flat part on the floor along a bin wall: besides the best patch (kept wall_clearance_m
    inside), Localize offers flat patches further from the wall, nearest first to the best, for a
    pick whose descent brings the F/T sensor onto the wall's top."""
    from perception.localize import LocalizeParams, _patches, _wall_distance, further_from_walls
    prm = LocalizeParams()
    rng = np.random.default_rng(1)
    region = Region(np.array([0.21, -0.32, 0.0]), np.array([0.51, -0.04, 0.1]))
    x = rng.uniform(0.22, 0.47, 20000)          # an insole 250 x 92 mm, 6 mm from the -y wall
    y = rng.uniform(-0.314, -0.222, 20000)
    pts = np.c_[x, y, np.full_like(x, 0.005)]
    found = _patches(pts, pts.mean(axis=0), prm, np.array([1.0, 0, 0]), keep_in=region)
    assert found
    others = further_from_walls(found, region, prm)
    # the pick point's own candidates lie within 6 mm of the part's axis; further across it
    wide = found[:1] + _patches(pts, pts.mean(axis=0), prm, np.array([1.0, 0, 0]), keep_in=region,
                                across_r=(-1.2, 1.2))
    assert max(_wall_distance(o, region) for o in further_from_walls(wide, region, prm)) > \
        max(_wall_distance(o, region) for o in others) + 0.005
    assert 1 <= len(others) <= prm.max_alternatives
    best = _wall_distance(found[0][0], region)
    assert all(_wall_distance(o, region) > best + 0.005 - 1e-9 for o in others)
    assert further_from_walls(found, None, prm) == []
    assert further_from_walls(found[:1], region, prm) == []


def test_pick_tries_the_other_patches_when_the_descent_meets_a_wall():
    """Pick._descent_target: the pick point's descent is refused (the F/T sensor on the bin
    wall's top), so the first alternative whose descent is clear is taken and journaled; with no
    clear alternative the first refusal is the reason."""
    from behaviors.common import Failed
    from behaviors.decaking import Pick
    from perception.localize import PartCandidate

    def cand(alternatives):
        p = np.array([0.30, -0.285, 0.005])
        return PartCandidate(0, p + [0.05, 0, 0], np.array([0, 0, 1.0]), p, 0.016, 900, "part",
                             0.9, True, [], alternatives=alternatives)

    class Probe:
        _within_tilt = Pick._within_tilt
        _descent_target = Pick._descent_target
        params = Pick.Params()

        def __init__(self, clear_from_y):
            self.clear_from_y, self.events, self.tried = clear_from_y, [], []

        def read(self, key):
            return None

        def emit(self, kind, **data):
            self.events.append((kind, data))

        def _clear_descent(self, arm, target, n):
            self.tried.append(float(target.pick_point[1]))
            if target.pick_point[1] < self.clear_from_y:
                raise Failed("no clear descent to the pick point: origin_bin vs ft_sensor (+1.2 mm)")
            return target, n
            yield

    def run(probe, target):
        gen = probe._descent_target(None, target)
        try:
            while True:
                next(gen)
        except StopIteration as done:
            return done.value

    up = np.array([0.0, 0.0, 1.0])
    others = [(np.array([0.30, -0.282, 0.005]), up), (np.array([0.30, -0.27, 0.005]), up)]
    probe = Probe(clear_from_y=-0.275)
    chosen, n = run(probe, cand(others))
    assert chosen.pick_point[1] == pytest.approx(-0.27) and probe.tried == [-0.285, -0.282, -0.27]
    assert probe.events[0][0] == "pick_point_moved" and probe.events[0][1]["alternative"] == 2
    assert "ft_sensor" in probe.events[0][1]["why"]
    with pytest.raises(Failed, match="ft_sensor"):
        run(Probe(clear_from_y=0.0), cand(others))
    probe = Probe(clear_from_y=-1.0)           # the pick point itself is clear: no move, no event
    chosen, _ = run(probe, cand(others))
    assert chosen.pick_point[1] == pytest.approx(-0.285) and not probe.events


def test_a_descent_refused_upright_leans_a_few_degrees_away_from_the_wall():
    """Pick._clear_descent: the upright descent to a part on the floor against the bin's -y wall
    brings the F/T sensor within the line margin of the wall's top; leaning 5 deg (eight ways)
    is tried next, and the first clear one, away from the wall, is taken and journaled."""
    from concurrent.futures import Future
    from types import SimpleNamespace

    from behaviors.common import Failed
    from behaviors.decaking import Pick
    from perception.localize import PartCandidate

    class Svc:
        def __init__(self, clear):
            self.clear, self.normals = clear, []

        def line_clear(self, q, start, end, T_deep=None, what=""):
            normal = -np.asarray(start)[:3, 2]          # the tool's +z points into the surface
            self.normals.append(normal)
            f = Future()
            f.set_result(None if self.clear(normal) else "origin_bin vs ft_sensor (+1.2 mm)")
            return f

    class Probe:
        _clear_descent = Pick._clear_descent
        params = Pick.Params()

        def __init__(self, svc):
            self.svc, self.events = svc, []
            self.context = SimpleNamespace(clock=SimpleNamespace(simulated=True))

        def _planner(self):
            return self.svc

        def read(self, key):
            return None

        def emit(self, kind, **data):
            self.events.append((kind, data))

    def run(probe, target):
        gen = probe._clear_descent(SimpleNamespace(state=lambda: SimpleNamespace(joint_positions=[0] * 6)),
                                   target, np.asarray(target.normal, float))
        try:
            while True:
                next(gen)
        except StopIteration as done:
            return done.value

    pt = np.array([0.288, -0.284, 0.004])
    target = PartCandidate(0, pt, np.array([0, 0, 1.0]), pt, 0.007, 1700, "part", 0.95, True, [])
    away = Probe(Svc(lambda n: n[1] > 0.05))          # only leaning towards +y (off the wall) clears
    chosen, n = run(away, target)
    assert n[1] > 0.05 and np.degrees(np.arccos(n[2])) == pytest.approx(5.0, abs=0.01)
    assert len(away.svc.normals) >= 2 and away.svc.normals[0][2] == pytest.approx(1.0)
    assert away.events[0][0] == "approach_turned" and away.events[0][1]["leaned"]
    never = Probe(Svc(lambda n: False))
    with pytest.raises(Failed, match="ft_sensor"):
        run(never, target)
    assert len(never.svc.normals) == 1 + 8            # upright, then eight ways round
    upright = Probe(Svc(lambda n: True))
    chosen, n = run(upright, target)
    assert n[2] == pytest.approx(1.0) and not upright.events


def test_more_than_one_part_by_weight_or_by_weight_and_reach():
    """Pick's weighing: above 1.8 parts is more than one part; above 1.5 parts only when the centre
    of mass read with one part's mass lies beyond a part's half length (the 83 g load at 136 mm
    of session 13); single insoles (30-65 g, their centre within the part) are never put back."""
    from behaviors.decaking import Pick, more_than_one_part
    prm = Pick.Params()
    near, far = np.array([0.03, -0.02]), np.array([-0.136, -0.026])
    assert more_than_one_part(0.0883, near, prm)                   # 1.88 parts, wherever
    assert more_than_one_part(0.0832, far, prm)                    # 1.77 parts, 138 mm out
    assert not more_than_one_part(0.0832, near, prm)               # 1.77 parts, near the cup
    assert not more_than_one_part(0.065, far, prm)                 # a single insole held at its tip
    assert not more_than_one_part(0.065, None, prm) and not more_than_one_part(None, far, prm)
    assert not more_than_one_part(0.0832, far, Pick.Params(far_load_factor=0.0))


def test_avoid_list_retries_the_last_part_instead_of_giving_up():
    from behaviors.decaking import apply_avoid
    from perception.localize import PartCandidate

    def cand(x, area=0.01):
        p = np.array([x, 0.0, 0.02])
        return PartCandidate(0, p, np.array([0, 0, 1.0]), p, area, 500, "part", 0.9, True, [])
    a, b = cand(0.30), cand(0.40)
    assert apply_avoid([a, b], [[0.30, 0.0, 0.02]], 0.04, 3) == [b]          # the other part first
    assert "failed here" in a.reasons[0]
    c = cand(0.30)
    assert apply_avoid([c], [[0.30, 0.0, 0.02]], 0.04, 3) == [c] and c.pickable   # no other: retry
    d = cand(0.30)
    assert apply_avoid([d], [[0.30, 0.0, 0.02]] * 3, 0.04, 3) == []        # failed 3 times: leave it


def test_a_patch_tilted_past_the_free_tilt_loses_to_a_level_one_a_little_further_away():
    """Both picks without a seal of session 14's six piles came down on patches tilted 10-16 deg
    (the approach is capped at 15 deg): a level patch 30 mm from the centroid now wins over a
    16 deg one at it, both flat; with no tilt term the nearer one won."""
    from dataclasses import replace

    from perception.localize import LocalizeParams, _patches
    xs, ys = np.meshgrid(np.arange(-0.1, 0.1, 0.002), np.arange(-0.04, 0.04, 0.002))
    x, y = xs.ravel(), ys.ravel()
    z = np.where(x < 0, -x * np.tan(np.radians(16)), 0.0)     # x < 0 tilted 16 deg, else level
    pts = np.stack([x, y, z], axis=1)
    centroid = np.array([-0.015, 0.0, 0.0])
    axis = np.array([1.0, 0.0, 0.0])
    params = LocalizeParams()
    best = _patches(pts, centroid, params, axis)[0][0]
    assert best[0] >= 0.0149 and best[2] == 0.0, best          # the level side
    no_tilt = _patches(pts, centroid, replace(params, tilt_preference=0.0), axis)[0][0]
    assert no_tilt[0] <= -0.0149, no_tilt                      # the tilted side, nearer

"""The classical segmenter on synthetic depth scenes with known ground truth."""
import numpy as np

from drivers.types import CameraIntrinsics, DepthFrame, Pose
from perception.classical import ClassicalSegmenter
from perception.localize import Region, localize_parts

K = CameraIntrinsics(320, 256, 400.0, 400.0, 160.0, 128.0)
CAM = Pose.from_xyz_rpy(0, 0, 1.0, np.pi, 0, 0)  # looking straight down from 1 m


def scene(boxes, noise=0.0, seed=0):
    """Depth image of a floor at z=0 seen from 1 m, with axis-aligned slabs (x0,y0,x1,y1,top_z)."""
    h, w = K.height, K.width
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    # camera looks down: world x = (u-cx)*z/fx, world y = -(v-cy)*z/fy (rpy pi about x flips y)
    depth = np.ones((h, w), np.float32)
    grey = np.full((h, w), 90, np.uint8)
    truth = []
    for i, (x0, y0, x1, y1, top) in enumerate(boxes):
        z = 1.0 - top
        x = (uu - K.cx) * z / K.fx
        y = -(vv - K.cy) * z / K.fy
        m = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1) & (z < depth)
        depth[m] = z
        grey[m] = 150 + 20 * i
        truth.append(m)
    # visible ground truth: later boxes occlude earlier ones
    vis = []
    for i, m in enumerate(truth):
        v = m.copy()
        for m2 in truth[i + 1:]:
            v &= ~m2
        vis.append(v)
    rng = np.random.default_rng(seed)
    depth = depth + rng.normal(0, noise, depth.shape).astype(np.float32)
    return grey, depth, vis


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def best_ious(instances, truth):
    return [max((iou(inst.mask, t) for inst in instances), default=0.0) for t in truth]


def test_separate_parts_found():
    grey, depth, truth = scene([(-0.2, -0.1, -0.05, 0.05, 0.01), (0.05, -0.1, 0.2, 0.05, 0.01)])
    inst = ClassicalSegmenter().segment(grey, depth)
    assert len(inst) == 2
    assert min(best_ious(inst, truth)) > 0.85


def test_overlapping_parts_split_by_depth_step():
    # second slab lies on top of the first, overlapping it
    grey, depth, truth = scene([(-0.15, -0.1, 0.05, 0.05, 0.01), (0.0, -0.05, 0.15, 0.1, 0.02)], noise=0.0005)
    inst = ClassicalSegmenter().segment(grey, depth)
    assert len(inst) == 2
    assert min(best_ious(inst, truth)) > 0.8


def test_touching_parts_same_height_split():
    grey, depth, truth = scene([(-0.15, -0.08, 0.0, 0.08, 0.01), (0.0, -0.03, 0.15, 0.03, 0.01)])
    inst = ClassicalSegmenter().segment(grey, depth)
    assert len(inst) == 2
    assert min(best_ious(inst, truth)) > 0.75


def test_empty_bin_gives_nothing():
    grey, depth, _ = scene([], noise=0.0005)
    assert ClassicalSegmenter().segment(grey, depth) == []


def test_localize_orders_by_area_and_flags_outside_bin():
    grey, depth, truth = scene([(-0.2, -0.1, -0.1, 0.0, 0.01), (0.0, -0.1, 0.2, 0.08, 0.01)])
    frame = DepthFrame(grey, depth, K, CAM)
    inst = ClassicalSegmenter().segment(grey, depth)
    cands = localize_parts(frame, [i.mask for i in inst], bin_region=Region((-0.25, -0.15, -0.01), (0.25, 0.15, 0.2)),
                           floor_z=0.0)
    assert len(cands) == 2 and all(c.pickable for c in cands)
    assert cands[0].exposed_area_m2 > cands[1].exposed_area_m2
    # the large slab is 0.2 x 0.18 m
    assert abs(cands[0].exposed_area_m2 - 0.036) < 0.004
    assert abs(cands[0].centroid[2] - 0.01) < 0.003
    assert cands[0].normal[2] > 0.99
    # a bin region that excludes the big one
    cands = localize_parts(frame, [i.mask for i in inst], bin_region=Region((-0.25, -0.15, -0.01), (0.0, 0.15, 0.2)))
    by_x = sorted(cands, key=lambda c: c.centroid[0])
    assert by_x[0].pickable and not by_x[1].pickable
    assert "outside the bin walls" in by_x[1].reasons
    assert not cands[-1].pickable  # unpickable ones sort last


def test_a_pale_part_flat_on_a_dark_mat_is_found_by_its_brightness():
    """A part 2 mm thick on a flat floor, depth noise 2 mm: depth alone finds scraps of it;
    with `bright_min` (the part is pale, the mat dark) it is one instance covering the part."""
    grey, depth, vis = scene([(-0.1, -0.04, 0.1, 0.04, 0.002)], noise=0.002, seed=3)
    grey = np.where(vis[0], 205, 66).astype(np.uint8)
    seg = ClassicalSegmenter()
    by_depth = best_ious(seg.segment(grey, depth), vis)[0]
    found = seg.segment(grey, depth, bright_min=120)
    assert by_depth < 0.5
    assert len(found) == 1 and best_ious(found, vis)[0] > 0.85


def test_an_instance_larger_than_one_part_is_picked_after_the_others():
    # slabs of 0.2 x 0.18 m (360 cm2) and 0.1 x 0.1 m (100 cm2); the parts are known to cover at
    # most 200 cm2 each, so the big one is touching parts seen as one (its pick point may lie on
    # the seam): still pickable, but after the small one despite its larger area
    grey, depth, truth = scene([(-0.2, -0.1, -0.1, 0.0, 0.01), (0.0, -0.1, 0.2, 0.08, 0.01)])
    frame = DepthFrame(grey, depth, K, CAM)
    inst = ClassicalSegmenter().segment(grey, depth)
    region = Region((-0.25, -0.15, -0.01), (0.25, 0.15, 0.2))
    masks = [i.mask for i in inst]
    plain = localize_parts(frame, masks, bin_region=region, floor_z=0.0)
    assert plain[0].exposed_area_m2 > 0.03 and not any(c.oversize for c in plain)
    from perception.localize import LocalizeParams

    cands = localize_parts(frame, masks, bin_region=region, floor_z=0.0,
                           params=LocalizeParams(max_part_area_m2=0.02))
    assert [c.pickable for c in cands] == [True, True]
    assert [c.oversize for c in cands] == [False, True]
    assert cands[0].exposed_area_m2 < 0.012 and cands[1].to_dict()["oversize"] is True
    # within oversize_factor of the part's area: one part
    cands = localize_parts(frame, masks, bin_region=region, floor_z=0.0,
                           params=LocalizeParams(max_part_area_m2=0.033))
    assert not any(c.oversize for c in cands)


def test_two_parts_meeting_at_different_tilts_without_a_rim_are_cut_in_two_given_the_part_area():
    # a flat slab and a tilted one (13 deg) whose surfaces meet at x = 0.02 at the same height:
    # no depth step, no crease above the 25 deg threshold, the same grey: one instance, unless
    # the segmenter knows a part covers at most ~200 cm2 and tests two planes
    h, w = K.height, K.width
    uu, vv = np.meshgrid(np.arange(w), np.arange(h))
    x0, y0 = (uu - K.cx) / K.fx, -(vv - K.cy) / K.fy        # ray slopes (camera 1 m above z = 0)
    top = np.zeros((h, w))
    flat = (x0 > -0.14) & (x0 < 0.02) & (np.abs(y0) < 0.07)
    top[flat] = 0.012
    # the tilted slab: z = 0.012 + 0.23 (x - 0.02); along a ray x = x0 (1 - z), solved for z
    zt = (0.012 + 0.23 * (x0 - 0.02)) / (1 + 0.23 * x0)
    tilted = (x0 >= 0.02) & (x0 < 0.14) & (np.abs(y0) < 0.07)
    top[tilted] = zt[tilted]
    rng = np.random.default_rng(1)
    depth = (1.0 - top + rng.normal(0, 0.0005, (h, w))).astype(np.float32)
    grey = np.where(top > 0, 170, 90).astype(np.uint8)
    seg = ClassicalSegmenter()
    assert len(seg.segment(grey, depth, focal_px=K.fx)) == 1
    inst = seg.segment(grey, depth, focal_px=K.fx, part_area_m2=0.02)
    assert len(inst) == 2
    assert min(best_ious(inst, [flat, tilted])) > 0.85
    # one flat slab of the same size is not cut
    one = np.where(flat | tilted, 0.012, 0.0)
    depth1 = (1.0 - one + rng.normal(0, 0.0005, (h, w))).astype(np.float32)
    assert len(seg.segment(grey, depth1, focal_px=K.fx, part_area_m2=0.02)) == 1


def test_an_oversize_instance_is_picked_at_an_end_not_where_the_parts_meet():
    """Two insole-sized slabs end to end at one height are one instance (no rim between them):
    with the part's area known, the pick point is the flat patch furthest along the instance
    from its centroid (on one of the parts), not at the centroid, where the parts meet."""
    from perception.localize import LocalizeParams

    grey, depth, _ = scene([(-0.2, -0.04, 0.0, 0.04, 0.01), (0.0, -0.04, 0.2, 0.04, 0.01)])
    frame = DepthFrame(grey, depth, K, CAM)
    inst = ClassicalSegmenter().segment(grey, depth)
    assert len(inst) == 1
    region = Region((-0.25, -0.15, -0.01), (0.25, 0.15, 0.2))
    plain = localize_parts(frame, [inst[0].mask], bin_region=region, floor_z=0.0)[0]
    known = localize_parts(frame, [inst[0].mask], bin_region=region, floor_z=0.0,
                           params=LocalizeParams(max_part_area_m2=0.016))[0]
    assert known.oversize and known.pickable
    assert abs(plain.pick_point[0] - plain.centroid[0]) < 0.05          # near the seam
    assert abs(known.pick_point[0] - known.centroid[0]) > 0.07          # on one of the two parts

"""Segmentation false positives are detected from the cell's own checks (not from the injector's
bookkeeping), and signatures are measured against fault-free runs."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import py_trees

from cell.campaign import signature_false_alarms, summarize
from cell.clock import SimClock
from cell.context import RunContext
from cell.faults.injector import FaultInjector, FaultySegmenter, _phantom
from cell.faults.match import symptom_text
from cell.faults.spec import Scenario
from drivers.types import CameraIntrinsics, DepthFrame, Pose
from perception.localize import LocalizeParams, Region, localize_parts, rejected_instances, surface_step
from perception.segmenter import Instance

K = CameraIntrinsics(320, 256, 400.0, 400.0, 160.0, 128.0)
CAM = Pose.from_xyz_rpy(0, 0, 1.0, np.pi, 0, 0)  # looking straight down from 1 m
BIN = Region((-0.45, -0.35, 0.0), (0.45, 0.35, 0.2))   # the whole view


def bin_frame(slab_top: float = 0.01):
    """A flat floor at z=0 seen from 1 m with one slab (a part) 0.15 x 0.12 m, `slab_top` high."""
    uu, vv = np.meshgrid(np.arange(K.width), np.arange(K.height))
    depth = np.ones((K.height, K.width), np.float32)
    z = 1.0 - slab_top
    x, y = (uu - K.cx) * z / K.fx, -(vv - K.cy) * z / K.fy
    part = (x >= -0.2) & (x <= -0.05) & (y >= -0.06) & (y <= 0.06)
    depth[part] = z
    depth += np.random.default_rng(0).normal(0, 0.0003, depth.shape).astype(np.float32)
    grey = np.where(part, 200, 90).astype(np.uint8)
    return DepthFrame(grey, depth, K, CAM), part


def phantom_disc(shape, centre=(230, 128), r=30):
    vv, uu = np.mgrid[:shape[0], :shape[1]]
    return (uu - centre[0]) ** 2 + (vv - centre[1]) ** 2 <= r * r


def test_phantom_on_bare_floor_is_rejected_as_implausible_and_journalable():
    frame, part = bin_frame()
    masks = [phantom_disc(part.shape), part]
    dropped: list = []
    cands = localize_parts(frame, masks, bin_region=BIN, floor_z=0.0, params=LocalizeParams(), dropped=dropped)
    by_index = {c.index: c for c in cands}
    assert by_index[1].pickable                                   # the real part is untouched
    assert not by_index[0].pickable
    assert any("level with its surroundings" in r for r in by_index[0].reasons), by_index[0].reasons
    rej = rejected_instances(cands, dropped)
    assert [r["index"] for r in rej] == [0] and rej[0]["implausible"]
    assert symptom_text("localized", {"rejected": rej}).startswith("localized rejected")


def test_surface_step_is_the_part_thickness():
    frame, part = bin_frame(slab_top=0.004)
    assert abs(surface_step(frame, part) - 0.004) < 0.0008
    frame, part = bin_frame(slab_top=0.004)
    cands = localize_parts(frame, [part], bin_region=BIN, floor_z=0.0)
    assert cands[0].pickable                                      # a 4 mm part stands out: fine


def test_thinly_seen_instance_is_reported_not_silently_dropped():
    frame, part = bin_frame()
    tiny = np.zeros_like(part)
    tiny[10:14, 300:305] = True                                   # 20 pixels
    dropped: list = []
    localize_parts(frame, [part, tiny], bin_region=BIN, floor_z=0.0, dropped=dropped)
    assert len(dropped) == 1 and dropped[0]["index"] == 1 and "depth points" in dropped[0]["reasons"][0]
    rej = rejected_instances([], dropped)
    assert rej[0]["implausible"]
    # a real part that is only unpickable (a suction reason) is journaled, but not implausible
    assert symptom_text("localized", {"rejected": [{"index": 2, "reasons": ["top surface too steep"],
                                                    "implausible": False}]}) is None


def harness(fault: dict):
    clock = SimClock()
    inj = FaultInjector([Scenario.model_validate({"scenario": "t", "faults": [fault]})], seed=0)
    ctx = RunContext({}, clock)
    run = SimpleNamespace(context=ctx, clock=clock, root=py_trees.behaviours.Success(name="root"),
                          spec=SimpleNamespace(name="t"), _running=[])
    inj.on_run(run)
    return inj, ctx, run


class RealSegmenter:
    def __init__(self, part):
        self.part = part

    def segment(self, grey, depth):
        return [Instance.from_mask(self.part, 0.9, "part")]


def kinds(ctx, kind):
    return [d for k, d in ctx.events if k == kind]


def fp_injected(part):
    inj, ctx, run = harness({"type": "segmentation_false_positive", "when": {"at_s": 0.0}})
    inj.pre_tick(run)
    seg = ctx.service("segmenter:classical", lambda: RealSegmenter(part))
    assert isinstance(seg, FaultySegmenter)
    return inj, ctx, seg


def test_false_positive_detected_when_the_checks_reject_the_phantom():
    frame, part = bin_frame()
    inj, ctx, seg = fp_injected(part)
    instances = seg.segment(frame.image, frame.depth)
    assert len(instances) == 2 and instances[0].score == 0.99
    assert not (instances[0].mask & part).any()                   # placed where no part is
    cands = localize_parts(frame, [i.mask for i in instances], [i.label for i in instances],
                           [i.score for i in instances], bin_region=BIN, floor_z=0.0)
    ctx.emit("localized", node="tree/localize", rejected=rejected_instances(cands),
             best=next(c.to_dict() for c in cands if c.pickable))
    det = kinds(ctx, "fault_detected")
    assert det and det[0]["by"] == "tree/localize" and "level with its surroundings" in det[0]["evidence"]


def test_false_positive_not_detected_by_an_unrelated_rejection_or_pick_failure():
    frame, part = bin_frame()
    inj, ctx, seg = fp_injected(part)
    seg.segment(frame.image, frame.depth)
    # the journal rejects another instance and the phantom passes unnoticed: no detection, and a
    # later pick failure of a real part is no evidence either
    ctx.emit("localized", node="tree/localize", best={"index": 1},
             rejected=[{"index": 2, "reasons": ["level with its surroundings"], "implausible": True}])
    ctx.emit("failure", node="tree/pick", reason="no vacuum seal on the part")
    assert not kinds(ctx, "fault_detected")


def test_false_positive_chosen_as_target_is_detected_by_the_failed_pick():
    frame, part = bin_frame()
    inj, ctx, seg = fp_injected(part)
    seg.segment(frame.image, frame.depth)
    ctx.emit("localized", node="tree/localize", best={"index": 0}, rejected=[])
    assert not kinds(ctx, "fault_detected")
    ctx.emit("failure", node="tree/pick", reason="no vacuum seal on the part")
    det = kinds(ctx, "fault_detected")
    assert det and det[0]["by"] == "tree/pick"


def test_phantom_that_cannot_be_placed_is_not_applied():
    frame, part = bin_frame()
    everything = np.ones_like(part)
    assert _phantom([Instance.from_mask(everything, 0.9, "part")], frame.depth, 22) is None
    inj, ctx, seg = fp_injected(everything)
    seg.segment(frame.image, frame.depth)
    assert kinds(ctx, "fault_not_applied")


def test_signature_false_alarms_from_baseline_symptoms():
    symptoms = [[1.0, "tree/pick", "failure no vacuum seal on the part"],
                [2.0, "tree/localize", "failure empty: no part seen in origin_bin"]]
    fa = signature_false_alarms(symptoms, 1)
    assert fa["by_type"]["vacuum_seal_loss"]["matches"] == 1
    assert fa["by_type"]["segmentation_false_negative"]["matches"] == 1
    assert fa["by_type"]["estop"]["matches"] == 0
    base = {"job": {"label": "baseline"}, "cycles": [], "faults": [], "symptoms": symptoms}
    fault = {"job": {"label": "x"}, "cycles": [], "symptoms": [],
             "faults": [{"type": "segmentation_false_positive", "outcome": "not_applied"}]}
    s = summarize([base, fault])
    assert s["faults_injected"] == 0 and s["by_type"]["segmentation_false_positive"]["not_applied"] == 1
    assert s["signature_false_alarms"]["by_type"]["vacuum_seal_loss"]["matches"] == 1


def test_part_slip_pushes_the_part_off_the_cup_across_its_long_axis():
    from cell.faults.injector import _slip_vector
    assert _slip_vector(SimpleNamespace(), 0.08) == (0.0, 0.08, 0.01)   # no cup pose known: world y
    from cell.faults.catalog import FAULT_TYPES
    assert FAULT_TYPES["part_slip"].params["offset_m"][0] >= 0.07          # beyond an insole's half width


def _journal(path, events, status=()):
    from cell.journal import Journal
    j = Journal(path)
    j.start_run(tree_file="t.yaml", tree_hash="h", tree_content="", config_file="c.yaml", config_hash="h",
                config_content="", seed=0, params={})
    for kind, t, data in events:
        j.event(kind, dict(data, t=t))
    for path_, new, t in status:
        j.status(0, t, 0.0, path_, "X", "RUNNING", new)
    j.end_run(exit_reason="time limit 20 s reached after 1 cycles", exit_code=0, sim_end=20.0, ticks=1, cycles=1)
    j.close()
    return path


def test_outcomes_recovered_by_the_tree_after_an_operator_resume_or_rejected(tmp_path):
    from cell.faults.match import analyse_run
    inj = [("fault_injected", 3.0, {"fault": "e#0", "type": "estop"}),
           ("fault_detected", 3.02, {"fault": "e#0", "type": "estop", "by": "safety/stop", "latency_s": 0.02})]
    picked = [("part_state", 10.0, {"part": "part-1", "state": "in_cup", "place": "cup"})]
    resume = [("operator_response", 6.0, {"request": "ask#1", "action": "resume"})]
    f = analyse_run(_journal(tmp_path / "a.db", inj + resume + picked), 1)["faults"][0]
    assert f["outcome"] == "operator" and f["recovered_at"] == 10.0
    f = analyse_run(_journal(tmp_path / "b.db", inj + picked), 1)["faults"][0]
    assert f["outcome"] == "recovered"
    rejected = [("part_state", 8.0, {"part": "part-1", "state": "rejected", "place": "reject_bin"})]
    f = analyse_run(_journal(tmp_path / "c.db", inj + rejected + picked), 1)["faults"][0]
    assert f["outcome"] == "rejected"
    f = analyse_run(_journal(tmp_path / "d.db", inj), 1)["faults"][0]
    assert f["outcome"] == "unrecovered"
    # the detecting node succeeding in the same tick (Localize rejected a phantom and found a part)
    loc = [("fault_injected", 1.0, {"fault": "s#0", "type": "segmentation_false_positive"}),
           ("fault_detected", 1.5, {"fault": "s#0", "type": "segmentation_false_positive", "by": "tree/localize"})]
    f = analyse_run(_journal(tmp_path / "e.db", loc, status=[("tree/localize", "SUCCESS", 1.5)]), 1)["faults"][0]
    assert f["outcome"] == "recovered" and f["recovered_at"] == 1.5

"""The injector on fake devices (no simulator): triggers, device faults, matching detections."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import py_trees
import pytest

from cell.clock import SimClock
from cell.context import RunContext
from cell.faults.injector import FaultInjector
from cell.faults.spec import Scenario
from drivers.errors import DriverError
from drivers.job import CompletedJob
from drivers.safety import SafetySupervisor
from drivers.types import CameraIntrinsics, DepthFrame, JobState, Pose, VacuumState


class FakeVacuum:
    kind = "vacuum"

    def __init__(self):
        self.calls = []
        self.on = False

    def set_vacuum(self, on):
        self.calls.append(on)
        self.on = on

    def state(self):
        return VacuumState(on=self.on, vacuum_level=15.0 if self.on else 0.0, seal_ok=self.on)

    def close(self):
        pass


def frame(noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    depth = np.full((120, 160), 1.3, np.float32)
    depth[40:70, 50:100] = 1.25  # a part
    depth += (noise * rng.standard_normal(depth.shape)).astype(np.float32)
    k = CameraIntrinsics(width=160, height=120, fx=100.0, fy=100.0, cx=80.0, cy=60.0)
    return DepthFrame(image=np.full((120, 160), 128, np.uint8), depth=depth, intrinsics=k,
                      camera_pose=Pose((0, 0, 1.3), (1, 0, 0, 0)), stamp=0.0)


class FakeCamera:
    kind = "camera"

    def capture(self):
        return CompletedJob("capture", frame(0.0003))

    def close(self):
        pass


def scenario(*faults):
    return Scenario.model_validate({"scenario": "t", "faults": list(faults)})


def harness(sc, devices, seed=0, safety=None):
    clock = SimClock()
    inj = FaultInjector([sc], seed=seed)
    sup = SafetySupervisor(safety or {})
    wrapped = {n: sup.wrap(n, inj.device_wrapper(n, d)) for n, d in devices.items()}
    ctx = RunContext(wrapped, clock)
    sup.attach(ctx)
    run = SimpleNamespace(context=ctx, clock=clock, root=py_trees.behaviours.Success(name="root"),
                          spec=SimpleNamespace(name="t"), _running=[])
    inj.on_run(run)
    return inj, ctx, wrapped, run, clock


def kinds(ctx, kind):
    return [d for k, d in ctx.events if k == kind]


def test_relay_stuck_off_on_first_call_for_its_duration():
    vac = FakeVacuum()
    inj, ctx, dev, run, clock = harness(scenario(
        {"type": "vacuum_relay_stuck_off", "when": {"on_call": "vacuum.set_vacuum"}, "duration_s": 1.0}),
        {"vacuum": vac})
    dev["vacuum"].set_vacuum(True)
    assert vac.calls == []            # stuck: the command never reached the relay
    assert kinds(ctx, "fault_injected")[0]["type"] == "vacuum_relay_stuck_off"
    clock.wait_tick(1.2)
    inj.pre_tick(run)
    assert kinds(ctx, "fault_cleared")
    dev["vacuum"].set_vacuum(True)
    assert vac.calls == [True]


def test_nth_call_trigger_counts_calls():
    vac = FakeVacuum()
    inj, ctx, dev, run, _ = harness(scenario(
        {"type": "vacuum_relay_stuck_on", "when": {"on_call": "vacuum.set_vacuum", "nth": 3}}), {"vacuum": vac})
    dev["vacuum"].set_vacuum(True)
    dev["vacuum"].set_vacuum(False)
    assert not kinds(ctx, "fault_injected")
    dev["vacuum"].set_vacuum(False)   # third call: fires, and this release is ignored
    assert kinds(ctx, "fault_injected") and vac.calls == [True, False]


def test_relay_stuck_on_is_applied_only_by_the_release_of_a_held_part():
    """A stuck-on relay that swallows a release with nothing sealed (after a failed pick) changes
    nothing the cell could see: no `fault_applied`, so the campaign counts it as not applied."""
    vac = FakeVacuum()
    inj, ctx, dev, run, _ = harness(scenario(
        {"type": "vacuum_relay_stuck_on", "when": {"on_call": "vacuum.set_vacuum"}, "duration_s": 5.0}),
        {"vacuum": vac})
    dev["vacuum"].set_vacuum(False)          # fires; the cup holds nothing
    assert kinds(ctx, "fault_injected") and not kinds(ctx, "fault_applied")
    vac.on = True                            # a part sealed (the "on" command passes a stuck-on relay)
    dev["vacuum"].set_vacuum(False)          # this release is swallowed with a part in the cup
    assert vac.on and [d["fault"] for d in kinds(ctx, "fault_applied")] == ["t#0"]
    dev["vacuum"].set_vacuum(False)
    assert len(kinds(ctx, "fault_applied")) == 1


def test_probability_is_seeded():
    def fired_calls(seed):
        vac = FakeVacuum()
        inj, ctx, dev, run, _ = harness(scenario(
            {"type": "vacuum_relay_stuck_on", "duration_s": 0.0,
             "when": {"probability": 0.05, "per": "vacuum.state", "max_count": 50}}), {"vacuum": vac}, seed)
        for _ in range(400):
            dev["vacuum"].state()
            inj.pre_tick(run)      # duration 0: cleared before the next call
        ev = kinds(ctx, "fault_injected")
        assert len({d["fault"] for d in ev}) == len(ev)   # one journal id per firing
        return [d["trigger"] for d in ev]
    a, b, c = fired_calls(1), fired_calls(1), fired_calls(2)
    assert a == b and a != c
    assert 5 <= len(a) <= 40   # ~20 expected of 400 at 5 %


def test_empty_frame_is_caught_by_the_camera_monitor_and_matched():
    inj, ctx, dev, run, clock = harness(scenario(
        {"type": "camera_empty_frame", "when": {"on_call": "camera.capture"}}), {"camera": FakeCamera()})
    job = dev["camera"].capture()
    assert job.poll() is JobState.FAILED
    assert "empty frame" in str(job.error)
    ctx.fault("tree/localize", job.error)   # what a behaviour does with a driver error
    det = kinds(ctx, "fault_detected")
    assert det and det[0]["by"] == "tree/localize" and det[0]["type"] == "camera_empty_frame"
    good = dev["camera"].capture()       # captures: 1 -> the next frame is fine
    assert good.poll() is JobState.SUCCEEDED


def test_depth_noise_is_caught():
    inj, ctx, dev, run, clock = harness(scenario(
        {"type": "camera_depth_noise", "when": {"on_call": "camera.capture"}}), {"camera": FakeCamera()})
    job = dev["camera"].capture()
    assert job.poll() is JobState.FAILED and "depth noise" in str(job.error)


def test_unrelated_failure_does_not_count_as_detection():
    inj, ctx, dev, run, clock = harness(scenario(
        {"type": "camera_empty_frame", "when": {"at_s": 0.0}}), {"camera": FakeCamera()})
    inj.pre_tick(run)
    ctx.emit("failure", node="tree/pick", reason="no vacuum seal on the part")
    assert not kinds(ctx, "fault_detected")


def test_world_fault_sets_and_clears_its_key():
    world = SimpleNamespace(faults={}, time=0.0)
    dev = FakeVacuum()
    dev.world = world
    inj, ctx, d, run, clock = harness(scenario(
        {"type": "vacuum_seal_loss", "when": {"at_s": 0.5}, "duration_s": 0.3}), {"vacuum": dev})
    inj.pre_tick(run)
    assert "seal_loss" not in world.faults
    clock.wait_tick(0.5)
    inj.pre_tick(run)
    assert world.faults.get("seal_loss") is True
    clock.wait_tick(0.4)
    inj.pre_tick(run)
    assert "seal_loss" not in world.faults


def test_part_condition_and_on_start():
    py_trees.blackboard.Blackboard.clear()
    world = SimpleNamespace(faults={}, time=0.0)
    dev = FakeVacuum()
    dev.world = world
    inj, ctx, d, run, clock = harness(scenario(
        {"type": "vacuum_seal_loss", "when": {"on_start": "brush_2/brush", "part": 3}}), {"vacuum": dev})
    node = SimpleNamespace(cell_path="cycle/brush_2/brush", name="brush")
    py_trees.blackboard.Blackboard.set("/held", "part-2")
    run._running = [node]
    inj.tick_hook(run)
    assert not kinds(ctx, "fault_injected")        # part 2 held: not this one
    run._running = []
    inj.tick_hook(run)
    py_trees.blackboard.Blackboard.set("/held", "part-3")
    run._running = [node]
    inj.tick_hook(run)
    inj_ev = kinds(ctx, "fault_injected")
    assert inj_ev and inj_ev[0]["part"] == "part-3" and world.faults["seal_loss"]


def test_disconnect_raises_typed_error():
    inj, ctx, dev, run, clock = harness(scenario(
        {"type": "device_disconnect", "device": "vacuum", "when": {"at_s": 0.0}}), {"vacuum": FakeVacuum()})
    inj.pre_tick(run)
    with pytest.raises(DriverError) as e:
        dev["vacuum"].state()
    assert e.value.kind == "disconnected"


def test_protocol_timeout_drives_the_emulator_hooks():
    from sim_drivers.emulators.faults import FaultHooks

    class HilDevice(FakeVacuum):
        def __init__(self):
            super().__init__()
            self.emulator = SimpleNamespace(faults=FaultHooks())
    dev = HilDevice()
    inj, ctx, d, run, clock = harness(scenario(
        {"type": "protocol_timeout", "device": "vacuum", "when": {"at_s": 0.1}, "duration_s": 0.5}),
        {"vacuum": dev})
    clock.wait_tick(0.1)
    inj.pre_tick(run)
    assert dev.emulator.faults.silent
    ctx.fault("tree/pick", __import__("drivers.errors", fromlist=["DeviceTimeout"]).DeviceTimeout(
        "no Modbus reply within 0.2 s", device="vacuum"))
    assert kinds(ctx, "fault_detected")[0]["type"] == "protocol_timeout"
    clock.wait_tick(0.6)
    inj.pre_tick(run)
    assert not dev.emulator.faults.silent


def test_missing_parts_blank_the_parts_the_simulator_knows():
    class TruthCamera(FakeCamera):
        def capture(self):
            self.last = frame(0.0003)
            return CompletedJob("capture", self.last)

        def ground_truth(self, f):
            assert f is self.last
            body = np.full(f.depth.shape, 1, np.int64)
            body[40:70, 50:100] = 5
            return {"body_mask": body, "part_ids": {5: "insole_0"}, "frame": f}
    inj, ctx, dev, run, clock = harness(scenario(
        {"type": "camera_missing_parts", "when": {"on_call": "camera.capture"}}), {"camera": TruthCamera()})
    job = dev["camera"].capture()
    assert job.poll() is JobState.SUCCEEDED          # a plausible frame: only the part is gone
    d = job.result.depth
    assert np.isnan(d[40:70, 50:100]).all() and np.isfinite(d[:40]).all()

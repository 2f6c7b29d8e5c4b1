"""drivers/safety.py on fake devices: limits refused before the adapter, e-stop within one tick,
watchdog safe stop, vacuum-loss policy, F/T and camera monitors."""
from __future__ import annotations


import numpy as np
import pytest

from cell.clock import SimClock
from cell.context import RunContext
from drivers.errors import DeviceFault, DeviceTimeout, SafetyLimit
from drivers.job import Job
from drivers.safety import SafetySupervisor, frame_problem
from drivers.types import ArmState, JobState, Pose, VacuumState, Wrench

SAFETY = {"workspace_min": [-0.5, -0.5, 0.0], "workspace_max": [0.5, 0.5, 0.8], "max_tcp_speed": 1.0,
          "max_contact_force": 150.0, "vacuum_loss": "stop", "estop_input": "estop",
          "watchdog_s": {"default": 2.0, "camera": 0.5}, "ft_free_motion_limit": 10.0}


class FakeArm:
    kind = "arm"

    def __init__(self):
        self.commands, self.stops, self.pose = [], 0, Pose((0.3, 0.0, 0.3), (1, 0, 0, 0))

    def state(self):
        return ArmState(tcp_pose=self.pose, joint_positions=(0,) * 6, joint_velocities=(0,) * 6,
                        tcp_speed=0.0, protective_stop=False)

    def move_linear(self, pose, speed, accel):
        self.commands.append(("move_linear", pose.position))
        return Job("move_linear")

    def guarded_move(self, direction, speed, max_distance, force_threshold):
        self.commands.append(("guarded_move", direction))
        return Job("guarded")

    def forward_kinematics(self, q):
        return Pose(tuple(q[:3]), (1, 0, 0, 0))

    def move_joints(self, q, speed, accel):
        self.commands.append(("move_joints", q))
        return Job("move_joints")

    def stop(self):
        self.stops += 1

    def reset_protective_stop(self):
        pass


class FakeIO:
    kind = "io"

    def __init__(self):
        self.estop = False

    def read(self, name):
        return self.estop


class FakeVac:
    kind = "vacuum"

    def __init__(self):
        self.sealed = False
        self.on = False

    def set_vacuum(self, on):
        self.on = on

    def state(self):
        return VacuumState(on=self.on, vacuum_level=15.0 if self.sealed else 0.0, seal_ok=self.sealed)


class FakeFT:
    kind = "ft"

    def __init__(self):
        self.f = 0.0
        self.zero = np.zeros(6)
        self.dead = False

    def wrench(self):
        if self.dead:
            raise DeviceTimeout("no F/T sample for 0.2 s", device="ft")
        return Wrench(force=(0.0, 0.0, self.f))

    def tare(self):
        self.zero = np.array([0, 0, self.f, 0, 0, 0], float)


def cell(**devices):
    sup = SafetySupervisor(SAFETY)
    wrapped = {n: sup.wrap(n, d) for n, d in devices.items()}
    clock = SimClock()
    ctx = RunContext(wrapped, clock)
    sup.attach(ctx)
    return sup, wrapped, ctx, clock


def test_limits_refused_before_the_adapter():
    arm = FakeArm()
    sup, dev, ctx, _ = cell(arm=arm)
    out = dev["arm"].move_linear(Pose((0.9, 0.0, 0.3), (1, 0, 0, 0)), 0.5, 1.0)
    assert out.poll() is JobState.FAILED and isinstance(out.error, SafetyLimit)
    assert "workspace" in str(out.error)
    fast = dev["arm"].move_linear(Pose((0.2, 0.0, 0.3), (1, 0, 0, 0)), 1.5, 1.0)
    assert isinstance(fast.error, SafetyLimit) and "speed" in str(fast.error)
    deep = dev["arm"].guarded_move((0, 0, -1), 0.1, 0.5, 5.0)   # would end at z = -0.2
    assert isinstance(deep.error, SafetyLimit)
    hard = dev["arm"].guarded_move((0, 0, -1), 0.1, 0.1, 500.0)
    assert isinstance(hard.error, SafetyLimit) and "contact force" in str(hard.error)
    joints = dev["arm"].move_joints([0.0, 0.0, 1.2, 0, 0, 0], 1.0, 1.0)
    assert isinstance(joints.error, SafetyLimit)
    assert arm.commands == []                        # nothing reached the adapter
    ok = dev["arm"].move_linear(Pose((0.2, 0.0, 0.3), (1, 0, 0, 0)), 0.5, 1.0)
    assert ok.poll() is JobState.RUNNING and len(arm.commands) == 1
    assert sum(1 for k, d in ctx.events if k == "safety") == 5


def test_estop_halts_motion_in_the_tick_it_is_seen_and_latches():
    arm, io = FakeArm(), FakeIO()
    sup, dev, ctx, _ = cell(arm=arm, io=io)
    dev["arm"].move_linear(Pose((0.2, 0.0, 0.3), (1, 0, 0, 0)), 0.5, 1.0)
    sup.pre_tick()
    assert arm.stops == 0
    io.estop = True
    sup.pre_tick()                                   # the next tick's first hook
    assert arm.stops == 1
    again = dev["arm"].move_linear(Pose((0.2, 0.0, 0.3), (1, 0, 0, 0)), 0.5, 1.0)
    assert again.poll() is JobState.FAILED and "safe-stopped" in str(again.error)
    with pytest.raises(Exception):
        dev["arm"].reset_protective_stop()           # still pressed
    io.estop = False
    sup.pre_tick()
    dev["arm"].reset_protective_stop()
    assert dev["arm"].move_linear(Pose((0.2, 0.0, 0.3), (1, 0, 0, 0)), 0.5, 1.0).poll() is JobState.RUNNING


def test_watchdog_safe_stops_the_cell():
    arm = FakeArm()

    class HungCamera:
        kind = "camera"

        def capture(self):
            return Job("capture")                    # never finishes
    sup, dev, ctx, clock = cell(arm=arm, camera=HungCamera())
    job = dev["camera"].capture()
    sup.pre_tick()
    assert ctx.stop_reason is None
    clock.wait_tick(0.6)
    sup.pre_tick()
    assert job.poll() is JobState.CANCELLED
    assert ctx.stop_reason and "watchdog" in ctx.stop_reason
    assert arm.stops >= 1
    assert any("watchdog" in d.get("message", "") for k, d in ctx.events if k == "safety")


def test_vacuum_loss_policy_stop_only_when_commanded():
    arm, vac = FakeArm(), FakeVac()
    sup, dev, ctx, _ = cell(arm=arm, vacuum=vac)
    dev["vacuum"].set_vacuum(True)
    vac.sealed = True
    sup.post_tick()
    vac.sealed = False                                # lost while commanded on
    sup.post_tick()
    assert arm.stops == 1
    dev["vacuum"].set_vacuum(True)
    vac.sealed = True
    sup.post_tick()
    dev["vacuum"].set_vacuum(False)                  # a release is not a loss
    vac.sealed = False
    sup.post_tick()
    assert arm.stops == 1


def test_ft_monitor_spike_drift_and_dropout():
    arm, ft = FakeArm(), FakeFT()
    sup, dev, ctx, _ = cell(arm=arm, ft=ft)
    dev["ft"].tare()
    ft.f = 400.0
    with pytest.raises(SafetyLimit):
        dev["ft"].wrench()
    assert arm.stops == 1
    ft.f = 25.0
    with pytest.raises(DeviceFault) as e:
        dev["ft"].tare()
    assert "drifted" in str(e.value)
    ft.f = 0.0
    sup.pre_tick()
    ft.dead = True
    sup.pre_tick()
    assert arm.stops == 2
    assert any("F/T stream lost" in d.get("message", "") for k, d in ctx.events if k == "safety")


def test_frame_checks():
    rng = np.random.default_rng(0)
    d = np.full((100, 100), 1.3, np.float32) + 0.0003 * rng.standard_normal((100, 100)).astype(np.float32)
    d[30:60, 30:60] = 1.25
    assert frame_problem(d, 0.2, 0.006) is None
    assert "empty frame" in frame_problem(np.full((100, 100), np.nan, np.float32), 0.2, 0.006)
    noisy = d + 0.015 * rng.standard_normal(d.shape).astype(np.float32)
    assert "depth noise" in frame_problem(noisy, 0.2, 0.006)


def test_force_in_free_motion_means_drift_or_collision():
    arm, ft = FakeArm(), FakeFT()
    sup, dev, ctx, _ = cell(arm=arm, ft=ft)
    ft.f = 14.0                                      # above ft_free_motion_limit (10 N)
    sup.pre_tick()
    assert arm.stops == 0                            # not moving: could be a held load
    dev["arm"].move_linear(Pose((0.2, 0.0, 0.3), (1, 0, 0, 0)), 0.5, 1.0)
    sup.pre_tick()
    assert arm.stops == 1
    assert any("in free motion" in d.get("message", "") and "drifted zero or an unexpected contact" in d["message"]
               for k, d in ctx.events if k == "safety")
    sup.pre_tick()
    assert arm.stops == 1                            # once per episode
    dev["arm"].guarded_move((0, 0, -1), 0.1, 0.1, 5.0)   # contact expected: no alarm
    sup.pre_tick()
    assert arm.stops == 1


def test_a_vacuum_that_stops_answering_stops_the_arm():
    from drivers.errors import Disconnected
    arm, vac = FakeArm(), FakeVac()
    sup, dev, ctx, _ = cell(arm=arm, vacuum=vac)
    sup.pre_tick()
    vac.state = lambda: (_ for _ in ()).throw(Disconnected("connection lost", device="vacuum"))
    sup.pre_tick()
    sup.pre_tick()
    assert arm.stops == 1
    msg = [d["message"] for k, d in ctx.events if k == "safety"][0]
    assert "disconnected" in msg and "vacuum" in msg


def test_an_io_without_the_estop_input_is_reported_not_tripped():
    from drivers.errors import InvalidCommand
    arm = FakeArm()

    class OtherIO(FakeIO):
        def read(self, name):
            raise InvalidCommand(f"no input named {name!r}", device="io")
    sup, dev, ctx, _ = cell(arm=arm, io=OtherIO())
    sup.pre_tick()
    sup.pre_tick()
    assert arm.stops == 0 and ctx.stop_reason is None
    msgs = [d["message"] for k, d in ctx.events if k == "safety"]
    assert len(msgs) == 1 and "not monitored" in msgs[0]


def test_free_motion_check_is_off_unless_configured():
    arm, ft = FakeArm(), FakeFT()
    sup = SafetySupervisor({k: v for k, v in SAFETY.items() if k != "ft_free_motion_limit"})
    dev = {n: sup.wrap(n, d) for n, d in {"arm": arm, "ft": ft}.items()}
    ft.f = 14.0                                      # an untared gripper's weight, say
    dev["arm"].move_linear(Pose((0.2, 0.0, 0.3), (1, 0, 0, 0)), 0.5, 1.0)
    sup.pre_tick()
    assert arm.stops == 0

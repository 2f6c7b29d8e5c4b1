"""HIL: cells/hil.yaml's arm -- the real DensoArm over b-CAP, through the emulator, onto the
pybullet SimArm (VS060) stepped in real time by the RealTimeDriver in the device-side process -- and its wrist F/T, the real
Net F/T adapter over UDP on which the arm closes its force loops. Kept short: the physics runs
in real time (slower on a loaded machine), so only small motions."""
import os
import time

import numpy as np
import pytest

from cell.clock import WallClock
from drivers.types import JobState

cellconfig = pytest.importorskip("cell.cellconfig")


@pytest.fixture(scope="module")
def hil():
    cfg = cellconfig.load_cell_config("cells/hil.yaml")
    cfg.devices = {k: cfg.devices[k] for k in ("arm", "ft")}  # the arm and its force sensor
    devices, res = cellconfig.build_cell(cfg, WallClock())
    yield devices["arm"], res
    proc = devices["arm"].side.process
    cellconfig.close_cell(devices, res)
    assert not proc.is_alive() and proc.exitcode == 0  # the device side ended cleanly


def run(job, limit):
    t = time.monotonic()
    while job.poll() is JobState.RUNNING:
        assert time.monotonic() - t < limit, f"{job} still running after {limit} s"
        time.sleep(0.01)
    return job


def test_state_over_bcap_matches_the_sim_arm(hil):
    arm, res = hil
    s = arm.state()
    truth = arm.sim_arm.state()  # asked of the device-side process, under its world lock
    assert np.allclose(s.joint_positions, truth.joint_positions, atol=1e-3)
    assert s.tcp_pose.distance_to(truth.tcp_pose) < 2e-3
    steps = arm.driver.steps
    time.sleep(0.1)
    assert arm.driver.steps > steps  # the world advances on its own, in its own process
    assert arm.side.process.pid != os.getpid() and arm.side.process.is_alive()


def test_small_joint_move_moves_the_sim_arm(hil):
    arm, _ = hil
    q0 = np.array(arm.state().joint_positions)
    target = q0 + np.radians([3, 0, 0, 0, 0, 0])
    job = run(arm.move_joints(target, 1.0, 2.0), limit=40)
    assert job.state is JobState.SUCCEEDED, job.error
    q = np.array(arm.sim_arm.state().joint_positions)
    assert np.allclose(q, target, atol=np.radians(0.5))


def test_guarded_move_in_slave_mode_on_the_sim_arm(hil):
    # slave-mode P set-points played by the servo buffer (sim_servo.py), force loop on the Net F/T
    arm, _ = hil
    assert type(arm._force_source()).__name__ == "HilNetFT"
    z0 = arm.state().tcp_pose.position[2]
    job = run(arm.guarded_move((0, 0, -1), 0.05, 0.01, 20.0), limit=40)
    assert job.state is JobState.SUCCEEDED, job.error
    assert not job.result.contact  # nothing below within 1 cm
    assert job.result.travelled == pytest.approx(0.01, abs=1e-3)
    assert z0 - arm.state().tcp_pose.position[2] == pytest.approx(0.01, abs=1e-3)

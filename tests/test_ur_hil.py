"""HIL for the UR path: the real URArm (RTDE + our URScript program + dashboard) against the UR
emulator backed by the pybullet SimArm (UR5e of cells/sortpack_sim.yaml's world), stepped in real
time. Short motions only (the physics runs in real time)."""
import time

import numpy as np
import pytest

from cell.clock import WallClock
from drivers.registry import CellResources, create_device
from drivers.types import JobState, JointTrajectory

cellconfig = pytest.importorskip("cell.cellconfig")


@pytest.fixture(scope="module")
def hil():
    # the world only: other devices of that cell are not needed (nor checked) here
    cfg = cellconfig.load_cell_config("cells/sortpack_sim.yaml", check_adapters=False)
    res = CellResources(WallClock(), config=cfg, seed=cfg.seed)
    base = cfg.world["arm"]["base"] if isinstance(cfg.world, dict) else None
    opts = {"stream_timeout_s": 1.0, "ack_timeout_s": 1.0}
    if base:
        opts.update(base_position=list(base["position"]), base_rpy_deg=list(base["rpy_deg"]))
    arm = create_device("arm", "hil.ur", opts, res)
    arm.connect()
    yield arm
    proc = arm.side.process
    arm.close()
    res.close()
    assert not proc.is_alive() and proc.exitcode == 0  # the device side ended cleanly


def run(job, limit):
    t = time.monotonic()
    while job.poll() is JobState.RUNNING:
        assert time.monotonic() - t < limit, f"{job} still running after {limit} s"
        time.sleep(0.01)
    return job


def test_rtde_state_matches_the_sim_arm(hil):
    s = hil.state()
    truth = hil.sim_arm.state()  # asked of the device-side process, under its world lock
    assert np.allclose(s.joint_positions, truth.joint_positions, atol=1e-3)
    assert s.tcp_pose.distance_to(truth.tcp_pose) < 2e-3
    assert hil.emulator.program_running


def test_small_moves_through_the_register_protocol(hil):
    q0 = np.array(hil.state().joint_positions)
    target = q0 + np.radians([0, 0, 0, 0, 0, 5])
    job = run(hil.move_joints(target, 1.0, 2.0), limit=40)
    assert job.state is JobState.SUCCEEDED, job.error
    q = np.array(hil.sim_arm.state().joint_positions)
    assert np.allclose(q, target, atol=np.radians(0.5))
    p = hil.state().tcp_pose.translated(0.0, 0.0, 0.01)
    job = run(hil.move_linear(p, 0.1, 0.5), limit=40)
    assert job.state is JobState.SUCCEEDED, job.error
    assert hil.state().tcp_pose.distance_to(p) < 2e-3


def test_streamed_trajectory_through_the_servo_fallback(hil):
    # SimArm has no servo_joints: the HIL wraps it in sim_servo.ServoArm (set-point buffer)
    q0 = np.array(hil.state().joint_positions)
    traj = JointTrajectory(np.array([0.0, 0.5, 1.0]), np.vstack([q0, q0 + 0.02, q0 + 0.04]))
    job = run(hil.execute_trajectory(traj), limit=40)
    assert job.state is JobState.SUCCEEDED, job.error
    assert job.sent > 10
    assert np.allclose(hil.state().joint_positions, q0 + 0.04, atol=3e-3)

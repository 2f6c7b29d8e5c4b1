"""Depth replay camera (recorded npz frames) and the optional SDK camera adapters."""
from __future__ import annotations

import numpy as np
import pytest

from drivers.depth_replay import ReplayDepthCamera, ReplayOptions, load_frame, write_frame
from drivers.errors import Disconnected, DriverError, ProtocolError
from drivers.registry import CellResources, create_device
from drivers.types import CameraIntrinsics, DepthFrame, JobState, Pose


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def now(self):
        return self.t


def _frame(z: float) -> DepthFrame:
    depth = np.full((48, 64), z, np.float32)
    depth[0, 0] = np.nan
    return DepthFrame(image=np.full((48, 64, 3), 90, np.uint8), depth=depth,
                      intrinsics=CameraIntrinsics(64, 48, 60.0, 60.0, 31.5, 23.5),
                      camera_pose=Pose.from_xyz_rpy(0.1, 0.0, 1.2, np.pi, 0, 0))


@pytest.fixture
def recording(tmp_path):
    for i, z in enumerate((1.0, 1.1, 1.2)):
        write_frame(tmp_path / f"frame_{i:03d}.npz", _frame(z))
    return tmp_path


def test_replays_frames_in_order_with_exposure_on_the_cell_clock(recording):
    clock = FakeClock()
    cam = create_device("camera", "replay.camera", {"path": str(recording), "exposure_s": 0.5},
                        CellResources(clock=clock))
    cam.connect()
    assert cam.intrinsics.fx == 60.0 and cam.pose.position[2] == pytest.approx(1.2)
    zs = []
    for _ in range(4):
        job = cam.capture()
        assert job.poll() is JobState.RUNNING  # exposure not over yet
        clock.t += 0.5
        assert job.poll() is JobState.SUCCEEDED
        zs.append(float(np.nanmedian(job.result.depth)))
    assert zs == pytest.approx([1.0, 1.1, 1.2, 1.0])  # loops
    pts = job.result.points_world()
    assert pts.shape == (48 * 64 - 1, 3)  # the NaN pixel is dropped
    assert np.allclose(pts[:, 2], 1.2 - 1.0, atol=1e-5)  # camera looks down from 1.2 m


def test_no_loop_exhausts_with_typed_error(recording):
    cam = ReplayDepthCamera("cam", ReplayOptions(path=str(recording / "frame_001.npz"),
                                                 loop=False))
    cam.connect()
    assert cam.capture().poll() is JobState.SUCCEEDED
    job = cam.capture()
    assert job.state is JobState.FAILED and isinstance(job.error, Disconnected)


@pytest.mark.parametrize("content,match", [
    ({"depth": np.zeros((4, 4, 2)), "intrinsics": np.ones(6), "pose": np.eye(4)}, "'depth'"),
    ({"depth": np.ones((4, 4)), "pose": np.eye(4)}, "missing key 'intrinsics'"),
    ({"depth": np.ones((4, 4)), "intrinsics": np.ones(5), "pose": np.eye(4)}, "intrinsics"),
    ({"depth": np.ones((4, 4)), "intrinsics": np.array([8, 8, 1, 1, 1, 1.0]),
      "pose": np.eye(4)}, "do not fit"),
    ({"depth": np.ones((4, 4)), "intrinsics": np.array([4, 4, 1, 1, 1, 1.0]),
      "pose": np.zeros(3)}, "'pose'"),
    ({"depth": np.ones((4, 4)), "intrinsics": np.array([4, 4, 1, 1, 1, 1.0]),
      "pose": np.eye(4), "image": np.zeros((4, 4), np.float32)}, "'image'"),
])
def test_malformed_recordings_name_file_and_key(tmp_path, content, match):
    p = tmp_path / "bad.npz"
    np.savez(p, **content)
    with pytest.raises(ProtocolError, match=match) as ei:
        load_frame(p)
    assert "bad.npz" in str(ei.value)


def test_not_an_npz_and_missing_dir(tmp_path):
    p = tmp_path / "junk.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(ProtocolError, match="junk.npz"):
        load_frame(p)
    cam = ReplayDepthCamera("cam", ReplayOptions(path=str(tmp_path / "nope")))
    with pytest.raises(Disconnected):
        cam.connect()


@pytest.mark.parametrize("adapter,options,sdk", [
    ("ensenso.nxlib", {"serial": "123"}, "nxlib"), ("realsense.rs2", {}, "pyrealsense2")])
def test_optional_sdk_adapters_import_lazily_and_explain(adapter, options, sdk):
    import importlib.util
    if importlib.util.find_spec(sdk) is not None:
        pytest.skip(f"{sdk} is installed here")
    import sys
    assert sdk not in sys.modules
    with pytest.raises(DriverError, match=sdk):
        create_device("camera", adapter, options, CellResources(clock=None))


# --- spool mode: frames live from a source through a directory (the HIL camera) -------------
class _FrameSource:
    """A DepthCamera-like backend for the spool emulator: each capture is one frame, done."""

    def __init__(self):
        self.frame = _frame(1.05)
        self.intrinsics, self.pose = self.frame.intrinsics, self.frame.camera_pose
        self.captures = 0

    def capture(self):
        from drivers.job import Job

        self.captures += 1
        job = Job("source capture")
        job.succeed(self.frame)
        return job


def _wait(job, limit=5.0):
    import time

    t = time.monotonic()
    while job.poll() is JobState.RUNNING and time.monotonic() - t < limit:
        time.sleep(0.005)
    return job


@pytest.fixture
def spool(tmp_path):
    from sim_drivers.emulators.depth_spool_emulator import DepthSpoolEmulator

    emu = DepthSpoolEmulator(_FrameSource(), tmp_path / "spool", poll_s=0.002).start()
    cam = ReplayDepthCamera("cam", ReplayOptions(path=str(tmp_path / "spool"), mode="spool",
                                                 timeout_s=0.5))
    cam.connect()
    yield emu, cam
    emu.close()


def test_spool_delivers_live_frames_stamped_at_the_trigger(spool):
    emu, cam = spool
    assert cam.intrinsics.fx == 60.0 and cam.pose.position[2] == pytest.approx(1.2)
    for i in range(3):
        job = _wait(cam.capture())
        assert job.state is JobState.SUCCEEDED, job.error
        assert float(np.nanmedian(job.result.depth)) == pytest.approx(1.05)
    assert emu.served == 3 and emu.backend.captures == 3
    assert not list((emu.path).glob("frame-*")) and not list(emu.path.glob("trigger-*"))


@pytest.mark.parametrize("fault, err", [("silent", "DeviceTimeout"), ("corrupt", "ProtocolError"),
                                        ("fault_code", "ProtocolError"),
                                        ("delay", "DeviceTimeout")])
def test_spool_faults_become_typed_errors_within_the_deadline(spool, fault, err):
    import time

    emu, cam = spool
    if fault == "silent":
        emu.faults.silent = True
    elif fault == "corrupt":
        emu.faults.corrupt = 1
    elif fault == "fault_code":
        emu.faults.fault_code = 1  # the source sends a frame whose depth is not an image
    else:
        emu.faults.delay_s = 2.0
    t = time.monotonic()
    job = _wait(cam.capture())
    assert job.state is JobState.FAILED and type(job.error).__name__ == err, job.error
    assert time.monotonic() - t < 0.5 + 0.3
    emu.faults.clear()
    time.sleep(0.05 if fault != "delay" else 2.1)  # a late frame of the old trigger is dropped
    job = _wait(cam.capture())
    assert job.state is JobState.SUCCEEDED, job.error  # the next capture works again


def test_spool_without_a_source_fails_connect_with_a_typed_error(tmp_path):
    cam = ReplayDepthCamera("cam", ReplayOptions(path=str(tmp_path), mode="spool",
                                                 timeout_s=0.1))
    with pytest.raises(Disconnected, match="camera.json"):
        cam.connect()
    (tmp_path / "camera.json").write_text('{"intrinsics": [1, 2], "pose": []}')
    with pytest.raises(ProtocolError, match="intrinsics"):
        cam.connect()

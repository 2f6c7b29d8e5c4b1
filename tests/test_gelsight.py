"""GelSight Mini: photometric height map (calibrated on the simulated sensor), the UVC adapter
against the frame-source emulator, faults and hostile frames."""
from __future__ import annotations

import time

import numpy as np
import pytest

from bounds import time_bound

from drivers import photometric as ph
from drivers.errors import DeviceTimeout, Disconnected, ProtocolError
from drivers.gelsight import GelSightMini, GelSightOptions, crop_and_resize
from drivers.types import JobState
from sim_drivers.emulators.gelsight_source_emulator import GelSightSourceEmulator

FACTORY = "sim_drivers.emulators.gelsight_source_emulator:open_capture"


@pytest.fixture(autouse=True)
def _bounded():
    with time_bound(30):
        yield


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    model = ph.calibrate_on_renderer(n_presses=25, seed=0)
    return str(model.save(tmp_path_factory.mktemp("gs") / "model.npz"))


def test_poisson_recovers_a_smooth_bump():
    h, w, mmpp = 120, 160, 0.05
    y, x = np.mgrid[0:h, 0:w]
    z = 0.4 * np.exp(-(((x - 80) / 15.0) ** 2 + ((y - 60) / 12.0) ** 2))
    gx = np.zeros_like(z)
    gy = np.zeros_like(z)
    gx[:, :-1] = (z[:, 1:] - z[:, :-1]) / mmpp  # forward differences: the solver's adjoint pair
    gy[:-1, :] = (z[1:, :] - z[:-1, :]) / mmpp
    est = ph.poisson_integrate(gx, gy, mmpp)
    assert np.abs(est - z).max() < 0.01


def test_model_reconstructs_held_out_ball_presses(model_file):
    model = ph.PhotometricModel.load(model_file)
    test = ph.render_presses(6, seed=99)  # other seed: presses not used for fitting
    m = ph.evaluate(model, test)
    assert m["contact_rmse_mm"] < 0.05 and m["peak_depth_error_mm"] < 0.08
    flat = model.height_map(test[0].image * 0 + model.reference.astype(np.uint8))
    assert flat.max() < 0.02  # no contact, no height


def test_model_file_errors_are_clear(tmp_path):
    bad = tmp_path / "bad.npz"
    np.savez(bad, something=np.zeros(3))
    with pytest.raises(ValueError, match="not a photometric model"):
        ph.PhotometricModel.load(bad)


def test_crop_and_resize_matches_the_sdk_geometry():
    frame = np.zeros((480, 640, 3), np.uint8)
    frame[72:408, 96:544] = 200  # the inner part after a 15 % border on each side
    out = crop_and_resize(frame, (320, 240), 0.15)
    assert out.shape == (240, 320, 3) and out.min() == 200


@pytest.fixture
def rig(model_file):
    emu = GelSightSourceEmulator(f"gs-{time.monotonic_ns()}", seed=1)
    dev = GelSightMini("tactile", GelSightOptions(device=emu.name, capture_factory=FACTORY,
                                                  model_path=model_file, frame_timeout_s=0.5,
                                                  reopen_after_s=0.1, reference_frames=3))
    dev.connect()
    yield emu, dev
    dev.close()
    emu.close()


def _run(job, timeout=3.0):
    end = time.monotonic() + timeout
    while job.poll() is JobState.RUNNING and time.monotonic() < end:
        time.sleep(0.005)
    return job.state


def test_capture_through_emulator_gives_height_map_of_the_press(rig):
    emu, dev = rig
    press = ph.render_presses(1, seed=7)[0]
    emu.set_height_map(press.height)
    # a frame already being rendered when the press started shows no contact: skip it
    assert _run(dev.capture()) is JobState.SUCCEEDED
    job = dev.capture()
    assert _run(job) is JobState.SUCCEEDED
    f = job.result
    assert f.image.shape == (240, 320, 3) and f.height_map.shape == (240, 320)
    assert f.mm_per_pixel == pytest.approx(0.0634)
    c = press.height > 0.05
    err = np.sqrt(np.mean((f.height_map[c] - press.height[c]) ** 2))
    assert err < 0.06  # after the emulator's upscale and the SDK's crop/resize round trip
    peak_est = np.unravel_index(np.argmax(f.height_map), f.height_map.shape)
    peak_true = np.unravel_index(np.argmax(press.height), press.height.shape)
    assert np.hypot(*(np.subtract(peak_est, peak_true))) < 6


@pytest.mark.parametrize("fault,error", [("silent", DeviceTimeout), ("corrupt", ProtocolError),
                                         ("code", Disconnected), ("drop", Disconnected),
                                         ("delay", DeviceTimeout)])
def test_camera_faults_fail_capture_within_deadline_then_recover(rig, fault, error):
    emu, dev = rig
    emu.silent_block_s = 0.8
    f = emu.faults
    if fault == "silent":
        f.silent = True
    elif fault == "corrupt":
        f.corrupt = -1
    elif fault == "code":
        f.fault_code = 1
    elif fault == "drop":
        f.drop()
    else:
        f.delay_s = 1.0
    time.sleep(0.15)
    job = dev.capture()
    t0 = time.monotonic()
    assert _run(job) is JobState.FAILED
    assert time.monotonic() - t0 < 0.5 + 0.3
    assert isinstance(job.error, error), job.error
    emu.clear_faults()
    ok = False
    for _ in range(10):  # the reader reopens the camera
        if _run(dev.capture()) is JobState.SUCCEEDED:
            ok = True
            break
    assert ok


def test_no_camera_is_disconnected_at_connect(model_file):
    dev = GelSightMini("t", GelSightOptions(device="nobody", capture_factory=FACTORY,
                                            model_path=model_file))
    with pytest.raises(Disconnected):
        dev.connect()
    dev2 = GelSightMini("t", GelSightOptions(device=0, capture_factory="no_such_mod:open"))
    with pytest.raises(Disconnected, match="capture factory"):
        dev2.connect()


def test_model_of_wrong_size_is_refused(model_file):
    emu = GelSightSourceEmulator(f"gs-size-{time.monotonic_ns()}")
    try:
        dev = GelSightMini("t", GelSightOptions(device=emu.name, capture_factory=FACTORY,
                                                model_path=model_file, width=160, height=120,
                                                reference_frames=1))
        with pytest.raises(ProtocolError, match="calibrated for"):
            dev.connect()
    finally:
        emu.close()


def test_ball_presses_are_labelled_from_images_for_a_real_calibration():
    """The real-sensor route: locate the ball and its depth in recorded images, fit on those
    labels, and reconstruct held-out presses nearly as well as with true labels."""
    from tactile import gelsight_sim as gs

    ref = gs.reference_image().astype(np.float64)
    presses = ph.render_presses(20, seed=3, radii_mm=(3.0,))
    for p in presses[:5]:
        f = ph.fit_ball_press(p.image, ref, 3.0, gs.MM_PER_PIXEL)
        assert f.depth_mm == pytest.approx(p.height.max(), rel=0.12)
        peak = np.unravel_index(np.argmax(p.height), p.height.shape)
        assert np.hypot(f.centre_px[0] - peak[1], f.centre_px[1] - peak[0]) < 3
    assert ph.fit_ball_press(ref.astype(np.uint8), ref, 3.0, gs.MM_PER_PIXEL) is None
    labelled = ph.presses_from_images([p.image for p in presses], ref, 3.0, gs.MM_PER_PIXEL)
    model = ph.fit(labelled, ref, gs.MM_PER_PIXEL)
    m = ph.evaluate(model, ph.render_presses(5, seed=77, radii_mm=(2.0, 3.0, 4.0)))
    assert m["contact_rmse_mm"] < 0.06


def test_calibration_cli_from_recorded_images(tmp_path):
    import cv2
    from tactile import gelsight_sim as gs

    ref = gs.reference_image()
    cv2.imwrite(str(tmp_path / "ref.png"), cv2.cvtColor(ref, cv2.COLOR_RGB2BGR))
    (tmp_path / "presses").mkdir()
    for i, p in enumerate(ph.render_presses(8, seed=5, radii_mm=(3.0,))):
        cv2.imwrite(str(tmp_path / "presses" / f"{i}.png"),
                    cv2.cvtColor(p.image, cv2.COLOR_RGB2BGR))
    out = tmp_path / "model.npz"
    assert ph.main(["--images", str(tmp_path / "presses"), "--reference",
                    str(tmp_path / "ref.png"), "--ball-radius-mm", "3", "--out", str(out)]) == 0
    assert ph.PhotometricModel.load(out).shape == (240, 320)
    with pytest.raises(SystemExit, match="at least 5"):
        ph.main(["--images", str(tmp_path), "--reference", str(tmp_path / "ref.png"),
                 "--out", str(out)])

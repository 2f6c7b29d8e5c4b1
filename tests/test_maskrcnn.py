"""The slim Mask R-CNN: trains one step on a tiny input, exports fp16, reloads as a Segmenter."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchvision")

from perception.models.maskrcnn import (ModelConfig, Predictor, build_model, n_parameters,  # noqa: E402
                                        save_export, to_input)
from perception.segmenter import Instance, MaskRCNNSegmenter, Segmenter  # noqa: E402

TINY = ModelConfig(widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1), fpn_channels=16, min_size=64, max_size=80)


def _sample():
    g = np.full((64, 80), 40, np.uint8); d = np.full((64, 80), 0.9, np.float32)
    m = np.zeros((1, 64, 80), np.uint8); m[0, 10:30, 20:50] = 1
    g[m[0] > 0] = 220; d[m[0] > 0] = 0.87; d[0, 0] = np.nan
    tgt = {"boxes": torch.tensor([[20.0, 10, 50, 30]]), "labels": torch.tensor([2]),
           "masks": torch.from_numpy(m)}
    return g, d, tgt


def test_input_channels():
    g, d, _ = _sample()
    x = to_input(g, d, TINY)
    assert x.shape == (3, 64, 80)
    assert x[2, 0, 0] == 0 and x[1, 0, 0] == 0          # missing depth: flagged, zeroed
    assert x[1, 15, 30] > 0.5 > x[1, 50, 5]            # nearer part -> positive relative depth
    assert to_input(g, d, ModelConfig(input="grey")).shape == (1, 64, 80)


def test_train_step_and_roundtrip(tmp_path):
    torch.manual_seed(0)
    g, d, tgt = _sample()
    model = build_model(TINY).train()
    losses = model([to_input(g, d, TINY)], [tgt])
    assert {"loss_mask", "loss_classifier", "loss_objectness"} <= set(losses)
    loss = sum(losses.values()); loss.backward()
    assert all(np.isfinite(float(v.detach())) for v in losses.values())
    path = tmp_path / "m.pt"
    size = save_export(model, TINY, path)
    assert size < 25e6
    pred = Predictor.load(path, device="cpu")
    out = pred.predict(g, d, score_threshold=0.0)
    assert isinstance(out, list) and all(isinstance(i, Instance) for i in out)
    for i in out:
        assert i.mask.shape == (64, 80) and i.label in TINY.classes
    seg = MaskRCNNSegmenter(path, score_threshold=0.0, device="cpu")
    assert isinstance(seg, Segmenter)
    seg.segment(g, d)


def test_default_config_is_small():
    m = build_model(ModelConfig())
    assert n_parameters(m) * 2 < 25e6  # fp16 bytes


def test_bad_inputs(tmp_path):
    seg = MaskRCNNSegmenter(tmp_path / "none.pt")
    g, d, _ = _sample()
    with pytest.raises(FileNotFoundError, match="model file not found"):
        seg.segment(g, d)
    with pytest.raises(ValueError, match="uint8"):
        seg.segment(g.astype(np.float32), d)
    (tmp_path / "junk.pt").write_bytes(b"")
    torch.save({"x": 1}, tmp_path / "junk.pt")
    with pytest.raises(ValueError, match="not a perception model"):
        Predictor.load(tmp_path / "junk.pt")


def test_roi_crop_and_rescale_keep_full_size_masks(tmp_path):
    torch.manual_seed(1)
    g, d, _ = _sample()
    path = tmp_path / "m.pt"
    save_export(build_model(TINY), TINY, path)
    pred = Predictor.load(path, device="cpu")
    d_roi = d.copy(); d_roi[:, 60:] = np.nan; d_roi[50:, :] = np.nan   # caller blanked outside ROI
    for out in (pred.predict(g, d_roi, 0.0), pred.predict(g, d, 0.0, fx=900.0)):
        for i in out:
            assert i.mask.shape == (64, 80)
    assert pred.model.transform.min_size == (64,)  # restored after a rescaled call


def test_zoom_augmentation_enlarges_parts_and_keeps_masks_aligned():
    from perception.train import _zoom

    rng = np.random.default_rng(3)
    g = np.zeros((64, 80), np.uint8); d = np.full((64, 80), 0.9, np.float32); d[0, :] = np.nan
    m = np.zeros((1, 64, 80), bool); m[0, 20:40, 30:50] = True
    g[m[0]] = 200; d[m[0]] = 0.85
    g2, d2, m2 = _zoom(g, d, m, 1.5, rng)
    assert g2.shape == g.shape and d2.shape == d.shape and m2.shape == m.shape
    assert 1.8 * m.sum() < m2.sum() < 2.7 * m.sum()        # area grows by ~1.5^2 (if not cropped off)
    assert np.mean(g2[m2[0]] > 100) > 0.9                       # mask still on the bright part
    assert np.isnan(d2).sum() <= np.isnan(d).sum() * 1.6  # missing depth stays missing, not invented
    assert np.all(np.isnan(d2) | (d2 > 0.8))


def test_phase_lr_warm_restart_and_time_schedule():
    from perception.train import lr_at, phase_lr

    old = {"start_iter": 0, "start_s": 0.0, "lr": 2e-3, "warmup": 100, "len_iters": 1100, "len_s": None}
    for it in (0, 50, 100, 600, 1099, 1100):                # same as the original iteration schedule
        assert phase_lr(it, 0.0, old) == pytest.approx(lr_at(it, 1100, 2e-3, 100))
    new = {"start_iter": 1100, "start_s": 3000.0, "lr": 1e-3, "warmup": 30, "len_iters": 0, "len_s": 600.0}
    assert phase_lr(1100, 3000.0, new) == pytest.approx(1e-4)         # warm-up starts at 10 %
    assert phase_lr(1130, 3010.0, new) == pytest.approx(1e-3, rel=1e-3)  # peak after warm-up
    assert phase_lr(1500, 3300.0, new) == pytest.approx(1e-3 * (0.05 + 0.95 * 0.5), rel=1e-6)  # half time
    assert phase_lr(9999, 3600.0, new) == pytest.approx(5e-5)         # end of the phase's minutes


def test_segment_takes_fx_per_call(tmp_path):
    torch.manual_seed(2)
    g, d, _ = _sample()
    path = tmp_path / "m.pt"
    save_export(build_model(TINY), TINY, path)
    seg = MaskRCNNSegmenter(path, score_threshold=0.0, device="cpu")
    for i in seg.segment(g, d, fx=900.0):
        assert i.mask.shape == (64, 80)
    with pytest.raises(ValueError, match="fx must be a positive"):
        seg.segment(g, d, fx=-1.0)


def test_config_px_per_m_defaults_for_old_files_and_roundtrips():
    from dataclasses import asdict

    from perception.models.maskrcnn import TRAIN_PX_PER_M, config_from_dict

    d = asdict(TINY); d.pop("px_per_m")                  # a model file written before the field
    assert config_from_dict(d).px_per_m == TRAIN_PX_PER_M
    d["px_per_m"] = 511.0
    assert config_from_dict(d).px_per_m == 511.0


def test_segmenter_label_filter(tmp_path):
    torch.manual_seed(2)
    g, d, _ = _sample()
    path = tmp_path / "m.pt"
    save_export(build_model(TINY), TINY, path)
    everything = MaskRCNNSegmenter(path, 0.0, "cpu").segment(g, d)
    assert any(i.label != "insole" for i in everything)   # the untrained net gives all classes
    kept = MaskRCNNSegmenter(path, 0.0, "cpu", labels=["insole"]).segment(g, d)
    assert [i.label for i in kept] == ["insole"] * sum(i.label == "insole" for i in everything)
    with pytest.raises(ValueError, match="not classes"):
        MaskRCNNSegmenter(path, 0.0, "cpu", labels=["gear"]).segment(g, d)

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

"""A slim torchvision Mask R-CNN for grey + depth bin images, trained from scratch.

Why this shape (see docs/perception.md): no pretrained weights are reachable, the training machine
is 2 shared CPU cores, and the committed model must be <= 25 MB in fp16. torchvision's
resnet18-FPN Mask R-CNN has 28.8 M parameters; here a 4-stage residual backbone (24-192 channels)
with GroupNorm everywhere, a 64-channel FPN on strides 8-32 and GN box/mask heads gives about 2 M
parameters.
Input channels: grey, depth relative to the image's median depth (so the network sees shape, not
camera height) and a depth-valid flag. Anchors are sized to the parts at the working resolution
(vane ~25 px, housing ~45 px, insole ~105 x 40 px at the network's 240 x 192 from ~0.9 m).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from perception.segmenter import Instance, check_inputs

DEPTH_SCALE_M = 0.05  # relative depth is divided by this (parts are ~1-10 cm tall)
# Image scale the network was trained at, in pixels per metre at the parts, *at the network's
# input*: training camera fx = 500 px at 320 px width, parts at ~0.9 m -> 555 px/m, times the
# transform's 240/320 resize -> ~417 px/m. A camera with another resolution or distance (the
# cell's Ensenso at 640 x 512 from ~1.5 m gives ~490 px/m) is rescaled to this at inference.
TRAIN_PX_PER_M = 417.0


@dataclass
class ModelConfig:
    classes: tuple[str, ...] = ("insole", "pump_base_housing", "pump_top_cover", "pump_vane")
    input: str = "grey+depth"                 # or "grey"
    widths: tuple[int, ...] = (24, 48, 96, 192)
    blocks: tuple[int, ...] = (1, 2, 2, 1)
    fpn_channels: int = 64
    fpn_levels: tuple[int, ...] = (1, 2, 3)   # stages fed to the FPN (strides 8, 16, 32)
    anchor_sizes: tuple[tuple[int, ...], ...] = ((14, 24), (34, 52), (80, 120))
    aspect_ratios: tuple[float, ...] = (0.4, 1.0, 2.5)
    # The network works at 240 x 192 internally (the torchvision transform resizes the 320 x 256
    # camera image and pastes the masks back at full resolution): ~45 % less compute per image.
    min_size: int = 192
    max_size: int = 240
    # Pixel scale (px/m at the parts, at the network input) that `Predictor.predict(fx=...)`
    # rescales a camera image to: the centre of the scales the network was trained on.
    # TRAIN_PX_PER_M for the plain training camera; a network trained with crop-zoom up to z saw
    # scales up to z times larger, so its centre is TRAIN_PX_PER_M * sqrt(z) (see train.py).
    px_per_m: float = TRAIN_PX_PER_M
    extra: dict = field(default_factory=dict)

    @property
    def in_channels(self) -> int:
        return 1 if self.input == "grey" else 3


def _gn(c: int) -> nn.GroupNorm:
    return nn.GroupNorm(min(8, c // 4) if c >= 8 else 1, c)


class _Block(nn.Module):
    def __init__(self, cin: int, cout: int, stride: int) -> None:
        super().__init__()
        self.c1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False); self.n1 = _gn(cout)
        self.c2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False); self.n2 = _gn(cout)
        self.skip = None
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), _gn(cout))
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.n1(self.c1(x)))
        y = self.n2(self.c2(y))
        return self.act(y + (x if self.skip is None else self.skip(x)))


class SlimBackbone(nn.Module):
    """Stem (stride 4) + 4 residual stages (strides 4, 8, 16, 32) + FPN; GroupNorm throughout."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        from torchvision.ops import FeaturePyramidNetwork

        w = cfg.widths
        self.stem = nn.Sequential(nn.Conv2d(cfg.in_channels, w[0], 5, 2, 2, bias=False), _gn(w[0]),
                                  nn.ReLU(inplace=True),
                                  nn.Conv2d(w[0], w[0], 3, 2, 1, bias=False), _gn(w[0]), nn.ReLU(inplace=True))
        stages, cin = [], w[0]
        for i, (c, n) in enumerate(zip(w, cfg.blocks)):
            layers = [_Block(cin, c, 1 if i == 0 else 2)] + [_Block(c, c, 1) for _ in range(n - 1)]
            stages.append(nn.Sequential(*layers)); cin = c
        self.stages = nn.ModuleList(stages)
        self.levels = tuple(cfg.fpn_levels)
        self.fpn = FeaturePyramidNetwork([w[i] for i in self.levels], cfg.fpn_channels, norm_layer=_gn)
        self.out_channels = cfg.fpn_channels

    def forward(self, x: torch.Tensor) -> "OrderedDict[str, torch.Tensor]":
        x = self.stem(x)
        feats = OrderedDict()
        for i, s in enumerate(self.stages):
            x = s(x)
            if i in self.levels:
                feats[str(i)] = x
        return self.fpn(feats)


def build_model(cfg: ModelConfig) -> nn.Module:
    """torchvision MaskRCNN around the slim backbone, no pretrained weights anywhere."""
    from torchvision.models.detection import MaskRCNN
    from torchvision.models.detection.anchor_utils import AnchorGenerator
    from torchvision.models.detection.faster_rcnn import FastRCNNConvFCHead, FastRCNNPredictor
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
    from torchvision.ops import MultiScaleRoIAlign

    backbone = SlimBackbone(cfg)
    c = cfg.fpn_channels
    anchors = AnchorGenerator(tuple(tuple(s) for s in cfg.anchor_sizes),
                              (tuple(cfg.aspect_ratios),) * len(cfg.anchor_sizes))
    names = [str(i) for i in cfg.fpn_levels]
    # Box head: one GN conv then an FC layer (a 2-conv head cost ~30 % of CPU inference).
    box_head = FastRCNNConvFCHead((c, 7, 7), [c], [256], norm_layer=_gn)
    mask_head = MaskRCNNHeads(c, [c, c, c], 1, norm_layer=_gn)
    if cfg.in_channels == 1:
        mean, std = [0.5], [0.25]
    else:  # grey/255, relative depth / DEPTH_SCALE_M, valid flag
        mean, std = [0.5, 0.0, 0.5], [0.25, 1.0, 0.5]
    model = MaskRCNN(
        backbone, num_classes=None,
        min_size=cfg.min_size, max_size=cfg.max_size, image_mean=mean, image_std=std,
        rpn_anchor_generator=anchors,
        rpn_pre_nms_top_n_train=1000, rpn_pre_nms_top_n_test=500,
        rpn_post_nms_top_n_train=300, rpn_post_nms_top_n_test=150,
        rpn_batch_size_per_image=128,
        box_roi_pool=MultiScaleRoIAlign(names, 7, 2), box_head=box_head,
        box_predictor=FastRCNNPredictor(256, len(cfg.classes) + 1),
        box_batch_size_per_image=64, box_detections_per_img=40,
        mask_roi_pool=MultiScaleRoIAlign(names, 14, 2), mask_head=mask_head,
        mask_predictor=MaskRCNNPredictor(c, c, len(cfg.classes) + 1),
    )
    return model


def to_input(grey: np.ndarray, depth: np.ndarray, cfg: ModelConfig) -> torch.Tensor:
    """CxHxW float tensor: grey/255 [, relative depth / 5 cm clipped, valid flag]."""
    g = torch.from_numpy(np.ascontiguousarray(grey, dtype=np.float32) / 255.0)[None]
    if cfg.in_channels == 1:
        return g
    d = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    med = float(np.median(d[valid])) if valid.any() else 1.0
    rel = np.where(valid, (med - d) / DEPTH_SCALE_M, 0.0).clip(-4, 4).astype(np.float32)  # + = nearer
    return torch.cat([g, torch.from_numpy(rel)[None], torch.from_numpy(valid.astype(np.float32))[None]])


def save_export(model: nn.Module, cfg: ModelConfig, path: str | Path, meta: dict | None = None) -> int:
    """Write weights in fp16 plus the config; returns the file size in bytes."""
    sd = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": asdict(cfg), "state_dict": sd, "meta": meta or {}}, path)
    return path.stat().st_size


def config_from_dict(d: dict) -> ModelConfig:
    d = dict(d)
    for k in ("classes", "widths", "blocks", "fpn_levels", "aspect_ratios"):
        d[k] = tuple(d[k])
    d["anchor_sizes"] = tuple(tuple(a) for a in d["anchor_sizes"])
    return ModelConfig(**d)


class Predictor:
    """Inference wrapper: numpy grey/depth in, `Instance`s out."""

    def __init__(self, model: nn.Module, cfg: ModelConfig, device: str = "cpu") -> None:
        self.model = model.to(device).eval()
        self.cfg = cfg
        self.device = device

    @staticmethod
    def load(path: str | Path, device: str | None = None) -> "Predictor":
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: model file not found (train one: see docs/perception.md)")
        blob = torch.load(path, map_location="cpu", weights_only=False)
        sd = blob.get("state_dict", blob.get("model")) if isinstance(blob, dict) else None
        if sd is None or "config" not in blob:
            raise ValueError(f"{path}: not a perception model file (expected keys config and "
                             "state_dict, or a training checkpoint with config and model)")
        cfg = config_from_dict(blob["config"])
        model = build_model(cfg)
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in sd.items()})
        device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        return Predictor(model, cfg, device)

    @torch.no_grad()
    def predict(self, grey: np.ndarray, depth: np.ndarray, score_threshold: float = 0.5,
                fx: float | None = None, around_valid: bool | None = None) -> list[Instance]:
        """Segment one image. With the camera's `fx` (px), the image is rescaled so the parts have
        the pixel size the network was trained at (`ModelConfig.px_per_m`); without it, the training camera is assumed.
        If the caller blanked (NaN) the depth outside a region of interest, only a window around
        it is processed (perception/window.py: with `fx`, a window of the network's aspect at its
        pixel scale, grey kept in all of it; without, the region's bounding box). Masks come back
        at full image size. `around_valid`: cut the window around the pixels with depth (True)
        or not (False) whatever their share; None: when they are under 60 % of the image (a
        caller that crops the image to its area of interest says True)."""
        check_inputs(grey, depth)
        from perception.window import window

        h, w = grey.shape
        valid = np.isfinite(depth) & (depth > 0)
        y0, y1, x0, x1 = 0, h, 0, w
        t = self.model.transform
        saved = (t.min_size, t.max_size)
        # an ROI was blanked around: crop to it
        roi = bool(valid.any()) and (valid.mean() < 0.6 if around_valid is None else around_valid)
        scale = None
        if fx is not None and valid.any():
            scale = self.cfg.px_per_m / (float(fx) / float(np.median(depth[valid])))
        if roi:
            # with fx: a window of the network's aspect around the ROI, at least the network's
            # input at its pixel scale (perception/window.py; the cell-like training scenes are cut
            # the same way), resized to the network input; without fx: the ROI's bounding box
            y0, y1, x0, x1 = window(valid, scale, net_hw=(self.cfg.min_size, self.cfg.max_size))
        elif scale is not None:
            t.min_size, t.max_size = (max(32, round(h * scale)),), max(32, round(w * scale))
        g, d = grey[y0:y1, x0:x1], depth[y0:y1, x0:x1]
        try:
            x = to_input(g, d, self.cfg).to(self.device)
            out = self.model([x])[0]
        finally:
            t.min_size, t.max_size = saved
        res = []
        for m, s, l in zip(out["masks"], out["scores"], out["labels"]):
            if float(s) < score_threshold:
                continue
            crop = (m[0] > 0.5).cpu().numpy()
            if not crop.any():
                continue
            mask = np.zeros((h, w), bool)
            mask[y0:y1, x0:x1] = crop
            res.append(Instance.from_mask(mask, float(s), self.cfg.classes[int(l) - 1]))
        res.sort(key=lambda i: -i.score)
        return res


def n_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())

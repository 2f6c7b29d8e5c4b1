"""The instance-segmentation interface used by the decaking Localize behaviour.

Any segmenter (the learned Mask R-CNN, the classical depth-based one, a test double) implements
`Segmenter.segment(grey, depth) -> list[Instance]`. Inputs come straight from a `DepthFrame`:
`grey` is HxW uint8, `depth` is HxW float32 in metres with NaN where the camera has no return.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass
class Instance:
    """One detected object.

    mask:  HxW bool, True on the object's pixels.
    score: confidence in [0, 1].
    label: class name (e.g. "insole", "pump_housing").
    box:   (x0, y0, x1, y1) pixel bounds, x1/y1 exclusive.
    """

    mask: np.ndarray
    score: float
    label: str
    box: tuple[int, int, int, int]

    @staticmethod
    def from_mask(mask: np.ndarray, score: float, label: str) -> "Instance":
        """Build an Instance whose box is the mask's tight bounding box."""
        mask = np.asarray(mask, dtype=bool)
        ys, xs = np.nonzero(mask)
        if len(xs) == 0:
            box = (0, 0, 0, 0)
        else:
            box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
        return Instance(mask=mask, score=float(score), label=str(label), box=box)

    @property
    def area(self) -> int:
        return int(self.mask.sum())


@runtime_checkable
class Segmenter(Protocol):
    """Instance segmentation of a bin scene."""

    def segment(self, grey: np.ndarray, depth: np.ndarray) -> list[Instance]:
        """Return the instances found in the image, highest score first."""
        ...


def check_inputs(grey: np.ndarray, depth: np.ndarray) -> None:
    """Raise ValueError with a clear message if the images do not follow the interface."""
    if grey.ndim != 2 or grey.dtype != np.uint8:
        raise ValueError(f"grey must be HxW uint8, got shape {grey.shape} dtype {grey.dtype}")
    if depth.shape != grey.shape:
        raise ValueError(f"depth shape {depth.shape} differs from grey shape {grey.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise ValueError(f"depth must be float metres, got dtype {depth.dtype}")


DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "maskrcnn_default.pt"


class MaskRCNNSegmenter:
    """Segmenter backed by the trained Mask R-CNN (see perception/models/ and docs/perception.md).

    The network and its weights are loaded lazily on the first call so that importing this module
    stays cheap for code that only needs the interface.
    """

    accepts_fx = True   # segment(..., fx=) rescales to the network's pixel scale

    def __init__(self, model_path: str | Path = DEFAULT_MODEL, score_threshold: float = 0.5,
                 device: str | None = None, fx: float | None = None,
                 labels: "tuple[str, ...] | list[str] | None" = None,
                 threads: int | None = 1) -> None:
        """`fx`: the camera's focal length in pixels (DepthFrame.intrinsics.fx). Give it when the
        camera differs from the training camera (320 x 256, fx = 500 px, ~0.9 m): the image is
        then rescaled so parts have the pixel size the network learnt. Blank (NaN) the depth
        outside the bin to have only the bin processed. `labels`: keep only instances of these
        classes (a job that handles insoles only drops pump-class detections, which on the cell's
        bin floor are false positives; see docs/perception.md). `threads`: torch's CPU threads
        for inference (None: torch's default, one per core); one by default, so the network
        does not take a second core from the cell's own loop (in simulation, the physics)."""
        self.model_path = Path(model_path)
        self.score_threshold = float(score_threshold)
        self.device = device
        self.fx = fx
        self.labels = tuple(labels) if labels is not None else None
        self.threads = threads
        self._predictor = None

    def _load(self):
        if self._predictor is None:
            from perception.models.maskrcnn import Predictor
            if self.threads is not None:
                import torch
                torch.set_num_threads(int(self.threads))

            self._predictor = Predictor.load(self.model_path, device=self.device)
        return self._predictor

    @property
    def config(self):
        """The network's `ModelConfig` (input size, pixel scale, classes); loads the model."""
        return self._load().cfg

    def segment(self, grey: np.ndarray, depth: np.ndarray, fx: float | None = None,
                around_valid: bool | None = None) -> list[Instance]:
        """Instances, highest score first. `fx` (px, e.g. `frame.intrinsics.fx`) overrides the
        constructor's: a caller with a `DepthFrame` should pass it, since without it the network
        assumes the training camera and a camera of another pixel scale gets few detections."""
        check_inputs(grey, depth)
        fx = self.fx if fx is None else fx
        if fx is not None and not (np.isfinite(fx) and fx > 0):
            raise ValueError(f"fx must be a positive focal length in pixels, got {fx!r}")
        pred = self._load()
        if self.labels is not None and not set(self.labels) <= set(pred.cfg.classes):
            raise ValueError(f"labels {sorted(set(self.labels) - set(pred.cfg.classes))} are not classes of "
                             f"{self.model_path} (it has {list(pred.cfg.classes)})")
        out = pred.predict(grey, depth, score_threshold=self.score_threshold, fx=fx,
                           around_valid=around_valid)
        return out if self.labels is None else [i for i in out if i.label in self.labels]

"""Figures for the docs: a data set's contact sheet, and ground truth beside the network's masks.

    python -m perception.synth.figure DATA OUT.png [N]
    python -m perception.synth.figure predictions MODEL OUT.png DATA [DATA ...]
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def contact_sheet(data: str, out: str, n: int = 3) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from perception.dataset import CocoScenes

    ds = CocoScenes(data)
    fig, axes = plt.subplots(n, 3, figsize=(9, 2.4 * n), dpi=90)
    for r in range(n):
        grey, depth, masks, labels, im = ds.load(r * max(1, len(ds) // n))
        inst = np.zeros(grey.shape, int)
        for k, m in enumerate(masks):
            inst[m] = k + 1
        axes[r, 0].imshow(grey, cmap="gray", vmin=0, vmax=255)
        axes[r, 1].imshow(depth, cmap="viridis")
        axes[r, 2].imshow(np.ma.masked_equal(inst, 0), cmap="tab20", interpolation="nearest")
        axes[r, 0].set_ylabel(im["task"])
        for a in axes[r]:
            a.set_xticks([]); a.set_yticks([])
    for a, t in zip(axes[0], ("grey", "depth (m, NaN white)", "instance masks")):
        a.set_title(t)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)


def predictions_sheet(model: str, data: list[str], out: str, index: int = 0, score: float = 0.5) -> None:
    """Ground truth beside the network's masks (score >= `score`) for one image of each set."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from perception.dataset import CocoScenes
    from perception.segmenter import MaskRCNNSegmenter

    seg = MaskRCNNSegmenter(model, score_threshold=score, device="cpu")
    fig, axes = plt.subplots(len(data), 3, figsize=(9, 2.6 * len(data)), dpi=90, squeeze=False)
    for r, d in enumerate(data):
        grey, depth, masks, labels, im = CocoScenes(d).load(index)
        gt = np.zeros(grey.shape, int)
        for k, m in enumerate(masks):
            gt[m] = k + 1
        pr = np.zeros(grey.shape, int)
        insts = seg.segment(grey, depth)
        for k, inst in enumerate(reversed(insts)):  # highest score drawn last (on top)
            pr[inst.mask] = k + 1
        axes[r, 0].imshow(grey, cmap="gray", vmin=0, vmax=255)
        axes[r, 1].imshow(np.ma.masked_equal(gt, 0), cmap="tab20", interpolation="nearest")
        axes[r, 2].imshow(np.ma.masked_equal(pr, 0), cmap="tab20", interpolation="nearest")
        axes[r, 0].set_ylabel(Path(d).name)
        axes[r, 2].set_xlabel(f"{len(insts)} detections (score >= {score})")
        for a in axes[r]:
            a.set_xticks([]); a.set_yticks([])
    for a, t in zip(axes[0], ("grey", "ground truth", "network")):
        a.set_title(t)
    fig.tight_layout()
    fig.savefig(out)


if __name__ == "__main__":
    if sys.argv[1] == "predictions":
        predictions_sheet(sys.argv[2], sys.argv[4:], sys.argv[3])
    else:
        contact_sheet(sys.argv[1], sys.argv[2], int(sys.argv[3]) if len(sys.argv) > 3 else 3)

"""What the network sees in the decaking cell: run the decaking tree on cells/sim.yaml with the
network in Localize, save every input the network gets (Localize blanks the depth outside the
region grown by `network_pad` and gives the camera's fx) and its detections, and draw chosen frames
(grey and depth inside the blanked area's box, detections with score >= 0.3, before Localize keeps
those inside the region and clips them).

    python -m perception.cell_frames runs/perception/cellframes --frames 0,2,27 \
        --png docs/figures/perception_cell_frames.png

Frames are numbered in Localize call order (origin bin, flipper exit, ...). Diagnostic only.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


class _Recording:
    """A segmenter that records its inputs and outputs (score >= 0.3), returns those >= 0.5."""

    def __init__(self, out: Path, fx: float) -> None:
        from perception.segmenter import MaskRCNNSegmenter

        self.seg, self.out, self.n = MaskRCNNSegmenter(fx=fx, score_threshold=0.3), out, 0

    def segment(self, grey: np.ndarray, depth: np.ndarray, fx: float | None = None) -> list:
        ins = self.seg.segment(grey, depth, fx=fx)
        masks = np.array([i.mask for i in ins]) if ins else np.zeros((0, *grey.shape), bool)
        np.savez_compressed(self.out / f"f{self.n:03d}.npz", grey=grey, depth=depth, masks=masks,
                            scores=np.array([i.score for i in ins]), labels=np.array([i.label for i in ins]))
        self.n += 1
        return [i for i in ins if i.score >= 0.5]


def record(out: Path, parts: int = 3, seed: int = 1, max_sim_s: float = 80.0) -> int:
    from cell.demo import TREE, derived_cell
    from cell.runner import run_tree

    out.mkdir(parents=True, exist_ok=True)

    def on_run(run) -> None:
        cam = [d for d in run.context.devices.values() if hasattr(d, "intrinsics") and hasattr(d, "capture")][0]
        k = cam.intrinsics() if callable(cam.intrinsics) else cam.intrinsics
        run.context.services["segmenter:maskrcnn"] = _Recording(out, float(k.fx))

    journal = out / "journal.sqlite"
    journal.unlink(missing_ok=True)
    r = run_tree(TREE, derived_cell(parts, out), seed=seed, params={"brush_time_s": 2.0, "segmenter": "maskrcnn"},
                 journal_path=journal, on_run=on_run, params_from_cli=False, max_sim_s=max_sim_s)
    print(r.exit_reason)
    return len(list(out.glob("f*.npz")))


def draw(out: Path, frames: list[int], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(len(frames), 3, figsize=(9, 2.8 * len(frames)), squeeze=False)
    for row, i in zip(axs, frames):
        z = np.load(out / f"f{i:03d}.npz")
        g, d, m = z["grey"], z["depth"], z["masks"]
        v = np.isfinite(d)
        ys, xs = np.nonzero(v)
        sl = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
        lab = np.zeros(g.shape)
        for k, mk in enumerate(m):
            lab[mk] = k + 1
        row[0].imshow(g[sl], cmap="gray"); row[0].set_title(f"network input {i}: grey (box of the grown region)", fontsize=8)
        row[1].imshow(np.where(v, d, np.nan)[sl]); row[1].set_title("depth (NaN outside the region + network_pad)", fontsize=8)
        row[2].imshow(lab[sl], cmap="tab20", vmin=0, vmax=20)
        row[2].set_title(" ".join(f"{str(l).replace('pump_', '')} {s:.2f}" for l, s in zip(z["labels"], z["scores"]))
                         or "no detection >= 0.3", fontsize=7)
        for a in row:
            a.set_xticks([]); a.set_yticks([])
    fig.tight_layout()
    fig.savefig(png, dpi=60)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="folder for the recorded Localize inputs")
    ap.add_argument("--frames", default="0,2,27", help="comma list of Localize calls to draw")
    ap.add_argument("--png", default=None)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--parts", type=int, default=3)
    a = ap.parse_args(argv)
    out = Path(a.out)
    n = record(out, a.parts, a.seed)
    frames = [int(x) for x in a.frames.split(",") if x.strip()]
    bad = [f for f in frames if f >= n]
    if bad:
        print(f"error: frames {bad} not recorded ({n} Localize calls)")
        return 2
    if a.png:
        draw(out, frames, Path(a.png))
        print(f"wrote {a.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Mask mAP@0.5 of any `Segmenter` on a synthetic test set (faster-coco-eval, COCO protocol).

    python -m perception.cli evaluate --model models/maskrcnn_default.pt --data data/perception/test_pump
    python -m perception.cli evaluate --classical --data data/perception/test_insole

Reports class-aware mAP@0.5 (mean of per-class AP, COCO's 101-point interpolation), per-class AP,
class-agnostic AP@0.5 (used for the classical segmenter, which has no classes), and the mean
segmentation time per image.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from perception.dataset import CocoScenes
from perception.segmenter import Segmenter


def _ap50(gt_dict: dict, results: list[dict], use_cats: bool, cat_ids: list[int] | None = None) -> float:
    from faster_coco_eval import COCO, COCOeval_faster

    if not results:
        return 0.0
    gt = COCO(); gt.dataset = json.loads(json.dumps(gt_dict)); gt.createIndex()
    dt = gt.loadRes(json.loads(json.dumps(results)))
    ev = COCOeval_faster(gt, dt, "segm")
    ev.params.iouThrs = np.array([0.5])
    ev.params.useCats = int(use_cats)
    if cat_ids is not None:
        ev.params.catIds = cat_ids
    ev.evaluate(); ev.accumulate()
    prec = ev.eval["precision"][0, :, :, 0, -1]  # [recall, class] at IoU 0.5, all areas, maxDets 100
    per_class = [float(np.mean(prec[:, k][prec[:, k] > -1])) if np.any(prec[:, k] > -1) else float("nan")
                 for k in range(prec.shape[1])]
    vals = [v for v in per_class if not np.isnan(v)]
    return float(np.mean(vals)) if vals else 0.0


def bin_roi(im: dict, shape: tuple[int, int]) -> np.ndarray | None:
    """Mask of the bin opening (from the scene metadata), or None if the set has no such record."""
    import cv2

    poly = im.get("meta", {}).get("bin", {}).get("opening_px")
    if not poly:
        return None
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(np.array(poly)).astype(np.int32)], 1)
    return m.astype(bool)


def evaluate(segmenter: Segmenter, data: str | Path, limit: int | None = None, warmup: int = 1,
             blank_outside_bin: bool = False) -> dict:
    """Run `segmenter` on every image of the set and score it.

    blank_outside_bin: set the depth outside the bin opening to NaN first, as Localize does for
    the classical segmenter (the cell knows where its bin is)."""
    from pycocotools import mask as mask_util

    ds = CocoScenes(data)
    name_to_id = {v: k for k, v in ds.categories.items()}
    n = len(ds) if limit is None else min(limit, len(ds))
    results, times = [], []
    images = ds.images[:n]
    for i in range(n):
        grey, depth, _, _, im = ds.load(i)
        if blank_outside_bin:
            roi = bin_roi(im, depth.shape)
            if roi is None:
                raise ValueError(f"{data}: image {im['file_name']} has no bin opening in its metadata")
            depth = np.where(roi, depth, np.nan).astype(np.float32)
        # cell-like sets (synth --style cell) store the segmenter's window around a station; the
        # network is given the focal length that makes it see the whole window, as in training
        kw = {}
        if im.get("meta", {}).get("fx") and getattr(segmenter, "accepts_fx", False):
            kw = {"fx": float(im["meta"]["fx"])}
        if i < warmup:  # first call loads the model / allocates: not part of the per-image time
            segmenter.segment(grey, depth, **kw)
        t0 = time.perf_counter()
        insts = segmenter.segment(grey, depth, **kw)
        times.append(time.perf_counter() - t0)
        for inst in insts:
            rle = mask_util.encode(np.asfortranarray(inst.mask.astype(np.uint8)))
            rle["counts"] = rle["counts"].decode("ascii")
            results.append({"image_id": im["id"], "category_id": name_to_id.get(inst.label, 1),
                            "segmentation": rle, "score": float(inst.score)})
    ids = {im["id"] for im in images}
    gt = {"images": images, "categories": ds.coco["categories"],
          "annotations": [a for a in ds.coco["annotations"] if a["image_id"] in ids]}
    present = sorted({a["category_id"] for a in gt["annotations"]})
    per_class = {ds.categories[c]: round(_ap50(gt, results, True, [c]), 4) for c in present}
    return {
        "data": str(data), "images": n, "instances": len(gt["annotations"]),
        "map50": round(float(np.mean(list(per_class.values()))) if per_class else 0.0, 4),
        "ap50_per_class": per_class,
        "ap50_class_agnostic": round(_ap50(gt, results, False), 4),
        "seconds_per_image": round(float(np.mean(times)), 4) if times else None,
        "detections": len(results), "blank_outside_bin": blank_outside_bin,
    }


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("evaluate", help="mask mAP@0.5 of a segmenter on a test set")
    p.add_argument("--data", nargs="+", required=True, help="test set directories")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--model", help="model file (fp16 export or a training checkpoint)")
    g.add_argument("--classical", action="store_true", help="evaluate perception.classical instead")
    p.add_argument("--score", type=float, default=0.05, help="keep detections above this score")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--blank-outside-bin", action="store_true",
                   help="NaN the depth outside the bin opening first (as Localize does)")
    p.add_argument("--json", help="also write the results here")
    p.add_argument("--fx", type=float, default=None,
                   help="camera focal length (px): rescale images to the training pixel scale "
                        "(the synthetic sets' camera has fx = 500)")
    p.set_defaults(func=_run)


def make_segmenter(model: str | None, classical: bool, score: float = 0.05,
                   fx: float | None = None) -> Segmenter:
    if classical:
        from perception.classical import ClassicalSegmenter

        return ClassicalSegmenter()
    from perception.segmenter import MaskRCNNSegmenter

    # threads=None: keep the count `--threads` set (the segmenter's own default is one)
    return MaskRCNNSegmenter(model, score_threshold=score, fx=fx, threads=None)


def _run(args) -> int:
    import torch

    torch.set_num_threads(args.threads)
    try:
        seg = make_segmenter(args.model, args.classical, args.score, args.fx)
        out = {d: evaluate(seg, d, blank_outside_bin=args.blank_outside_bin) for d in args.data}
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}")
        return 2
    print(json.dumps(out, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0

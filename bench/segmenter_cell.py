"""The segmenters on the decaking cell's own captures, against the simulator's truth.

Runs the demo job (`cell demo`) on each pile of `--seeds` (a fresh process per seed, like
bench/decaking_seeds.py), keeps every capture Localize analyses in the origin bin (its area of
interest: grey, depth, the region's pixels) with the camera's per-object truth (a simulator-only
buffer that behaviours never read), then segments every capture again with each variant of the
classical segmenter and counts, against the truth:

- instances; *merged*: two or more parts each make >= 20 % of the instance (how a pick point ends
  up on two parts), and of those the ones larger than 1.15 x one part (what Localize's
  `part_area` check can tell);
- parts (>= 300 pixels visible in the region); *split*: two or more instances each hold >= 20 % of
  the part's visible pixels; *found*: an instance with IoU >= 0.5.

Variants: `classical` (no part area: the segmenter as it was until session 12),
`classical+part_area` (the tree's `part_area_cm2`, 163 cm2 for the insole: the two-plane split)
and `maskrcnn` (the committed network as Localize runs it, on the same scene rendered as its own
area of interest sees it: the window around the region, grey around the bin included).
Figures to bench/results/segmenter_cell.json.

Run: .venv/bin/python bench/segmenter_cell.py --seeds 1 2 3 4 5 6 --parts 10
     (--reuse evaluates the captures already in --frames without running the piles again)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

PART_AREA_CM2 = 163.0   # trees/decaking.yaml part_area_cm2 (the insole seen from above)
MIN_VISIBLE_PX = 300
SHARE = 0.2


def _capture_seed(parts: int, seed: int, frames: str) -> int:
    """One pile in this process: run the demo with Localize's analysis hooked to save captures."""
    import behaviors.decaking as D
    from cell.demo import run_demo

    out = Path(frames)
    out.mkdir(parents=True, exist_ok=True)
    saved = [0]
    analyse = D.Localize.analyse

    def hooked(self, frame, region):
        result = analyse(self, frame, region)
        if self.params.region == "origin_bin" and self.params.segmenter == "classical":
            truth = self.device("camera").ground_truth(frame)
            f = frame.cropped(frame.roi) if frame.roi is not None else frame
            body = truth["body_mask"]
            if frame.roi is not None:
                r = frame.roi
                body = body[r.v0:r.v1, r.u0:r.u1]
            roi = D.roi_mask(f, region, margin=0.01)
            parts_px = [int(b) for b in truth["part_ids"]]
            np.savez_compressed(out / f"s{seed}_{saved[0]:03d}.npz", grey=D._grey(f.image),
                                depth=f.depth.astype(np.float32), roi=roi,
                                body=body.astype(np.int32), parts=np.asarray(parts_px, np.int32),
                                fx=np.float64(f.intrinsics.fx),
                                median_px=np.int32(self.params.depth_median_px),
                                t=np.float64(self.now))
            _save_network_view(self, region, out / f"n{seed}_{saved[0]:03d}.npz")
            saved[0] += 1
        return result

    D.Localize.analyse = hooked
    try:
        # the piles run with the classical segmenter (its captures are its area of interest;
        # the network's view of each is rendered beside it): the runs of the earlier sessions
        run_demo(parts, 20.0, seed, out / f"run_{seed}", rerun=False, quiet=True, segmenter="classical")
    finally:
        D.Localize.analyse = analyse
    return saved[0]


_NETWORK = []


def _network():
    """The committed network (models/maskrcnn_default.pt), loaded once per process."""
    if not _NETWORK:
        from perception.segmenter import MaskRCNNSegmenter
        _NETWORK.append(MaskRCNNSegmenter())
    return _NETWORK[0]


def _save_network_view(loc, region, path: Path) -> None:
    """The same scene as the network's Localize would capture it (its area of interest, the
    window around the region grown by `network_pad`; perception/window.py `capture_box`), with
    the camera's truth. Rendered now, on the camera's noise generator saved and restored, so the
    run goes on exactly as without it."""
    import behaviors.decaking as D
    from drivers.types import PixelBox
    from perception.window import capture_box

    cam = loc.device("camera")
    cam = getattr(cam, "_inner", cam)
    k = cam.intrinsics
    net = _network().config
    y0, y1, x0, x1 = capture_box(k, cam.pose, region.lo, region.hi, grow=loc.params.network_pad,
                                 px_per_m=net.px_per_m, net_hw=(net.min_size, net.max_size))
    state = cam._rng.bit_generator.state   # the simulator's camera (a bench: its internals)
    try:
        frame = cam.render(roi=PixelBox(x0, y0, x1, y1))
        body = cam.ground_truth(frame)["body_mask"]
    finally:
        cam._rng.bit_generator.state = state
    parts_px = [int(b) for b in cam.ground_truth(frame)["part_ids"]]
    np.savez_compressed(path, grey=D._grey(frame.image), depth=frame.depth.astype(np.float32),
                        roi=D.roi_mask(frame, region, margin=0.01), body=body.astype(np.int32),
                        parts=np.asarray(parts_px, np.int32),
                        k=np.array([k.width, k.height, k.fx, k.fy, k.cx, k.cy], np.float64),
                        pose=cam.pose.as_matrix(), lo=np.asarray(region.lo, float),
                        hi=np.asarray(region.hi, float))


def _in_fresh_process(parts: int, seed: int, frames: Path) -> int:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as ex:
        return ex.submit(_capture_seed, parts, seed, str(frames)).result()


def _score(tot: dict, masks: list, body: np.ndarray, roi: np.ndarray, parts_px: np.ndarray,
           depth: np.ndarray, fx: float) -> None:
    """Add one capture's instances (masks) to the counts, against the camera's truth."""
    parts = [b for b in np.unique(body[roi]) if b in set(parts_px.tolist())
             and int(((body == b) & roi).sum()) >= MIN_VISIBLE_PX]
    tot["captures"] += 1
    tot["instances"] += len(masks)
    tot["parts"] += len(parts)
    for m in masks:
        n = int(m.sum())
        if sum(int((m & (body == b)).sum()) >= SHARE * n for b in parts) >= 2:
            tot["merged"] += 1
            area = float(np.nansum((np.where(m, depth, np.nan) / fx) ** 2))
            tot["merged_larger_than_a_part"] += area > 1.15 * PART_AREA_CM2 * 1e-4
    for b in parts:
        vis = (body == b) & roi
        n = int(vis.sum())
        tot["parts_split"] += sum(int((m & vis).sum()) >= SHARE * n for m in masks) >= 2
        tot["parts_found"] += any((m & vis).sum() / max((m | vis).sum(), 1) >= 0.5 for m in masks)


def _totals() -> dict:
    return {"captures": 0, "instances": 0, "merged": 0, "merged_larger_than_a_part": 0,
            "parts": 0, "parts_split": 0, "parts_found": 0, "seconds": 0.0}


def evaluate(paths: list[Path], part_area_m2: float | None) -> dict:
    """Merges, splits and found parts of the classical segmenter over the captures."""
    import behaviors.decaking as D
    from perception.classical import ClassicalSegmenter

    seg = ClassicalSegmenter()
    tot = _totals()
    for path in paths:
        c = np.load(path)
        depth = c["depth"]
        if int(c["median_px"]):
            depth = D._median_depth(depth, int(c["median_px"]))
        roi, body, fx = c["roi"], c["body"], float(c["fx"])
        depth = np.where(roi, depth, np.nan).astype(np.float32)
        t0 = time.perf_counter()
        inst = seg.segment(c["grey"], depth, focal_px=fx, part_area_m2=part_area_m2)
        tot["seconds"] += time.perf_counter() - t0
        _score(tot, [i.mask for i in inst], body, roi, c["parts"], depth, fx)
    tot["seconds_per_capture"] = round(tot.pop("seconds") / max(tot["captures"], 1), 4)
    return tot


def draw_spanning(cases: list, path: Path, share: float) -> None:
    """Six of the network's instances that lie on two parts (each >= `share` of the mask): the
    mask in red on the grey image, the simulator's part outlines in cyan."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    step = max(1, len(cases) // 6)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (name, grey, mask, body, roi, parts, shares, score) in zip(axes.flat, cases[::step][:6]):
        ys, xs = np.nonzero(roi)
        rgb = np.dstack([grey] * 3).astype(float) / 255
        rgb[mask] = 0.5 * rgb[mask] + 0.5 * np.array([1.0, 0.2, 0.2])
        b = np.where(np.isin(body, parts), body, -1)
        edge = np.zeros(body.shape, bool)
        edge[:-1] |= b[:-1] != b[1:]
        edge[:, :-1] |= b[:, :-1] != b[:, 1:]
        rgb[edge] = (0.0, 1.0, 1.0)
        ax.imshow(rgb[ys.min():ys.max() + 1, xs.min():xs.max() + 1])
        ax.set_title(f"{name}: score {score:.2f}, on two parts "
                     + " / ".join(f"{100 * x:.0f} %" for x in shares[:2]), fontsize=9)
    fig.suptitle(f"{len(cases)} of the network's instances on the cell's captures lie on two parts "
                 f"(each >= {share:.0%} of the mask; 6 shown; red: the mask as Localize keeps it, "
                 "cyan: the simulator's part outlines)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=70)
    plt.close(fig)


def evaluate_network(paths: list[Path], figure: Path | None = None, figure_share: float = 0.35) -> dict:
    """The same counts for the network, as Localize runs it (`_network_instances`: the window
    around the region grown by network_pad, detections kept by centroid or share inside the
    region and clipped to it), on the network's own view of each capture."""
    from types import SimpleNamespace

    import behaviors.decaking as D
    from drivers.types import CameraIntrinsics, DepthFrame, Pose
    from perception.localize import Region

    loc = D.Localize.__new__(D.Localize)
    loc.params = D.Localize.Params(segmenter="maskrcnn")
    seg = _network()
    tot = _totals()
    spanning: list = []
    for path in paths:
        c = np.load(path)
        w, h, fx, fy, cx, cy = c["k"].tolist()
        frame = DepthFrame(image=c["grey"], depth=c["depth"],
                           intrinsics=CameraIntrinsics(int(w), int(h), fx, fy, cx, cy),
                           camera_pose=Pose.from_matrix(c["pose"]))
        region = Region(tuple(c["lo"].tolist()), tuple(c["hi"].tolist()))
        roi = c["roi"]
        t0 = time.perf_counter()
        inst = loc._network_instances(seg, frame, c["grey"], region, roi)
        tot["seconds"] += time.perf_counter() - t0
        _score(tot, [i.mask for i in inst], c["body"], roi, c["parts"],
               np.where(roi, c["depth"], np.nan), fx)
        if figure is not None:
            body = c["body"]
            parts = [int(b) for b in np.unique(body[roi]) if b in set(c["parts"].tolist())
                     and int(((body == b) & roi).sum()) >= MIN_VISIBLE_PX]
            for i in inst:
                shares = sorted((float((i.mask & (body == b)).sum()) / max(i.area, 1)
                                 for b in parts), reverse=True)
                if len(shares) > 1 and shares[1] >= figure_share:
                    spanning.append((path.stem, c["grey"], i.mask, body, roi, parts, shares, i.score))
    tot["seconds_per_capture"] = round(tot.pop("seconds") / max(tot["captures"], 1), 4)
    if figure is not None and spanning:
        draw_spanning(spanning, figure, figure_share)
        tot[f"spanning_two_parts_{round(figure_share * 100)}pct"] = len(spanning)
    return tot


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6])
    ap.add_argument("--parts", type=int, default=10)
    ap.add_argument("--frames", default=str(ROOT / "runs" / "segmenter_cell"),
                    help="where the captures go (one .npz each)")
    ap.add_argument("--reuse", action="store_true", help="evaluate the captures already there")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "segmenter_cell.json"))
    ap.add_argument("--figure", default=str(ROOT / "docs" / "figures" / "perception_cell_spanning.png"),
                    help="picture of the network's instances that lie on two parts")
    args = ap.parse_args(argv)
    frames = Path(args.frames)
    started = time.time()
    if not args.reuse:
        for f in [*frames.glob("s*_*.npz"), *frames.glob("n*_*.npz")]:
            f.unlink()
        for k, seed in enumerate(args.seeds, 1):
            n = _in_fresh_process(args.parts, seed, frames)
            print(f"[{k}/{len(args.seeds)}] seed {seed}: {n} origin-bin captures "
                  f"({time.time() - started:.0f} s)", flush=True)
    paths = sorted(p for seed in args.seeds for p in frames.glob(f"s{seed}_*.npz"))
    if not paths:
        print(f"no captures in {frames} for seeds {args.seeds}", file=sys.stderr)
        return 1
    variants = {"classical": None, "classical+part_area": PART_AREA_CM2 * 1e-4}
    result = {"seeds": args.seeds, "parts_per_pile": args.parts, "captures": len(paths),
              "variants": {}}
    for name, area in variants.items():
        r = evaluate(paths, area)
        result["variants"][name] = r
        print(f"{name:22s} " + ", ".join(f"{k} {v}" for k, v in r.items()), flush=True)
    views = sorted(p for seed in args.seeds for p in frames.glob(f"n{seed}_*.npz"))
    if views:
        r = evaluate_network(views, figure=Path(args.figure))
        result["variants"]["maskrcnn"] = r
        print(f"{'maskrcnn':22s} " + ", ".join(f"{k} {v}" for k, v in r.items()), flush=True)
    result["definitions"] = (f"parts: >= {MIN_VISIBLE_PX} px visible in the region; merged: "
                             f">= 2 parts each >= {SHARE:.0%} of an instance; split: >= 2 instances "
                             f"each >= {SHARE:.0%} of a part's visible pixels; found: IoU >= 0.5; "
                             f"larger than a part: > 1.15 x {PART_AREA_CM2:.0f} cm2")
    result["command"] = "python bench/segmenter_cell.py " + " ".join(argv if argv is not None
                                                                       else sys.argv[1:])
    result["wall_s"] = round(time.time() - started, 1)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Perception figures: mask mAP@0.5 of the networks and the classical segmenter on the held-out sets.

    nice -n 10 .venv/bin/python bench/perception.py            # -> bench/results/perception.json
    nice -n 10 .venv/bin/python bench/perception.py --curve    # + learning curve PNG for the docs

Networks: `default` = models/maskrcnn_default.pt; ablation runs (same schedule and budget each)
under runs/perception/abl_<name>/last.pt: clean, naive, enhanced (grey+depth) and enhanced_grey.
`map50`: the image as it comes (the network resizes it to 240 x 192); `map50_scale_matched`: the
segmenter is given the camera's fx (as Localize can, from DepthFrame.intrinsics) and rescales the
image so parts have the training pixel size (the test camera is nearer than the training one).
Test sets: data/perception/test_insole and test_pump (generate them with the commands in
docs/perception.md). Timings are CPU, 1 torch thread, on the shared 2-core machine.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TEST_SETS = {"insole": REPO / "data/perception/test_insole", "pump": REPO / "data/perception/test_pump",
             # cell-like held-out set (synth --style cell --test): the decaking cell's camera and
             # stations, the segmenter's window around the origin bin / the flipper's exit tray
             "cell": REPO / "data/perception/test_cell"}
ABLATION = ("clean", "naive", "enhanced", "enhanced_grey")
SCENE_FX = 500.0  # px, the synthetic camera (perception/synth/scene.py SceneConfig)


def _summary(run: Path) -> dict:
    p = run / "summary.json"
    return json.loads(p.read_text()) if p.exists() else {}


def main() -> int:
    import torch

    from perception.evaluate import evaluate, make_segmenter

    ap = argparse.ArgumentParser()
    ap.add_argument("--curve", action="store_true", help="evaluate the default run's snapshots too")
    ap.add_argument("--curve-images", type=int, default=15, help="images per set for curve points")
    ap.add_argument("--skip-ablation", action="store_true")
    ap.add_argument("--nets", nargs="*", default=None,
                    help="evaluate only these networks (+ classical unless --no-classical); the "
                         "other entries of an existing results file are kept")
    ap.add_argument("--no-classical", action="store_true")
    ap.add_argument("--cell-camera", type=int, default=0, metavar="N",
                    help="also score the default model on N frames per task of the cell's simulated camera")
    ap.add_argument("--localize", type=int, default=0, metavar="PARTS",
                    help="also run the decaking cell (cells/sim.yaml, caked insoles) with each segmenter "
                         "in Localize and count parts picked / failed picks")
    ap.add_argument("--localize-seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--localize-variants", nargs="+", default=list(LOCALIZE_VARIANTS),
                    choices=list(LOCALIZE_VARIANTS), help="segmenters to run in Localize")
    ap.add_argument("--brush-time", type=float, default=5.0, help="brushing per side in --localize runs (s)")
    ap.add_argument("--localize-model", default=None, help="model file for the maskrcnn Localize runs "
                    "(default models/maskrcnn_default.pt)")
    ap.add_argument("--localize-key", default=None, help="store the --localize results under this key "
                    "of the results file (default: localize)")
    ap.add_argument("--only-localize", action="store_true",
                    help="run only the --localize comparison (other entries of the results file kept)")
    args = ap.parse_args()
    torch.set_num_threads(1)  # faster than 2 on the oversubscribed shared cores
    for name, d in TEST_SETS.items():
        # (the in-cell comparison needs no test set: the cell's own camera is the data)
        if not args.only_localize and not (d / "annotations.json").exists():
            print(f"missing test set {d}: see docs/perception.md to generate it")
            return 2
    res = REPO / "bench/results/perception.json"
    if args.only_localize:
        out = json.loads(res.read_text()) if res.exists() else {}
        key = args.localize_key or "localize"
        loc = dict(out.get(key, {}))
        loc.update(localize_in_cell(args.localize or 5, args.localize_seeds, args.brush_time,
                                    args.localize_variants,
                                    Path(args.localize_model) if args.localize_model else None))
        out[key] = loc
        res.write_text(json.dumps(out, indent=1))
        print(f"wrote {res}")
        return 0
    old = json.loads(res.read_text()) if res.exists() and args.nets is not None else {}
    out: dict = {"test_sets": {k: str(v.relative_to(REPO)) for k, v in TEST_SETS.items()},
                 "metric": "mask AP at IoU 0.5, COCO 101-point; map50 = mean over classes present",
                 "machine": "2 shared CPU cores (other jobs running), torch threads = 1", "networks": {}}
    for task in TEST_SETS:  # keep entries of networks not re-evaluated this time
        out[task] = dict(old.get(task, {}))
    out["networks"] = dict(old.get("networks", {}))
    for key in ("learning_curve", "cell_camera", "localize", "inference_timing", "inference_s_per_image",
                "model_size_mb", "train_images", "train_hours", "input"):
        if key in old:
            out[key] = old[key]
    classical = make_segmenter(None, True)
    for task, d in ([] if args.no_classical else TEST_SETS.items()):
        # The classical segmenter expects the depth blanked outside the bin (its contract);
        # it has no classes, so it is scored class-agnostic. Also scored on the raw image.
        # (the cell-like set is stored with the depth already blanked outside the station's region)
        r = evaluate(classical, d, blank_outside_bin=task != "cell")
        raw = evaluate(classical, d)
        out.setdefault(task, {})["classical_map50"] = r["ap50_class_agnostic"]
        out[task]["classical_map50_no_roi"] = raw["ap50_class_agnostic"]
        out[task]["classical_s_per_image"] = r["seconds_per_image"]
        print(task, "classical", r["ap50_class_agnostic"], raw["ap50_class_agnostic"], flush=True)
    nets = {"default": REPO / "models/maskrcnn_default.pt"}
    if not args.skip_ablation:
        for a in ABLATION:
            nets[a] = REPO / f"runs/perception/abl_{a}/last.pt"
    for net, path in nets.items():
        if args.nets is not None and net not in args.nets:
            continue
        if not path.exists():
            print(f"skip {net}: {path} not found")
            continue
        seg = make_segmenter(str(path), False)
        seg_fx = make_segmenter(str(path), False, fx=SCENE_FX)
        run = REPO / ("runs/perception/default" if net == "default" else f"runs/perception/abl_{net}")
        s = _summary(run)
        info = {"model": str(path.relative_to(REPO)), "train_images": s.get("train_images"),
                "train_iterations": s.get("iter"), "batch": s.get("batch"),
                "train_hours": round(s.get("train_s", 0) / 3600, 3), "input": s.get("input"),
                "schedule_complete": s.get("done")}
        for task, d in TEST_SETS.items():
            r = evaluate(seg, d)
            rf = evaluate(seg_fx, d)
            out[task][net] = {"map50": r["map50"], "ap50_per_class": r["ap50_per_class"],
                              "ap50_class_agnostic": r["ap50_class_agnostic"],
                              "map50_scale_matched": rf["map50"],
                              "ap50_per_class_scale_matched": rf["ap50_per_class"]}
            info.setdefault("s_per_image", []).append(r["seconds_per_image"])
            info.setdefault("s_per_image_scale_matched", []).append(rf["seconds_per_image"])
            print(task, net, r["map50"], r["ap50_per_class"], "scale-matched", rf["map50"], flush=True)
        info["inference_s_per_image"] = round(sum(info.pop("s_per_image")) / 2, 3)
        info["inference_s_per_image_scale_matched"] = round(sum(info.pop("s_per_image_scale_matched")) / 2, 3)
        out["networks"][net] = info
    if "default" in out["networks"]:
        dflt = out["networks"]["default"]
        out["inference_s_per_image"] = dflt["inference_s_per_image"]
        out["model_size_mb"] = round((REPO / "models/maskrcnn_default.pt").stat().st_size / 1e6, 2)
        out["train_images"] = dflt["train_images"]
        out["train_hours"] = dflt["train_hours"]
        out["input"] = dflt["input"]
    if "default" in out["networks"] and (args.nets is None or "default" in args.nets):
        out["inference_timing"] = timing(REPO / "models/maskrcnn_default.pt")
        out["inference_s_per_image"] = out["inference_timing"]["working_320x256_s"]
    if args.curve:
        out["learning_curve"] = learning_curve(args.curve_images)
    if args.cell_camera:
        out["cell_camera"] = cell_camera(REPO / "models/maskrcnn_default.pt", args.cell_camera)
    if args.localize:
        out["localize"] = localize_in_cell(args.localize, args.localize_seeds, args.brush_time,
                                           args.localize_variants)
    res.parent.mkdir(parents=True, exist_ok=True)
    res.write_text(json.dumps(out, indent=1))
    print(f"wrote {res}")
    print(markdown(out))
    return 0


def cell_camera(model: Path, n: int = 10) -> dict:
    """The default model on frames of the cell's simulated Ensenso (sim_drivers/devices/camera.py:
    640 x 512, fx 754.7 px, its own noise model and lighting) looking down from 1.5 m at test-pool
    scenes, with and without the fx rescale. Ground truth from the camera's segmentation buffer."""
    import types

    import numpy as np
    from pycocotools import mask as mask_util

    from perception.evaluate import _ap50
    from perception.segmenter import MaskRCNNSegmenter
    from perception.synth.parts import CLASSES, build_pool
    from perception.synth.scene import SceneConfig, SceneRenderer
    from perception.synth.generate import N_OBJECTS
    from sim_drivers.devices.camera import SimDepthCamera

    segs = {"no_rescale": MaskRCNNSegmenter(model, score_threshold=0.05, device="cpu")}
    out: dict = {"images_per_task": n, "camera": "SimDepthCamera 640x512 from (0, 0, 1.5) m"}
    with SceneRenderer() as r:
        world = types.SimpleNamespace(client=r.cid, child_rng=lambda name: np.random.default_rng(77))
        cam = SimDepthCamera.on_world(world, SimDepthCamera.Options(position=(0.0, 0.0, 1.5),
                                                                    look_at=(0.0, 0.0, 0.0)))
        segs["fx_rescale"] = MaskRCNNSegmenter(model, score_threshold=0.05, device="cpu",
                                               fx=cam.intrinsics.fx)
        for task in ("insole", "pump"):
            pool = build_pool("test", task)
            images, anns, res = [], [], {k: [] for k in segs}
            for i in range(n):
                sc = r.render(50_000 + i, pool, SceneConfig(n_objects=N_OBJECTS[task]), keep=True)
                frame = cam.render()
                r.clear()
                body = cam.ground_truth(frame)["body_mask"]
                images.append({"id": i + 1, "width": 640, "height": 512})
                for b, label in sc.meta["bodies"]:
                    m = body == b
                    if m.sum() < 30:
                        continue
                    rle = mask_util.encode(np.asfortranarray(m.astype(np.uint8)))
                    anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": CLASSES.index(label) + 1,
                                 "segmentation": {"size": rle["size"], "counts": rle["counts"].decode()},
                                 "area": float(m.sum()), "bbox": [float(v) for v in mask_util.toBbox(rle)],
                                 "iscrowd": 0})
                for k, seg in segs.items():
                    for inst in seg.segment(frame.image, frame.depth):
                        rle = mask_util.encode(np.asfortranarray(inst.mask.astype(np.uint8)))
                        res[k].append({"image_id": i + 1, "category_id": CLASSES.index(inst.label) + 1,
                                       "segmentation": {"size": rle["size"], "counts": rle["counts"].decode()},
                                       "score": inst.score})
            gt = {"images": images, "annotations": anns,
                  "categories": [{"id": j + 1, "name": c} for j, c in enumerate(CLASSES)]}
            present = sorted({a["category_id"] for a in anns})
            out[task] = {"instances": len(anns)}
            for k in segs:
                per = [_ap50(gt, res[k], True, [c]) for c in present]
                out[task][f"map50_{k}"] = round(float(np.mean(per)), 4)
            print("cell camera", task, out[task], flush=True)
    return out


# Localize variants: (tree parameter `segmenter`, segmenter service override). Since session 3
# Localize itself gives the network the camera's fx, a window around the region grown by
# `network_pad`, and keeps the job's classes (behaviors/decaking.py `_network_instances`), so
# "maskrcnn" is the tree as it is; the session-2 variants (maskrcnn_no_fx, maskrcnn_fx,
# maskrcnn_fx_insole) were overrides of a Localize that did none of that and are no longer run.
LOCALIZE_VARIANTS = {"classical": ("classical", None), "maskrcnn": ("maskrcnn", None)}


def localize_in_cell(parts: int, seeds: list[int], brush_time_s: float = 5.0,
                     variants: list[str] | None = None, model: Path | None = None) -> dict:
    """The decaking job of `cell demo` (cells/sim.yaml: its camera, origin bin, `parts` caked
    insoles) run once per seed with each segmenter in Localize: the classical one, the network as
    Localize builds it today (`MaskRCNNSegmenter()`, no intrinsics), the network given the
    camera's fx (the change proposed for behaviors/decaking.py) and the same keeping only the
    job's class (insole). Counts parts stowed, pick
    failures and what Localize saw. Brushing is shortened (it does not involve perception)."""
    import numpy as np

    from cell.demo import TREE, decaking_report, derived_cell, motion_limits
    from cell.runner import run_tree
    from perception.segmenter import MaskRCNNSegmenter

    out: dict = {"parts": parts, "seeds": seeds, "brush_time_s": brush_time_s,
                 "cell": "cells/sim.yaml (via cell.demo.derived_cell)", "tree": "trees/decaking.yaml"}
    for name in variants or list(LOCALIZE_VARIANTS):
        segmenter, _ = LOCALIZE_VARIANTS[name]
        rows = []
        for seed in seeds:
            out_dir = REPO / "runs/perception/localize" / f"{name}_s{seed}"
            info: dict = {}

            def on_run(run, info=info) -> None:
                if model is not None:   # another model file than the default (a candidate)
                    run.context.services["segmenter:maskrcnn"] = MaskRCNNSegmenter(model)

            journal = out_dir / "journal.sqlite"
            if journal.exists():
                journal.unlink()
            t0 = time.monotonic()
            result = run_tree(TREE, derived_cell(parts, out_dir), seed=seed,
                              params={"brush_time_s": brush_time_s, "segmenter": segmenter},
                              journal_path=journal, on_run=on_run, params_from_cli=False,
                              max_sim_s=120.0 * parts + 60.0)
            wall = time.monotonic() - t0
            if result.run_id is None:
                rows.append({"seed": seed, "error": result.exit_reason})
                continue
            rep = decaking_report(journal, result.run_id, {}, wall, motion_limits())
            import sqlite3
            db = sqlite3.connect(journal)
            loc = [json.loads(r[0]) for r in db.execute(
                "SELECT data FROM events WHERE run=? AND kind='localized'", (result.run_id,))]
            origin = [e for e in loc if e.get("region") == "origin_bin"]
            rows.append({"seed": seed, "parts_stowed": rep["parts_stowed"], "parts_rejected": rep["parts_rejected"],
                         "pick_failures": sum(p["retries"] for p in rep["per_part"]),
                         "failures_handled": rep["failures"], "exit_reason": rep["exit_reason"],
                         "sim_time_s": round(rep["sim_time_s"], 1), "wall_s": round(wall, 1),
                         "localize_calls": len(loc),
                         "origin_bin_instances_mean": round(float(np.mean([e["instances"] for e in origin])), 2) if origin else None,
                         "origin_bin_no_pickable": sum(1 for e in origin if not e["pickable"]),
                         "compute_s_median": round(float(np.median([e["compute_s"] for e in loc])), 3) if loc else None,
                         **info})
            print("localize", name, rows[-1], flush=True)
        ok = [r for r in rows if "error" not in r]
        mname = str(Path(model).resolve().relative_to(REPO)) if model is not None else "models/maskrcnn_default.pt"
        out[name] = {"runs": rows, "model": mname if segmenter == "maskrcnn" else None,
                     "parts_stowed": sum(r["parts_stowed"] for r in ok),
                     "pick_failures": sum(r["pick_failures"] for r in ok),
                     "parts_total": parts * len(ok)}
    return out


def timing(model: Path, n: int = 20) -> dict:
    """CPU time per image of the segmenter as Localize calls it (score >= 0.5): at the working
    resolution 320 x 256, and on a 640 x 512 image (the cell camera's size; a test image upsampled
    2x with fx doubled, so the segmenter rescales it back to the training pixel scale)."""
    import cv2
    import numpy as np

    from perception.dataset import CocoScenes
    from perception.segmenter import MaskRCNNSegmenter

    ds = CocoScenes(TEST_SETS["pump"])
    seg = MaskRCNNSegmenter(model, score_threshold=0.5, device="cpu")
    seg2 = MaskRCNNSegmenter(model, score_threshold=0.5, device="cpu", fx=2 * SCENE_FX)
    t1, t2 = [], []
    for i in range(n):
        g, d, *_ = ds.load(i % len(ds))
        g2 = cv2.resize(g, (640, 512), interpolation=cv2.INTER_LINEAR)
        d2 = cv2.resize(d, (640, 512), interpolation=cv2.INTER_NEAREST)
        if i == 0:
            seg.segment(g, d); seg2.segment(g2, d2)
        t0 = time.perf_counter(); seg.segment(g, d); t1.append(time.perf_counter() - t0)
        t0 = time.perf_counter(); seg2.segment(g2, d2); t2.append(time.perf_counter() - t0)
    r = {"images": n, "score_threshold": 0.5, "load_average_1min": round(__import__("os").getloadavg()[0], 1),
         "working_320x256_s": round(float(np.median(t1)), 3), "working_320x256_mean_s": round(float(np.mean(t1)), 3),
         "camera_640x512_fx_rescaled_s": round(float(np.median(t2)), 3)}
    print("timing", r, flush=True)
    return r


def markdown(out: dict) -> str:
    """The results as markdown tables (pasted into docs/perception.md)."""
    lines = ["| network | input | train iters x batch | train min | insole map50 | pump map50 (housing / cover / vane) | insole, scale-matched | pump, scale-matched | s/image |",
             "|---|---|---|---|---|---|---|---|---|"]
    for net, info in out.get("networks", {}).items():
        i, p = out["insole"].get(net, {}), out["pump"].get(net, {})
        pc = p.get("ap50_per_class", {})
        per = " / ".join(f"{pc.get(k, float('nan')):.3f}" for k in ("pump_base_housing", "pump_top_cover", "pump_vane"))
        lines.append(f"| {net} | {info.get('input')} | {info.get('train_iterations')} x {info.get('batch')} | "
                     f"{60 * (info.get('train_hours') or 0):.0f} | {i.get('map50', float('nan')):.3f} | "
                     f"{p.get('map50', float('nan')):.3f} ({per}) | {i.get('map50_scale_matched', float('nan')):.3f} | "
                     f"{p.get('map50_scale_matched', float('nan')):.3f} | {info.get('inference_s_per_image')} |")
    lines.append(f"| classical (bin blanked) | depth + grey | - | - | {out['insole'].get('classical_map50', float('nan')):.3f} | "
                 f"{out['pump'].get('classical_map50', float('nan')):.3f} (class-agnostic) | - | - | "
                 f"{out['insole'].get('classical_s_per_image')} |")
    return "\n".join(lines)


def learning_curve(n_images: int) -> list[dict]:
    """mAP@0.5 of the default run's snapshots (first n images of each test set) -> PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from perception.evaluate import evaluate, make_segmenter

    run = REPO / "runs/perception/default"
    snaps = sorted(run.glob("snap_*.pt")) + [run / "last.pt"]
    cache_path = run / "curve_cache.json"  # snapshots never change: evaluate each once
    cache = json.loads(cache_path.read_text()) if cache_path.exists() else {}
    pts = []
    for sp in snaps:
        if not sp.exists():
            continue
        t = torch.load(sp, map_location="cpu", weights_only=False)["train_s"]
        key = f"{sp.name}@{t:.1f}/{n_images}"
        row = dict(cache.get(key, {"snapshot": sp.name, "train_min": round(t / 60, 1)}))
        missing = [task for task in TEST_SETS if task not in row]   # e.g. a test set added later
        if missing:
            seg = make_segmenter(str(sp), False)
            for task in missing:
                row[task] = evaluate(seg, TEST_SETS[task], limit=n_images)["map50"]
            cache[key] = row
            cache_path.write_text(json.dumps(cache, indent=1))
        pts.append(row)
        print("curve", row, flush=True)
    pts.sort(key=lambda r: r["train_min"])
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for task in TEST_SETS:
        ax.plot([p["train_min"] for p in pts], [p[task] for p in pts], "o-",
                label="cell-like test set" if task == "cell" else f"{task} test set")
    ax.axvline(122.0, color="grey", ls=":", lw=1)
    ax.text(123.0, 0.03, "session 3: + cell-like scenes", fontsize=7, color="grey")
    ax.set_xlabel("training time (min, 2 shared CPU cores)")
    ax.set_ylabel(f"mask mAP@0.5 (first {n_images} test images)")
    ax.set_ylim(0, 1); ax.grid(alpha=0.3); ax.legend()
    ax.set_title("default network, grey+depth (+ cell-like scenes from 122 min)", fontsize=10)
    fig.tight_layout()
    png = REPO / "docs/figures/perception_learning_curve.png"
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png)
    return pts


if __name__ == "__main__":
    t0 = time.time()
    rc = main()
    print(f"bench took {time.time() - t0:.0f} s")
    sys.exit(rc)

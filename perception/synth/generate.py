"""Generate a synthetic data set: N bin scenes -> grey/depth PNGs + COCO instance annotations.

Layout of a data set directory:
    annotations.json        COCO: images (file_name, depth_file, seed, task), annotations (RLE),
                            categories (CLASSES, ids 1..4), info (the generation arguments)
    grey/000000.png         8-bit grey
    depth/000000.png        16-bit depth in units of 0.1 mm, 0 = missing (NaN)

Workers: a multiprocessing pool (2 by default, each with its own pybullet session) or, with
`ray_address`, Ray tasks on an existing cluster (same function, same seeds, same output).
Every scene's seed is derived from (base seed, index), so a data set is reproducible and two
data sets with different base seeds share no scene.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from perception.synth.parts import CLASSES, TASKS, build_pool
from perception.synth.scene import CameraRange, SceneConfig, SceneImage

DEPTH_UNIT_M = 1e-4

# Camera ranges: training and test never overlap (the test set is "another cell set-up").
TRAIN_CAMERA = CameraRange(height=(0.80, 1.05), tilt_deg=(0.0, 10.0))
TEST_CAMERA = CameraRange(height=(0.70, 0.80), tilt_deg=(10.0, 15.0))
N_OBJECTS = {"insole": (5, 10), "pump": (10, 18)}


def scene_seed(base_seed: int, index: int) -> int:
    return int(np.random.SeedSequence([int(base_seed), int(index)]).generate_state(1)[0])


def encode_depth(depth: np.ndarray) -> np.ndarray:
    d = np.nan_to_num(depth, nan=0.0) / DEPTH_UNIT_M
    return np.clip(np.round(d), 0, 65535).astype(np.uint16)


def decode_depth(raw: np.ndarray) -> np.ndarray:
    d = raw.astype(np.float32) * DEPTH_UNIT_M
    d[raw == 0] = np.nan
    return d


def coco_annotations(scene: SceneImage, image_id: int, first_ann_id: int) -> list[dict]:
    """COCO annotation dicts (RLE masks) for one scene."""
    from pycocotools import mask as mask_util

    anns = []
    for k, label in enumerate(scene.labels):
        m = scene.instance_map == k + 1
        rle = mask_util.encode(np.asfortranarray(m.astype(np.uint8)))
        area = float(mask_util.area(rle))
        bbox = [float(v) for v in mask_util.toBbox(rle)]
        rle["counts"] = rle["counts"].decode("ascii")
        anns.append({"id": first_ann_id + k, "image_id": image_id, "category_id": CLASSES.index(label) + 1,
                     "segmentation": rle, "area": area, "bbox": bbox, "iscrowd": 0,
                     "powdered": bool(scene.powdered[k])})
    return anns


# --- worker side ------------------------------------------------------------------------------
_WORKER: dict = {}


def _job_config(pool: str, task: str, camera: CameraRange) -> SceneConfig:
    return SceneConfig(camera=camera, n_objects=N_OBJECTS[task])


def _render_one(job: tuple) -> dict:
    """Render scene `index` and write its PNGs; returns the image + annotation records."""
    import cv2

    from perception.synth.scene import SceneRenderer

    out_dir, index, seed, pool, task, camera = job[:6]
    style = job[6] if len(job) > 6 else "bin"
    _WORKER.setdefault("pools", {})
    key = (pool, task)
    if key not in _WORKER["pools"]:
        _WORKER["pools"][key] = build_pool(pool, task) + (_cad_variants(task) if pool == "test" and style == "cell" else [])
    if style == "cell":
        from perception.synth.cell_scene import STATIONS, CellSceneRenderer

        if "cell_renderer" not in _WORKER:
            _WORKER["cell_renderer"] = CellSceneRenderer()
        # the cell's Localize regions in turn: origin bin, flipper exit tray (and the brush)
        stations = job[7] if len(job) > 7 else STATIONS[:2]
        scene = _WORKER["cell_renderer"].render(seed, _WORKER["pools"][key], stations[index % len(stations)], camera)
    else:
        if "renderer" not in _WORKER:
            _WORKER["renderer"] = SceneRenderer()
        scene = _WORKER["renderer"].render(seed, _WORKER["pools"][key], _job_config(pool, task, camera))
    name = f"{index:06d}.png"
    cv2.imwrite(str(Path(out_dir) / "grey" / name), scene.grey)
    cv2.imwrite(str(Path(out_dir) / "depth" / name), encode_depth(scene.depth))
    h, w = scene.grey.shape
    image = {"id": index + 1, "file_name": f"grey/{name}", "depth_file": f"depth/{name}", "width": w,
             "height": h, "seed": seed, "task": task, "meta": scene.meta}
    return {"image": image, "annotations": coco_annotations(scene, index + 1, 0)}


def _cad_variants(task: str) -> list:
    """The CAD meshes of a task (the cell-like held-out set adds them to the test pool: the
    simulated cell renders its parts with the CAD mesh)."""
    return [v for v in build_pool("clean", task)]


def _init_worker() -> None:
    # One BLAS/torch thread per worker: the workers are the parallelism.
    os.environ.setdefault("OMP_NUM_THREADS", "1")


def generate(out_dir: str | Path, n_images: int, pool: str, tasks: tuple[str, ...] = ("insole", "pump"),
             seed: int = 0, workers: int = 2, camera=TRAIN_CAMERA,
             ray_address: str | None = None, progress: bool = True, style: str = "bin",
             stations: tuple[str, ...] = ("origin_bin", "flipper_exit")) -> Path:
    """Generate a data set; scenes alternate between `tasks`. Returns the annotations path.
    `style="cell"`: cell-like scenes (perception/synth/cell_scene.py; insole task only, the
    camera a `CellCameraRange`), taking `stations` in turn (origin_bin, flipper_exit, brush)."""
    if style not in ("bin", "cell"):
        raise ValueError(f"unknown style {style!r}; expected bin or cell")
    if style == "cell" and tuple(tasks) != ("insole",):
        raise ValueError("style cell: the decaking cell handles insoles only (use --tasks insole)")
    from tqdm import tqdm

    for t in tasks:
        if t not in TASKS:
            raise ValueError(f"unknown task {t!r}; expected one of {sorted(TASKS)}")
    out = Path(out_dir)
    (out / "grey").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(parents=True, exist_ok=True)
    for t in tasks:  # build powdered meshes once in the parent, not in every worker
        build_pool(pool, t)
    jobs = [(str(out), i, scene_seed(seed, i), pool, tasks[i % len(tasks)], camera, style, tuple(stations))
            for i in range(n_images)]
    results: list[dict] = []
    bar = tqdm(total=n_images, desc=f"synth {pool}", disable=not progress)
    if ray_address:
        import ray

        ray.init(address=ray_address, ignore_reinit_error=True)
        remote = ray.remote(_render_one)
        pending = [remote.remote(j) for j in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=min(len(pending), 8))
            for r in ray.get(done):
                results.append(r); bar.update(1)
    elif workers <= 1:
        for j in jobs:
            results.append(_render_one(j)); bar.update(1)
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers, initializer=_init_worker) as mpool:
            for r in mpool.imap_unordered(_render_one, jobs, chunksize=4):
                results.append(r); bar.update(1)
    bar.close()
    results.sort(key=lambda r: r["image"]["id"])
    images, anns = [], []
    for r in results:
        images.append(r["image"])
        for a in r["annotations"]:
            a["id"] = len(anns) + 1
            anns.append(a)
    coco = {"info": {"pool": pool, "tasks": list(tasks), "seed": seed, "n_images": n_images, "style": style,
                     "stations": list(stations) if style == "cell" else None,
                     "camera": asdict(camera), "depth_unit_m": DEPTH_UNIT_M},
            "images": images, "annotations": anns,
            "categories": [{"id": i + 1, "name": c} for i, c in enumerate(CLASSES)]}
    path = out / "annotations.json"
    path.write_text(json.dumps(coco))
    return path


def add_subcommand(subparsers) -> None:
    """`cell synth OUT --n 2000 --pool enhanced --seed 0 [--test] [--workers 2] [--ray ADDR]`."""
    p = subparsers.add_parser("synth", help="generate a synthetic bin-scene data set (COCO)")
    p.add_argument("out", help="output directory")
    p.add_argument("--n", type=int, default=1000, help="number of images")
    p.add_argument("--pool", default="enhanced", choices=["clean", "naive", "enhanced", "test"])
    p.add_argument("--tasks", default="insole,pump", help="comma list of: insole, pump")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--test", action="store_true", help="use the held-out test camera range")
    p.add_argument("--style", default="bin", choices=["bin", "cell"],
                   help="bin: domain-randomised bin scenes; cell: the decaking cell's stations and camera")
    p.add_argument("--stations", default="origin_bin,flipper_exit",
                   help="style cell: comma list of origin_bin, flipper_exit, brush (taken in turn)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--ray", default=None, metavar="ADDRESS", help="run on a Ray cluster")
    p.set_defaults(func=_run)


def _run(args) -> int:
    if args.n <= 0:
        print("error: --n must be positive")
        return 2
    try:
        if args.style == "cell":
            from perception.synth.cell_scene import TEST_CELL_CAMERA, TRAIN_CELL_CAMERA

            camera = TEST_CELL_CAMERA if args.test else TRAIN_CELL_CAMERA
        else:
            camera = TEST_CAMERA if args.test else TRAIN_CAMERA
        path = generate(args.out, args.n, args.pool, tuple(args.tasks.split(",")), args.seed,
                        args.workers, camera, args.ray, style=args.style,
                        stations=tuple(x for x in args.stations.split(",") if x))
    except ValueError as e:
        print(f"error: {e}")
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    import argparse
    import sys

    _p = argparse.ArgumentParser(prog="python -m perception.synth.generate")
    _s = _p.add_subparsers(dest="command", required=True)
    add_subcommand(_s)
    _a = _p.parse_args(["synth", *sys.argv[1:]])
    sys.exit(_a.func(_a))

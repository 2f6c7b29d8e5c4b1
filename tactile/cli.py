"""`cell patterns ...` (library generation, export, augmentation) and `cell identify` (one imprint).

    cell patterns generate --out patterns/ [--size 1095 --seed 0 --alpha 0.1 --no-export]
    cell patterns augment --library patterns/library.json --part cube.stl --pattern 7 \
        --face -x --out cube_p7.stl --labels patterns/labels.json --name cube
    cell identify --library patterns/library.json --image frame.png --reference ref.png \
        [--height-map frame_height.npy]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _err(msg: str) -> int:
    print(f"cell patterns: {msg}", file=sys.stderr)
    return 2


def _generate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from tactile.patterns import PatternParams, generate

    try:
        params = PatternParams(n_min=args.n_min, n_max=args.n_max, grid=args.grid,
                               alpha=args.alpha, size=args.size, size_mm=args.size_mm)
        params.validate()
    except ValueError as e:
        return _err(str(e))
    out = Path(args.out)
    bar = tqdm(total=params.size, desc="patterns", unit="pat")
    last = [0]

    def progress(k: int) -> None:
        bar.update(k - last[0])
        last[0] = k

    try:
        lib = generate(params, args.seed, progress)
    except RuntimeError as e:
        bar.close()
        return _err(str(e))
    bar.close()
    lib.save(out / "library.json")
    print(f"{len(lib)} patterns in {lib.generation_time_s:.2f} s "
          f"({lib.candidates_tried} candidates, min dispersion {lib.min_dispersion():.3f} > "
          f"alpha {params.alpha}) -> {out / 'library.json'}")
    if args.no_export:
        return 0
    import cv2
    import open3d as o3d

    t0 = time.perf_counter()
    for sub in ("masks", "stl", "clouds"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for i in tqdm(range(len(lib)), desc="export", unit="pat"):
        cv2.imwrite(str(out / "masks" / f"pattern_{i:04d}.png"), lib.mask(i))
        lib.solid(i).export(out / "stl" / f"pattern_{i:04d}.stl")  # mm
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(lib.point_cloud(i, args.voxel_mm)))
        o3d.io.write_point_cloud(str(out / "clouds" / f"pattern_{i:04d}.ply"), pc)
    print(f"exported masks/, stl/ (mm), clouds/ (mm) in {time.perf_counter() - t0:.1f} s")
    return 0


def _augment(args: argparse.Namespace) -> int:
    import trimesh

    from tactile.augment import augment, read_labels, write_labels
    from tactile.patterns import PatternLibrary

    try:
        lib = PatternLibrary.load(args.library)
    except ValueError as e:
        return _err(str(e))
    if not 0 <= args.pattern < len(lib):
        return _err(f"--pattern {args.pattern} outside the library (0..{len(lib) - 1})")
    try:
        part = trimesh.load(args.part, force="mesh")
    except Exception as e:  # trimesh raises many kinds on a bad file
        return _err(f"{args.part}: cannot read mesh: {e}")
    scale = 1e-3 if args.part_units == "mm" else 1.0
    part.apply_scale(scale)
    try:
        out, pl = augment(part, lib.triangles_mm(args.pattern), args.face, lib.params.size_mm,
                          lib.params.depth_mm)
    except ValueError as e:
        return _err(f"{args.part}: {e}")
    out.apply_scale(1.0 / scale)
    out.export(args.out)
    labels_path = Path(args.labels)
    entries = {}
    if labels_path.exists():
        try:
            entries = read_labels(labels_path)
        except ValueError as e:
            return _err(str(e))
    entries[args.pattern] = {"pattern_id": args.pattern, "part": args.name or Path(args.part).stem,
                             "stl": str(args.out), "placement": pl.to_dict()}
    write_labels(labels_path, [entries[k] for k in sorted(entries)])
    print(f"pattern {args.pattern} cut into {args.part} face {args.face} -> {args.out}; "
          f"label in {labels_path}")
    return 0


def add_subcommand(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("patterns", help="tactile pattern library: generate, augment")
    sub = p.add_subparsers(dest="patterns_cmd", required=True)
    g = sub.add_parser("generate", help="generate a pattern library (thesis defaults)")
    g.add_argument("--out", required=True, help="output folder")
    g.add_argument("--size", type=int, default=1095, help="number of patterns")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--alpha", type=float, default=0.1, help="minimum dispersion (eq 6.3)")
    g.add_argument("--n-min", type=int, default=10)
    g.add_argument("--n-max", type=int, default=20)
    g.add_argument("--grid", type=int, default=4, help="grid cells per side")
    g.add_argument("--size-mm", type=float, default=5.0, help="pattern size")
    g.add_argument("--voxel-mm", type=float, default=0.1, help="voxel of the exported clouds")
    g.add_argument("--no-export", action="store_true", help="write library.json only")
    g.set_defaults(func=_generate)
    a = sub.add_parser("augment", help="cut a pattern into a part STL, update the label file")
    a.add_argument("--library", required=True)
    a.add_argument("--part", required=True, help="watertight part mesh (STL/OBJ/PLY)")
    a.add_argument("--part-units", choices=("mm", "m"), default="mm")
    a.add_argument("--pattern", type=int, required=True)
    a.add_argument("--face", default="-x", choices=("+x", "-x", "+y", "-y"))
    a.add_argument("--out", required=True)
    a.add_argument("--labels", required=True)
    a.add_argument("--name", help="part name in the label file (default: file stem)")
    a.set_defaults(func=_augment)


def _identify(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from tactile.gelsight_sim import MM_PER_PIXEL
    from tactile.identify import Identifier, imprint_mask
    from tactile.patterns import PatternLibrary
    from tactile.refine import refine

    try:
        lib = PatternLibrary.load(args.library)
    except ValueError as e:
        return _err(str(e))
    imgs = []
    for path in (args.image, args.reference):
        im = cv2.imread(path, cv2.IMREAD_COLOR)
        if im is None:
            return _err(f"{path}: cannot read image")
        imgs.append(im[:, :, ::-1])
    if imgs[0].shape != imgs[1].shape:
        return _err(f"{args.image} and {args.reference} differ in size")
    t0 = time.perf_counter()
    ident = Identifier(lib, args.mm_per_pixel)
    t_build = time.perf_counter() - t0
    t0 = time.perf_counter()
    mask = imprint_mask(imgs[0], imgs[1])
    if not mask.any():
        return _err(f"{args.image}: no imprint found (no contact, or the pattern is not in view)")
    m = ident.identify(mask)
    out = {"pattern_id": m.pattern_id, "iou_loss": round(m.loss, 4), "margin": round(m.margin, 4),
           "angle_deg": round(float(np.degrees(m.angle_rad)), 3)}
    if args.height_map:
        try:
            hm = np.load(args.height_map)
        except (OSError, ValueError) as e:
            return _err(f"{args.height_map}: {e}")
        reg = refine(mask, hm, m, lib, args.mm_per_pixel)
        out["pattern_centre_mm"] = [round(float(v), 4) for v in reg.pattern_centre_mm()]
        out["angle_deg"] = round(float(np.degrees(reg.angle_rad)), 3)
        out["icp_rmse_mm"] = round(reg.rmse_mm, 4)
    out["time_s"] = round(time.perf_counter() - t0, 4)
    out["library_prepare_s"] = round(t_build, 3)
    print(json.dumps(out))
    return 0


def add_identify_subcommand(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("identify", help="identify a tactile imprint against a library")
    p.add_argument("--library", required=True)
    p.add_argument("--image", required=True, help="tactile RGB image (PNG)")
    p.add_argument("--reference", required=True, help="no-contact frame of the same sensor")
    p.add_argument("--height-map", help="height map (mm, .npy) for pose refinement")
    p.add_argument("--mm-per-pixel", type=float, default=MM_DEFAULT)
    p.set_defaults(func=_identify)


MM_DEFAULT = 0.0634  # GelSight Mini at 320 x 240 (tactile.gelsight_sim.MM_PER_PIXEL)

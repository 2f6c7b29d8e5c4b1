"""Train the slim Mask R-CNN on synthetic scenes, resumable across runs.

    python -m perception.cli train --data data/perception/train_enhanced --out runs/perception/default \
        --max-iters 700 --budget-min 45 --export models/maskrcnn_default.pt

Each run trains until the schedule (`--max-iters`) is complete or this run's wall budget
(`--budget-min`) is spent, exporting `--export` (fp16; its meta records whether the schedule
was complete) and saving `last.pt` (model + optimiser + schedule state + cumulative
training seconds) so that the next run with the same `--out` carries on where it stopped. Snapshots
`snap_XXXXX.pt` are kept every `--snapshot-min` minutes of training for the learning curve.
Uses CUDA when present; on the CPU it uses `--threads` threads (2 by default: the machine is shared).
Schedule: AdamW, linear warm-up then cosine decay to 5 % over `--max-iters`. A resumed run may
start a new schedule phase (`--restart`, a warm restart: short warm-up then a fresh cosine from
`--lr`) and may give the phase's length in training minutes (`--schedule-min`) instead of
iterations, so that the cosine ends when the budget does whatever the machine's speed.
Augmentation: flips, grey gain/gamma/offset and (`--zoom`) a random crop that enlarges the parts
by up to the given factor (the network input size stays the same, so it costs nothing).
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from perception.dataset import CocoScenes
from perception.models.maskrcnn import (TRAIN_PX_PER_M, ModelConfig, build_model, config_from_dict, n_parameters,
                                        save_export, to_input)


def _targets(masks: np.ndarray, labels: np.ndarray) -> dict:
    boxes, keep = [], []
    for k, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        if len(xs) == 0:
            continue
        x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
        if x1 - x0 < 2 or y1 - y0 < 2:
            continue
        boxes.append([x0, y0, x1, y1]); keep.append(k)
    return {"boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4),
            "labels": torch.from_numpy(labels[keep]) if keep else torch.zeros(0, dtype=torch.int64),
            "masks": torch.from_numpy(masks[keep].astype(np.uint8)) if keep
            else torch.zeros((0, *masks.shape[1:]), dtype=torch.uint8)}


def _zoom(grey, depth, masks, factor: float, rng: np.random.Generator):
    """Crop a random window 1/factor of the image and resize it back: parts grow by `factor`."""
    import cv2

    h, w = grey.shape
    ch, cw = max(8, round(h / factor)), max(8, round(w / factor))
    y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
    sl = (slice(y0, y0 + ch), slice(x0, x0 + cw))
    g = cv2.resize(grey[sl], (w, h), interpolation=cv2.INTER_LINEAR)
    d = cv2.resize(np.nan_to_num(depth[sl], nan=0.0), (w, h), interpolation=cv2.INTER_NEAREST)
    d[d <= 0] = np.nan
    m = np.stack([cv2.resize(mk[sl].astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
                  for mk in masks]).astype(bool) if len(masks) else np.zeros((0, h, w), bool)
    return g, d, m


def _augment(grey, depth, masks, rng: np.random.Generator, zoom: float = 1.0):
    if zoom > 1.0 and rng.random() < 0.5:
        grey, depth, masks = _zoom(grey, depth, masks, float(rng.uniform(1.0, zoom)), rng)
    if rng.random() < 0.5:
        grey, depth, masks = grey[:, ::-1], depth[:, ::-1], masks[:, :, ::-1]
    if rng.random() < 0.5:
        grey, depth, masks = grey[::-1], depth[::-1], masks[:, ::-1]
    # Photometric: gain / offset / gamma on grey (lighting and exposure differ between cells).
    g = grey.astype(np.float32) / 255.0
    g = np.clip(g ** rng.uniform(0.7, 1.4) * rng.uniform(0.8, 1.2) + rng.uniform(-0.08, 0.08), 0, 1)
    return (g * 255).astype(np.uint8), np.ascontiguousarray(depth), np.ascontiguousarray(masks)


def lr_at(it: int, max_iters: int, base: float, warmup: int) -> float:
    if it < warmup:
        return base * (0.1 + 0.9 * it / warmup)
    t = (it - warmup) / max(1, max_iters - warmup)
    return base * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, t))))


def phase_lr(it: int, train_s: float, phase: dict) -> float:
    """Learning rate inside a schedule phase (see `train`): warm-up over `warmup` iterations from
    the phase start, then cosine to 5 % over the phase's iterations or training seconds."""
    k = it - phase["start_iter"]
    if k < phase["warmup"]:
        return phase["lr"] * (0.1 + 0.9 * k / phase["warmup"])
    if phase.get("len_s"):
        t = (train_s - phase["start_s"]) / phase["len_s"]
    else:
        t = (k - phase["warmup"]) / max(1, phase["len_iters"] - phase["warmup"])
    return phase["lr"] * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, max(0.0, t)))))


def train(data: list[str], out: str, input_mode: str = "grey+depth", max_iters: int = 700,
          budget_min: float = 45.0, batch: int = 4, lr: float = 2e-3, seed: int = 0, threads: int = 2,
          snapshot_min: float = 5.0, export: str | None = None, log_every: int = 10,
          restart: bool = False, schedule_min: float | None = None, zoom: float = 1.0,
          warmup: int | None = None) -> dict:
    """Train (or resume) and return a summary dict; exports fp16 weights when the schedule ends.

    Schedule phases: a fresh run has one phase (warm-up then cosine over `max_iters`). `restart`
    on a resumed run starts a new phase at the current iteration (warm restart from `lr`);
    `schedule_min` gives the phase's length in training minutes instead (it then ends at
    `max_iters` or when the minutes are spent, whichever comes first). Without `restart` a resumed
    run keeps its phase (a phase recorded in the checkpoint, or the original iteration schedule)."""
    torch.set_num_threads(threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    outd = Path(out); outd.mkdir(parents=True, exist_ok=True)
    sets = [CocoScenes(d) for d in data]
    index = [(s, i) for s in sets for i in range(len(s))]
    n_images = len(index)
    last = outd / "last.pt"
    if last.exists():
        st = torch.load(last, map_location="cpu", weights_only=False)
        cfg = config_from_dict(st["config"])
        model = build_model(cfg); model.load_state_dict(st["model"])
        it, train_s = st["iter"], st["train_s"]
        # this run's --snapshot-min applies from now on (a stored later time came from another run's)
        next_snap = min(st["next_snap_s"], train_s + snapshot_min * 60)
        rng = np.random.default_rng([seed, it])
        print(f"resuming {last} at iteration {it}, {train_s / 60:.1f} min trained")
    else:
        cfg = ModelConfig(input=input_mode)
        torch.manual_seed(seed)
        model = build_model(cfg)
        it, train_s, next_snap, st = 0, 0.0, snapshot_min * 60, None
        rng = np.random.default_rng(seed)
    phase = st.get("phase") if st is not None else None
    if phase is None or restart or st is None:
        w = warmup if warmup is not None else (min(100, max_iters // 10) if it == 0 else 30)
        phase = {"start_iter": it, "start_s": train_s, "lr": lr, "warmup": w,
                 "len_iters": max_iters - it, "len_s": schedule_min * 60 if schedule_min else None}
        if st is not None and not restart:  # an old checkpoint without phases: its original schedule
            phase = {"start_iter": 0, "start_s": 0.0, "lr": lr, "warmup": min(100, max_iters // 10),
                     "len_iters": max_iters, "len_s": None}
        if restart:
            print(f"warm restart at iteration {it}: lr {lr}, warm-up {w}, phase "
                  + (f"{schedule_min} min" if schedule_min else f"{max_iters - it} iterations"))
    phases = (st.get("phases", []) if st is not None else [])
    if not phases or phases[-1] != phase:
        phases = phases + [phase]
    if zoom > 1.0:  # parts were seen up to `zoom` times larger: rescale camera images to the centre
        cfg.px_per_m = max(cfg.px_per_m, TRAIN_PX_PER_M * math.sqrt(zoom))
    model.to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    if st is not None:
        opt.load_state_dict(st["opt"])
    print(f"model {n_parameters(model) / 1e6:.2f} M parameters, input {cfg.input}, {n_images} images, "
          f"device {device}, schedule {max_iters} iterations x {batch}")
    log = open(outd / "log.jsonl", "a")
    run_start = time.time()
    losses: list[float] = []

    def checkpoint(path: Path) -> None:
        torch.save({"config": asdict(cfg), "model": model.state_dict(), "opt": opt.state_dict(),
                    "iter": it, "train_s": train_s, "next_snap_s": next_snap, "data": data,
                    "n_images": n_images, "phase": phase, "phases": phases}, path)

    def phase_over() -> bool:
        return bool(phase.get("len_s")) and train_s - phase["start_s"] >= phase["len_s"]

    while it < max_iters and not phase_over() and time.time() - run_start < budget_min * 60:
        t0 = time.time()
        for g in opt.param_groups:
            g["lr"] = phase_lr(it, train_s, phase)
        xs, ts = [], []
        for j in rng.integers(n_images, size=batch):
            s, i = index[int(j)]
            grey, depth, masks, labels, _ = s.load(i)
            grey, depth, masks = _augment(grey, depth, masks, rng, zoom)
            xs.append(to_input(grey, depth, cfg).to(device))
            ts.append({k: v.to(device) for k, v in _targets(masks, labels).items()})
        loss_dict = model(xs, ts)
        loss = sum(loss_dict.values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
        opt.step()
        it += 1
        train_s += time.time() - t0
        losses.append(float(loss.detach()))
        if it % log_every == 0 or it == max_iters:
            rec = {"iter": it, "train_s": round(train_s, 1), "lr": round(opt.param_groups[0]["lr"], 6),
                   "loss": float(np.mean(losses[-log_every:])),
                   **{k: round(float(v), 4) for k, v in loss_dict.items()}}
            log.write(json.dumps(rec) + "\n"); log.flush()
            print(rec, flush=True)
        if train_s >= next_snap:
            checkpoint(outd / f"snap_{it:05d}.pt")
            next_snap += snapshot_min * 60
        if it % 50 == 0:
            checkpoint(last)
    checkpoint(last)
    done = it >= max_iters or phase_over()
    summary = {"iter": it, "max_iters": max_iters, "train_s": train_s, "train_images": n_images,
               "batch": batch, "input": cfg.input, "done": done, "device": device,
               "phases": phases, "zoom": zoom}
    if export:  # also after a partial run, so a budget-limited model is usable (meta says so)
        size = save_export(model, cfg, export, meta=summary | {"data": data, "seed": seed, "lr": lr})
        summary["export"] = export
        summary["model_size_mb"] = size / 1e6
        print(f"exported {export} ({size / 1e6:.2f} MB fp16)")
    (outd / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("train", help="train (or resume) the Mask R-CNN on synthetic data")
    p.add_argument("--data", nargs="+", required=True, help="data set directories (synth output)")
    p.add_argument("--out", required=True, help="run directory (checkpoints, log)")
    p.add_argument("--input", default="grey+depth", choices=["grey", "grey+depth"])
    p.add_argument("--max-iters", type=int, default=700, help="schedule length (iterations)")
    p.add_argument("--budget-min", type=float, default=45.0, help="wall budget of this run (min)")
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--snapshot-min", type=float, default=5.0)
    p.add_argument("--export", default=None, help="fp16 model file written when the schedule ends")
    p.add_argument("--restart", action="store_true",
                   help="resumed run: start a new schedule phase here (warm restart from --lr)")
    p.add_argument("--schedule-min", type=float, default=None,
                   help="length of the (new) schedule phase in training minutes instead of iterations")
    p.add_argument("--warmup", type=int, default=None, help="warm-up iterations of a new phase")
    p.add_argument("--zoom", type=float, default=1.0,
                   help="random crop-zoom augmentation up to this factor (half the images)")
    p.set_defaults(func=_run)


def _run(args) -> int:
    try:
        s = train(args.data, args.out, args.input, args.max_iters, args.budget_min, args.batch, args.lr,
                  args.seed, args.threads, args.snapshot_min, args.export, restart=args.restart,
                  schedule_min=args.schedule_min, zoom=args.zoom, warmup=args.warmup)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}")
        return 2
    print(json.dumps(s))
    return 0

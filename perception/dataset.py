"""Read a synthetic data set written by perception/synth/generate.py (COCO + grey/depth PNGs)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from perception.synth.generate import decode_depth


class CocoScenes:
    """Indexable list of (grey HxW uint8, depth HxW float32 m, masks NxHxW bool, labels N int)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        ann = self.root / "annotations.json"
        if not ann.is_file():
            raise FileNotFoundError(f"{ann}: no annotations.json (generate the set with `synth`)")
        try:
            self.coco = json.loads(ann.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{ann}: line {e.lineno}: not valid JSON ({e.msg})") from None
        for key in ("images", "annotations", "categories"):
            if key not in self.coco:
                raise ValueError(f"{ann}: missing COCO key {key!r}")
        self.images = self.coco["images"]
        self.by_image: dict[int, list[dict]] = {im["id"]: [] for im in self.images}
        for a in self.coco["annotations"]:
            self.by_image[a["image_id"]].append(a)
        self.categories = {c["id"]: c["name"] for c in self.coco["categories"]}

    def __len__(self) -> int:
        return len(self.images)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        import cv2
        from pycocotools import mask as mask_util

        im = self.images[i]
        grey = cv2.imread(str(self.root / im["file_name"]), cv2.IMREAD_GRAYSCALE)
        raw = cv2.imread(str(self.root / im["depth_file"]), cv2.IMREAD_UNCHANGED)
        if grey is None or raw is None:
            raise FileNotFoundError(f"{self.root}: image {im['file_name']} or {im['depth_file']} unreadable")
        anns = self.by_image[im["id"]]
        if anns:
            masks = np.stack([mask_util.decode(a["segmentation"]).astype(bool) for a in anns])
        else:
            masks = np.zeros((0, *grey.shape), bool)
        labels = np.array([a["category_id"] for a in anns], dtype=np.int64)
        return grey, decode_depth(raw), masks, labels, im

"""Synthetic scenes: a 2-part bin scene renders consistent grey/depth/masks; COCO export is valid."""
import json

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")
pytest.importorskip("pybullet")

from drivers.types import CameraIntrinsics  # noqa: E402
from perception.synth import generate as gen  # noqa: E402
from perception.synth.scene import CameraRange, PartVariant, SceneConfig, render_scene  # noqa: E402


@pytest.fixture(scope="module")
def pool(tmp_path_factory):
    d = tmp_path_factory.mktemp("parts")
    box = d / "box.stl"; trimesh.creation.box((0.08, 0.05, 0.03)).export(box)
    cyl = d / "cyl.stl"; trimesh.creation.cylinder(0.03, 0.02, sections=24).export(cyl)
    return [PartVariant("pump_top_cover", str(box), (str(box),), 0.05),
            PartVariant("pump_vane", str(cyl), (str(cyl),), 0.02, powdered=True)]


CFG = SceneConfig(intrinsics=CameraIntrinsics(160, 128, 250.0, 250.0, 80.0, 64.0), n_objects=(2, 2),
                  camera=CameraRange(height=(0.8, 0.8), tilt_deg=(0.0, 0.0)), settle_steps=120)


def test_two_part_scene(pool):
    s = render_scene(7, pool, CFG)
    assert s.grey.shape == (128, 160) and s.grey.dtype == np.uint8
    assert s.depth.shape == (128, 160) and s.depth.dtype == np.float32
    assert 1 <= len(s.labels) <= 2 and set(s.labels) <= {"pump_top_cover", "pump_vane"}
    ids = set(np.unique(s.instance_map)) - {0}
    assert ids == set(range(1, len(s.labels) + 1))
    # Parts lie in the bin, ~0.8 m below the camera and nearer than the bin floor around them.
    for k in ids:
        d_part = np.nanmedian(s.depth[s.instance_map == k])
        assert 0.70 < d_part < 0.80
    ring = (s.instance_map == 0) & np.isfinite(s.depth)
    assert np.nanmedian(s.depth[ring]) > d_part - 0.05
    assert np.isnan(s.depth).mean() < 0.2  # noise drops some pixels, not most
    # Seeded: same seed, same scene.
    s2 = render_scene(7, pool, CFG)
    np.testing.assert_array_equal(s.instance_map, s2.instance_map)


def test_coco_export_valid(pool, tmp_path):
    from pycocotools import mask as mask_util
    from pycocotools.coco import COCO

    s = render_scene(3, pool, CFG)
    anns = gen.coco_annotations(s, image_id=1, first_ann_id=1)
    coco = {"images": [{"id": 1, "file_name": "grey/000000.png", "width": 160, "height": 128}],
            "annotations": anns, "categories": [{"id": i + 1, "name": c} for i, c in enumerate(gen.CLASSES)]}
    p = tmp_path / "a.json"; p.write_text(json.dumps(coco))
    c = COCO(str(p))
    for k, a in enumerate(c.loadAnns(c.getAnnIds(imgIds=[1]))):
        m = c.annToMask(a).astype(bool)
        np.testing.assert_array_equal(m, s.instance_map == k + 1)
        assert a["area"] == m.sum()
        x, y, w, h = a["bbox"]
        ys, xs = np.nonzero(m)
        assert (x, y, w, h) == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
        assert gen.CLASSES[a["category_id"] - 1] == s.labels[k]


def test_depth_png_roundtrip():
    d = np.array([[0.8, np.nan], [1.2345, 0.0001]], np.float32)
    back = gen.decode_depth(gen.encode_depth(d))
    assert np.isnan(back[0, 1])
    np.testing.assert_allclose(back[[0, 1, 1], [0, 0, 1]], [0.8, 1.2345, 0.0001], atol=6e-5)


def test_scene_seeds_distinct():
    seeds = {gen.scene_seed(1, i) for i in range(100)} | {gen.scene_seed(2, i) for i in range(100)}
    assert len(seeds) == 200


def test_bad_inputs():
    with pytest.raises(ValueError, match="empty part pool"):
        render_scene(0, [], CFG)
    with pytest.raises(ValueError, match="unknown task"):
        gen.generate("/tmp/never", 1, "clean", tasks=("teapot",), progress=False)

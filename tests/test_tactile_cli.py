"""`cell patterns generate|augment` and `cell identify`: outputs, and clear errors on bad input."""
import json

import cv2
import numpy as np
import trimesh

from cell.cli import main
from tactile import gelsight_sim as gs
from tactile.augment import read_labels
from tactile.patterns import PatternLibrary


def test_generate_augment_identify(tmp_path, capsys):
    out = tmp_path / "lib"
    assert main(["patterns", "generate", "--out", str(out), "--size", "12", "--seed", "4"]) == 0
    lib = PatternLibrary.load(out / "library.json")
    assert len(lib) == 12
    assert len(list((out / "stl").glob("*.stl"))) == 12
    assert len(list((out / "clouds").glob("*.ply"))) == 12
    assert cv2.imread(str(out / "masks" / "pattern_0003.png")).shape[:2] == (128, 128)
    cube = trimesh.creation.box((30.2, 30.2, 30.2))
    cube.apply_translation((0, 0, 15.1))
    cube.export(tmp_path / "cube.stl")
    labels = tmp_path / "labels.json"
    assert main(["patterns", "augment", "--library", str(out / "library.json"), "--part",
                 str(tmp_path / "cube.stl"), "--pattern", "3", "--out",
                 str(tmp_path / "cube_p3.stl"), "--labels", str(labels), "--name", "cube"]) == 0
    assert read_labels(labels)[3]["part"] == "cube"
    aug = trimesh.load(tmp_path / "cube_p3.stl")
    # mm in, mm out: the cut removes the pattern's volume (an STL keeps no topology, so the
    # check is on the volume, not on watertightness after re-loading)
    assert cube.volume - aug.volume == __import__("pytest").approx(lib.solid(3).volume, rel=1e-3)
    # an imprint of pattern 3, identified from files as a real capture would be
    d = gs.pattern_face_depth(lib.triangles_mm(3), (0.5, 0.0), 0.0, -3.5)
    img, h = gs.simulate_capture(d, np.random.default_rng(0))
    cv2.imwrite(str(tmp_path / "f.png"), img[:, :, ::-1])
    cv2.imwrite(str(tmp_path / "r.png"), gs.reference_image()[:, :, ::-1])
    np.save(tmp_path / "h.npy", h)
    capsys.readouterr()
    assert main(["identify", "--library", str(out / "library.json"), "--image",
                 str(tmp_path / "f.png"), "--reference", str(tmp_path / "r.png"),
                 "--height-map", str(tmp_path / "h.npy")]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["pattern_id"] == 3
    assert abs(res["pattern_centre_mm"][0] - 0.5) < 0.1


def test_bad_input_is_a_message_not_a_traceback(tmp_path, capsys):
    assert main(["patterns", "generate", "--out", str(tmp_path), "--n-max", "99"]) == 2
    assert "n_max" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{not json")
    assert main(["patterns", "augment", "--library", str(tmp_path / "bad.json"), "--part", "x.stl",
                 "--pattern", "0", "--out", "o.stl", "--labels", "l.json"]) == 2
    assert "bad.json" in capsys.readouterr().err
    assert main(["identify", "--library", str(tmp_path / "bad.json"), "--image", "a.png",
                 "--reference", "b.png"]) == 2

"""The sort-and-pack job on the full simulated cell, on its own: `trees/sort_pack.yaml` on
`cells/sortpack_sim.yaml` through the executive, no hook. The scene spawns the patterned cube,
cylinder and stairs at their pick stations and writes the label file; the tree picks each station
in turn, identifies the part by touch, refines, inserts it into that part's box and releases.
Where each part ends is the scene's ground truth."""
import importlib.util
import os
import sys
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location(
    "bench_sortpack_cell", Path(__file__).resolve().parents[1] / "bench" / "sortpack.py")
bench = importlib.util.module_from_spec(spec)
sys.modules["bench_sortpack_cell"] = bench
spec.loader.exec_module(bench)


@pytest.mark.slow
def test_full_cell_packs_the_parts_on_its_own(tmp_path, monkeypatch):
    # the scene writes the label file where the tree's default reads it (relative to the cwd)
    monkeypatch.chdir(tmp_path)
    out = bench.cell_e2e(tmp_path, use_refinement=True, seed=0, max_sim_s=200.0)
    assert out["exit_code"] == 0 and out["exit_reason"] == "all parts tried", out
    assert (tmp_path / "runs" / "sortpack" / "labels.json").exists()
    parts = out["parts"]
    assert set(parts) == {"cube_0", "cylinder_0", "stairs_0"}
    # seed 0: each part identified by touch, refined, inserted at the first descent and released
    # in its own box: the cube (31.6 mm hole), the cylinder (31.5 mm round hole) and the stairs
    # (48.5 x 22.3 mm hole, grasped across its width over its tall step)
    assert out["identified"] == ["cube", "cylinder", "stairs"], out
    for pid, v in parts.items():
        assert v["packed"] and v["place"] == f"box_{pid.rsplit('_', 1)[0]}", out
    assert out["inserted_first_attempt"] == 3 and out["jams"] == 0, out

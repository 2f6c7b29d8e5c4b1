"""The sort-and-pack job on the full simulated cell: trees/sort_pack.yaml on cells/sortpack_sim.yaml
through the executive, with the bench's hook that gives the scene's cube a pattern (the scene
spawns unpatterned parts): grasp, tactile identification, refinement, box, insertion, release. It
failed at identification until sim.tactile took the gel's sink from the depth buffer as well as
from pybullet's contact-force reading on its finger (which reads 5-7 N for the held cube under a
60 N grip; docs/sortpack.md, "Running the job on the full cell")."""
import importlib.util
import sys
from pathlib import Path

import pytest

spec = importlib.util.spec_from_file_location(
    "bench_sortpack_cell", Path(__file__).resolve().parents[1] / "bench" / "sortpack.py")
bench = importlib.util.module_from_spec(spec)
sys.modules["bench_sortpack_cell"] = bench
spec.loader.exec_module(bench)


@pytest.mark.slow
def test_full_cell_packs_the_patterned_cube(tmp_path):
    out = bench.cell_e2e(tmp_path, use_refinement=True, seed=0, max_sim_s=60.0)
    assert out["exit_code"] == 0, out
    assert out["inserted"] and out["cube_place"] == "box_cube"

"""cells/sim_fault_small.yaml is cells/sim.yaml made small for campaigns; it must not drift."""
import importlib.util
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]


def test_small_fault_cell_matches_the_decaking_cell(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("bench_faults", ROOT / "bench" / "faults.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    expected = yaml.safe_load(Path(mod.small_cell(tmp_path)).read_text())
    committed = yaml.safe_load((ROOT / "cells" / "sim_fault_small.yaml").read_text())
    expected.pop("name"), committed.pop("name")
    assert committed == expected, "regenerate cells/sim_fault_small.yaml from bench/faults.py small_cell()"

"""Mutated YAML into every loader (trees, cell configs, fault files): a located problem or a
valid result, never a traceback."""
from __future__ import annotations

import re
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cell.cellconfig import check_cell_config
from cell.faults.spec import check_scenario
from cell.treeload import load_tree

ROOT = Path(__file__).resolve().parent.parent
SOURCES = {
    "tree": (ROOT / "trees" / "decaking.yaml").read_text(),
    "cell": (ROOT / "cells" / "sim.yaml").read_text(),
    "fault": (ROOT / "faults" / "campaign_a.yaml").read_text(),
    "fault2": (ROOT / "faults" / "ft_dropout_1pct.yaml").read_text(),
}
BRUSH = (ROOT / "trees" / "brush_side.yaml").read_text()
ALPHABET = ":-[]{}\n #&*!|>'\"%@`,?0123456789abcz.\t"

mutation = st.one_of(
    st.tuples(st.just("delete"), st.floats(0, 1), st.integers(1, 40)),
    st.tuples(st.just("insert"), st.floats(0, 1), st.text(ALPHABET, min_size=1, max_size=12)),
    st.tuples(st.just("dup_line"), st.floats(0, 1), st.integers(0, 0)),
    st.tuples(st.just("swap_lines"), st.floats(0, 1), st.floats(0, 1)),
    st.tuples(st.just("number"), st.floats(0, 1), st.sampled_from(["-1", "1e309", "0", "nan", "'x'",
                                                                    "[1, 2]", "{}", "null", "99999999"])),
)


def mutate(text: str, ops: list) -> str:
    for op, a, b in ops:
        if not text:
            break
        i = int(a * (len(text) - 1))
        if op == "delete":
            text = text[:i] + text[i + b:]
        elif op == "insert":
            text = text[:i] + b + text[i:]
        else:
            lines = text.split("\n")
            j = int(a * (len(lines) - 1))
            if op == "dup_line":
                lines.insert(j, lines[j])
            elif op == "swap_lines":
                k = int(b * (len(lines) - 1))
                lines[j], lines[k] = lines[k], lines[j]
            elif op == "number":
                nums = list(re.finditer(r"(?<![\w.])\d+(\.\d+)?", text))
                if nums:
                    m = nums[int(a * (len(nums) - 1))]
                    text = text[:m.start()] + b + text[m.end():]
                continue
            text = "\n".join(lines)
    return text


def load(kind: str, path: Path) -> None:
    if kind == "tree":
        spec = load_tree(str(path), {})
        assert spec.problems is not None
    elif kind == "cell":
        cfg, problems = check_cell_config(path)
        assert cfg is not None or problems
    else:
        sc, problems = check_scenario(path)
        assert sc is not None or problems
        for p in problems:
            assert p.src.file, p   # every problem names its file


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(sorted(SOURCES)), ops=st.lists(mutation, min_size=1, max_size=4))
def test_mutated_yaml_never_raises(tmp_path, kind, ops):
    (tmp_path / "brush_side.yaml").write_text(BRUSH)   # the tree's include
    path = tmp_path / f"{kind}.yaml"
    path.write_text(mutate(SOURCES[kind], ops))
    load(kind, path)


def test_binary_and_empty_files(tmp_path):
    for kind in SOURCES:
        for data in (b"", b"\xff\xfe\x00garbage", b"\x00" * 10, "émoji: ✓\n".encode()):
            p = tmp_path / f"{kind}.yaml"
            p.write_bytes(data)
            load(kind, p)

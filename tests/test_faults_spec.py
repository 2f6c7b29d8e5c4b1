"""Fault scenario files: the shipped ones validate, bad ones get located messages."""
from __future__ import annotations

from pathlib import Path

import pytest

from cell.faults.catalog import FAULT_TYPES
from cell.faults.spec import check_against_cell, check_scenario

ROOT = Path(__file__).resolve().parent.parent
FILES = sorted((ROOT / "faults").glob("*.yaml"))


def write(tmp_path, text: str) -> str:
    p = tmp_path / "f.yaml"
    p.write_text(text)
    return str(p)


def test_shipped_scenarios_validate_and_cover_at_least_ten_types():
    types = set()
    for f in FILES:
        sc, problems = check_scenario(f)
        assert not problems, f"{f}: {problems.format()}"
        types |= {x.type for x in sc.faults}
    assert len(types) >= 10
    assert types <= set(FAULT_TYPES)


def test_shipped_scenarios_target_devices_of_the_small_cell():
    from cell.cellconfig import load_cell_config
    kinds = load_cell_config(ROOT / "cells" / "sim_fault_small.yaml").device_kinds
    for f in FILES:
        sc, _ = check_scenario(f)
        problems = check_against_cell(sc, kinds)
        assert not problems, f"{f}: {problems.format()}"


def test_unknown_type_is_located_with_a_hint(tmp_path):
    f = write(tmp_path, "scenario: x\nfaults:\n  - type: vacum_seal_loss\n    when: {at_s: 1}\n")
    sc, problems = check_scenario(f)
    assert sc is None
    msg = problems.format()
    assert ":3:" in msg and "vacuum_seal_loss" in msg


def test_two_triggers_and_missing_per_are_errors(tmp_path):
    f = write(tmp_path, "scenario: x\nfaults:\n  - type: ft_dropout\n    when: {at_s: 1, on_start: pick}\n"
                        "  - type: ft_dropout\n    when: {probability: 0.1}\n")
    sc, problems = check_scenario(f)
    assert sc is None
    msg = problems.format()
    assert "exactly one of" in msg and "per: DEVICE.METHOD" in msg


def test_bad_param_value_and_name(tmp_path):
    f = write(tmp_path, "scenario: x\nfaults:\n  - type: ft_spike\n    when: {at_s: 1}\n"
                        "    params: {force_nn: 3}\n  - type: ft_spike\n    when: {at_s: 1}\n"
                        "    params: {force_n: lots}\n")
    sc, problems = check_scenario(f)
    msg = problems.format()
    assert "force_nn" in msg and "did you mean" in msg and ":5:" in msg
    assert "must be a number" in msg and ":8:" in msg


@pytest.mark.parametrize("text,needle", [
    ("scenario: x\nfaults: [\n", "f.yaml"),
    ("- just\n- a list\n", "must be a mapping"),
    ("scenario: x\nfaults: []\n", "faults"),
    ("scenario: x\nfaults:\n  - type: estop\n    when: {at_s: -1}\n", "at_s"),
    ("scenario: x\nfaults:\n  - type: estop\n    when: {at_s: 2 min}\n", "at_s"),          # units
    ("scenario: x\nfaults:\n  - type: estop\n    when: {at_s: 1}\n    duration_s: 5 ms\n", "duration_s"),
    ("scenario: x\nfaults:\n  - type: estop\n    when: {at_s: 1}\n    colour: red\n", "colour"),
])
def test_malformed_files_never_raise(tmp_path, text, needle):
    sc, problems = check_scenario(write(tmp_path, text))
    assert sc is None and problems
    assert needle in problems.format()


def test_target_device_must_exist(tmp_path):
    f = write(tmp_path, "scenario: x\nfaults:\n  - type: device_disconnect\n    device: camra\n"
                        "    when: {on_call: camra.capture}\n")
    sc, problems = check_scenario(f)
    assert not problems
    msg = check_against_cell(sc, {"camera": "camera", "arm": "arm"}).format()
    assert "camra" in msg and "camera" in msg

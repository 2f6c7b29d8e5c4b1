"""The tree loader: good trees, and bad ones each reported with file:line:col and tree path."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

import executive_fakes as fk  # registers FakeMove, Hold, Produce, Consume
from cell.cellconfig import check_cell_config
from cell.treeload import convert_param, load_tree


def problems(tmp_path, text, **kw):
    spec = load_tree(fk.tree_file(tmp_path, text), **kw)
    return [str(p) for p in spec.problems.sorted()]


def one(tmp_path, text, pattern, line=None, col=None, **kw):
    probs = problems(tmp_path, text, **kw)
    hits = [p for p in probs if re.search(pattern, p)]
    assert hits, f"{pattern!r} not in {probs}"
    if line is not None:
        m = re.match(r".*?:(\d+):(\d+): ", hits[0])
        assert int(m.group(1)) == line, hits[0]
        if col is not None:
            assert int(m.group(2)) == col, hits[0]
    return probs


def test_examples_are_valid():
    for f in ("hello.yaml", "decake_like.yaml"):
        spec = load_tree(f"trees/examples/{f}")
        assert not spec.problems, spec.problems.format()
    spec = load_tree("trees/examples/decake_like.yaml")
    paths = [n.path for n in spec.root.walk()]
    assert "guard/cycle/brush_bottom/timeout/brushing" in paths and "guard/cycle/brush_top/timeout/brushing" in paths
    assert len(spec.files) == 2


def test_params_typed_and_substituted(tmp_path):
    text = """
        params:
          t: {type: float, default: 1}
          label: {type: str, default: part}
          n: 2
        root:
          sequence:
            children:
              - Wait: {seconds: "${t}"}
              - Log: {message: "${label}_${n}"}
    """
    spec = load_tree(fk.tree_file(tmp_path, text), {"t": "2.5"})
    assert not spec.problems
    wait, log = spec.root.children
    assert wait.params.seconds == 2.5 and log.params.message == "part_2"
    assert one(tmp_path, text, r"unknown parameter 'tt' \(did you mean: t\?\)", params={"tt": "1"})
    assert one(tmp_path, text, r"parameter 't' is float", params={"t": "fast"})
    assert convert_param("yes", "bool") is True and convert_param("[1, 2]", "list") == [1, 2]
    with pytest.raises(ValueError):
        convert_param("maybe", "bool")


def test_unknown_behaviour_with_closest_name(tmp_path):
    one(tmp_path, """
        root:
          sequence:
            children:
              - Succeed: {}
              - Wiat: {seconds: 1}
    """, r"unknown node type or behaviour 'Wiat' \(did you mean: Wait", line=6, col=9)


def test_unknown_control_type_and_field(tmp_path):
    probs = one(tmp_path, """
        root:
          sequense:
            children: []
    """, r"'sequense' \(did you mean: sequence")
    one(tmp_path, """
        root:
          retry: {atempts: 2, child: {Succeed: {}}}
    """, r"unknown parameter 'atempts' for retry \(did you mean: attempts\?\)", line=3, col=11)


def test_missing_unknown_wrong_type_out_of_range(tmp_path):
    text = """
        root:
          sequence:
            children:
              - Log: {}
              - Wait: {secs: 1}
              - Wait: {seconds: "1.5"}
              - Wait: {seconds: -2}
              - Wait: {seconds: [1]}
              - timeout: {seconds: 0, child: {Succeed: {}}}
    """
    probs = problems(tmp_path, text)
    joined = "\n".join(probs)
    assert re.search(r":5:9: error: missing parameter 'message' for Log", joined)
    assert re.search(r":6:16: error: unknown parameter 'secs' for Wait \(did you mean: seconds\?\)", joined)
    assert re.search(r":7:25: error: Wait.seconds should be float, got string '1.5'", joined)
    assert re.search(r":8:25: error: Wait.seconds: Input should be greater than or equal to 0", joined)
    assert re.search(r":9:25: error: Wait.seconds: .*got list", joined)
    assert re.search(r":10:28: error: timeout.seconds: Input should be greater than 0", joined)
    assert len(probs) == 6  # all found in one pass, no cascades


def test_undefined_reference(tmp_path):
    one(tmp_path, """
        params: {brush_time_s: 3.0}
        root: {Wait: {seconds: "${brush_tme_s}"}}
    """, r"undefined parameter \$\{brush_tme_s\} \(did you mean: brush_time_s\?\)", line=3, col=24)


def test_include_params_and_cycle(tmp_path):
    fk.tree_file(tmp_path, """
        params: {side: {type: str}}
        root: {Log: {message: "side ${side}"}}
    """, "sub.yaml")
    spec = load_tree(fk.tree_file(tmp_path, """
        root:
          sequence:
            children:
              - include: {file: sub.yaml, name: a, params: {side: top}}
              - include: {file: sub.yaml, name: b, params: {side: bottom}}
    """))
    assert not spec.problems
    assert [c.params.message for c in spec.root.children] == ["side top", "side bottom"]
    assert [c.path for c in spec.root.children] == ["sequence/a", "sequence/b"]
    one(tmp_path, """
        root: {include: {file: sub.yaml}}
    """, r"parameter 'side' has no default and was not given")
    one(tmp_path, """
        root: {include: {file: sub.yaml, params: {sde: x, side: y}}}
    """, r"unknown parameter 'sde' \(did you mean: side\?\)", line=2, col=43)
    fk.tree_file(tmp_path, "root: {include: b.yaml}\n", "a.yaml")
    fk.tree_file(tmp_path, "root: {sequence: {children: [{include: a.yaml}]}}\n", "b.yaml")
    probs = load_tree(tmp_path / "a.yaml").problems.format()
    assert "include cycle: a.yaml -> b.yaml -> a.yaml" in probs and "b.yaml:1:" in probs


def test_dataflow_port_read_before_write(tmp_path):
    probs = one(tmp_path, """
        root:
          sequence:
            children:
              - Consume: {name: use, ports: {inp: /part}}
              - Produce: {name: make, ports: {out: /part}}
    """, r"Consume reads blackboard key '/part' \(port 'inp'\) that no earlier node can have written; "
         r"written only later by sequence/make", line=5, col=9)
    assert not problems(tmp_path, """
        root:
          sequence:
            children:
              - Produce: {ports: {out: /part}}
              - Consume: {ports: {inp: /part}}
    """)
    assert not problems(tmp_path, """
        blackboard: {/part: 3}
        root: {Consume: {ports: {inp: part}}}
    """)
    assert not problems(tmp_path, """
        root:
          sequence:
            children:
              - SetBlackboard: {key: /inp, value: 1}
              - Consume: {}
    """)
    one(tmp_path, "root: {Consume: {ports: {inpt: /x}}}\n", r"Consume has no port 'inpt' \(did you mean: inp\?\)")


def test_duplicate_names_and_structure_errors(tmp_path):
    probs = problems(tmp_path, """
        root:
          sequence:
            children:
              - Wait: {name: w}
              - Wait: {name: w}
              - retry: {attempts: 2, children: [{Succeed: {}}]}
              - parallel: {success: 5, children: [{Succeed: {}}]}
              - 42
              - {Wait: {}, Log: {}}
    """)
    joined = "\n".join(probs)
    assert "duplicate node name 'w' (first used at line 5)" in joined
    assert "retry takes 'child', not 'children'" in joined
    assert "parallel success=5 but it has 1 children" in joined
    assert "got integer 42" in joined
    assert "a mapping with 2 keys" in joined


def test_yaml_syntax_error_and_duplicate_key_have_lines(tmp_path):
    one(tmp_path, "root:\n  sequence:\n    children: [\n      - Wait: {}\n", r"YAML syntax error", line=4)
    one(tmp_path, "root: {Wait: {seconds: 1, seconds: 2}}\n", r"duplicate key 'seconds'", line=1, col=27)
    one(tmp_path, "", r"empty tree file")
    one(tmp_path, "roots: {}\n", r"unknown top-level key 'roots' \(did you mean: root")


def test_cell_config_validation_with_lines(tmp_path, monkeypatch):
    fk.install_adapter(monkeypatch)
    path = fk.tree_file(tmp_path, """
        name: c
        tick_hz: 0
        clok: sim
        stations:
          bin: {position: [1, 2]}
        safety: {max_tcp_speed: 2.0, vacum_loss: stop}
        devices:
          a: {driver: fake.mover, options: {sped: 1}}
          b: {driver: fake.movr}
          c: {driver: fake.mover, options: {speed: fast}}
    """, "cell.yaml")
    cfg, probs = check_cell_config(path)
    text = probs.format()
    assert cfg is None
    assert re.search(r"cell.yaml:3:10: error: cell config tick_hz: Input should be greater than 0", text)
    assert re.search(r"cell.yaml:4:1: error: unknown key 'clok' in cell config \(did you mean: clock", text)
    assert re.search(r"cell.yaml:6:19: error: cell config stations.bin.position: missing item 2", text)
    assert re.search(r"cell.yaml:7:30: error: unknown key 'vacum_loss' in cell config \(did you mean: vacuum_loss", text)
    assert re.search(r"cell.yaml:9:37: error: unknown key 'sped' in fake.mover options \(did you mean: speed", text)
    assert re.search(r"cell.yaml:10:15: error: unknown adapter 'fake.movr' for device 'b' \(did you mean: fake.mover", text)
    assert re.search(r"cell.yaml:11:44: error: fake.mover options speed: Input should be a valid number", text)


def test_world_section_validated_by_simulator_model(tmp_path):
    pytest.importorskip("sim_drivers.world_config")
    path = fk.tree_file(tmp_path, """
        name: c
        clock: sim
        world:
          arm: {model: ur6}
    """, "cell.yaml")
    _, probs = check_cell_config(path)
    assert re.search(r"cell.yaml:5:16: error: world arm.model", probs.format())


def test_entry_point_modules_loaded_and_broken_ones_reported(monkeypatch, tmp_path):
    import cell.registry as reg
    from cell.behavior import REGISTRY

    class EP:
        def __init__(self, name, value):
            self.name, self.value = name, value

    monkeypatch.setattr(reg, "entry_points", lambda group: [EP("fakes", "executive_fakes"),
                                                            EP("broken", "no_such_behaviour_pkg")])
    monkeypatch.setattr(reg, "_loaded", False)
    monkeypatch.setattr(reg, "load_errors", {})
    reg.load_behaviors()
    assert "FakeMove" in REGISTRY and "Wait" in REGISTRY
    assert "ModuleNotFoundError" in reg.load_errors["no_such_behaviour_pkg"]
    from cell.palette import format_palette, palette
    assert "no_such_behaviour_pkg failed to import" in format_palette(palette())
    # an unknown type in a tree says which modules failed to import (the type may live there)
    spec = load_tree(fk.tree_file(tmp_path, "root: {BrushPart: {}}\n"))
    msg = str(spec.problems)
    assert "unknown node type or behaviour 'BrushPart'" in msg
    assert "failed to import: no_such_behaviour_pkg: ModuleNotFoundError" in msg


def test_two_includes_of_one_file_get_distinct_paths(tmp_path):
    fk.tree_file(tmp_path, "root: {Succeed: {}}\n", "sub.yaml")
    spec = load_tree(fk.tree_file(tmp_path, """
        root:
          sequence:
            children:
              - include: sub.yaml
              - include: sub.yaml
    """))
    assert not spec.problems
    assert [c.path for c in spec.root.children] == ["sequence/sub", "sequence/sub#2"]


def test_port_types_checked_between_writer_and_reader(tmp_path):
    one(tmp_path, """
        root:
          sequence:
            children:
              - ProduceText: {name: txt, ports: {out: /part}}
              - Consume: {ports: {inp: /part}}
    """, r"Consume reads '/part' \(port 'inp'\) as int but sequence/txt \(line 5\) writes it as str", line=6)
    assert not problems(tmp_path, """
        root:
          sequence:
            children:
              - ProduceText: {ports: {out: /part}}
              - Produce: {ports: {out: /part}}
              - Consume: {ports: {inp: /part}}
    """)  # one compatible writer is enough (the check is for certain mistakes only)
    assert not problems(tmp_path, """
        root:
          sequence:
            children:
              - SetBlackboard: {key: /part, value: 3}
              - Consume: {ports: {inp: /part}}
    """)  # untyped writers are not checked


def test_error_inside_included_file_points_there(tmp_path):
    fk.tree_file(tmp_path, "root:\n  sequence:\n    children:\n      - Wait: {seconds: x}\n", "inner.yaml")
    fk.tree_file(tmp_path, "root: {Wait: {seconds: [}\n", "broken.yaml")
    probs = problems(tmp_path, """
        root:
          sequence:
            children:
              - include: inner.yaml
              - include: broken.yaml
    """)
    joined = "\n".join(probs)
    assert re.search(r"inner.yaml:4:25: error: Wait.seconds should be float, got string 'x' \[sequence/inner/Wait\]", joined)
    assert re.search(r"broken.yaml:1:\d+: error: YAML syntax error", joined)


def _fuzz_strategy():
    from hypothesis import strategies as st
    keys = st.sampled_from(["root", "params", "blackboard", "sequence", "selector", "parallel", "retry",
                            "timeout", "guard", "include", "children", "child", "name", "Wait", "Log",
                            "Counter", "seconds", "ports", "devices", "attempts", "success", "key",
                            "op", "value", "type", "default", "memory", "file", "${x}", "count",
                            "devices", "driver", "options", "tick_hz", "clock", "world", "stations",
                            "position", "safety"])
    scalars = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(-10, 10, allow_nan=False),
                        st.sampled_from(["${x}", "${nope}", "a", "all", "one", "==", "sub.yaml", "/k"]))
    return st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(keys, inner, max_size=4)),
                        max_leaves=25)


def test_fuzz_loader_never_raises(tmp_path):
    """Whatever YAML an engineer writes, the loader reports problems instead of raising."""
    import yaml
    from hypothesis import HealthCheck, given, settings

    fk.tree_file(tmp_path, "params: {x: {type: int, default: 1}}\nroot: {Succeed: {}}\n", "sub.yaml")
    path = tmp_path / "fuzz.yaml"

    @settings(max_examples=80, deadline=None, suppress_health_check=list(HealthCheck))
    @given(_fuzz_strategy())
    def check(doc):
        path.write_text(yaml.safe_dump({"params": {"x": 2}, "root": doc} if not isinstance(doc, dict) else doc))
        spec = load_tree(path, {"x": "3"})
        for p in spec.problems:
            assert p.src.file and isinstance(p.message, str)
        _, probs = check_cell_config(path, check_adapters=False)  # the same text as a cell config
        for p in probs:
            assert isinstance(p.message, str)

    check()


def test_station_names_are_checked_against_the_cell(tmp_path):
    """A tree leaf naming a station the cell config lacks (a typo, or a layout without it) is a
    validation error with file:line and the closest names, before anything moves."""
    from cell.validate import validate_files

    root = Path(__file__).resolve().parents[1]
    good = validate_files([str(root / "trees" / "decaking.yaml")], str(root / "cells" / "sim.yaml"))
    assert not any(p.errors for p in good.values())
    text = (root / "cells" / "sim.yaml").read_text().replace("flipper_wait:", "flipper_wayt:")
    bad_cell = tmp_path / "sim_typo.yaml"
    bad_cell.write_text(text)
    res = validate_files([str(root / "trees" / "decaking.yaml")], str(bad_cell))
    errs = [e for p in res.values() for e in p.errors]
    assert len(errs) == 1
    msg = str(errs[0])
    assert "MoveTo station 'flipper_wait'" in msg and "flipper_wayt" in msg and "decaking.yaml:" in msg

"""RerunRecorder: every log_* method writes an entity the Rerun CLI can read back."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cell.clock import SimClock
from cell.context import NullRecorder
from drivers.types import Pose


def test_every_log_method_lands_in_the_file(tmp_path):
    pytest.importorskip("rerun")
    from cell.recorder import RerunRecorder
    path = tmp_path / "api.rrd"
    clock = SimClock()
    r = RerunRecorder(str(path), clock)
    r.log_image("cam/rgb", np.zeros((4, 5, 3), np.uint8))
    clock.advance(0.1)
    r.log_depth("cam/depth", np.ones((4, 5), np.float32))
    r.log_points("cloud", np.random.default_rng(0).random((10, 3)), colors=np.full((10, 3), 200, np.uint8))
    r.log_pose("tcp", Pose((0.1, 0.2, 0.3), (0, 0, 0, 1)))
    r.log_scalar("force", 3.5)
    r.log_text("note", "hello", level="warning")
    r.log_status("a/b", "RUNNING")
    r.log_event("part_state", {"t": 0.05, "node": "x", "state": "ok"})
    r.close()
    exe = Path(sys.executable).parent / "rerun"
    if not exe.exists():
        pytest.skip("rerun CLI not installed next to python")
    out = subprocess.run([str(exe), "rrd", "print", str(path)], capture_output=True, text=True, timeout=60).stdout
    for entity in ("/cam/rgb", "/cam/depth", "/cloud", "/tcp", "/force", "/note", "/tree/a/b",
                   "/events/part_state"):
        assert entity in out, entity


def test_null_recorder_accepts_everything():
    r = NullRecorder()
    assert r.enabled is False
    assert r.log_image("x", None) is None and r.log_anything_at_all(1, 2, k=3) is None

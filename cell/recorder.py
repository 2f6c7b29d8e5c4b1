"""Rerun recording of a run (`cell run --rerun OUT.rrd`): tree status over time and whatever the
behaviours log through `context.recorder`. Written to a file with a RecordingStream (no viewer);
open it later with `rerun OUT.rrd`.

Timeline "sim" is the run's clock time in seconds. Entity paths:
  events/<kind>          every journal event as text (failures, faults, part_state...)
  cycles                 one line per completed cycle
  tree/<node path>       status of every node as a scalar (0 INVALID, 1 RUNNING, 2 SUCCESS, 3 FAILURE)
                         plus a text line at each change
  <whatever behaviours pass>  images, depth, points, poses, scalars, text
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .context import NullRecorder  # re-exported: the recorder used when a run is not recorded

STATUS_CODE = {"INVALID": 0.0, "RUNNING": 1.0, "SUCCESS": 2.0, "FAILURE": 3.0}


class RerunRecorder:
    """Records to an .rrd file. Every method takes an entity path; time is the run's clock."""

    enabled = True

    def __init__(self, path: str, clock: Any, application_id: str = "cell"):
        import rerun as rr  # [viz] extra; imported only when recording

        self.rr = rr
        self.clock = clock
        self.path = path
        self.rec = rr.RecordingStream(application_id=application_id)
        self.rec.save(path)

    def _time(self, t: float | None = None) -> None:
        self.rec.set_time("sim", duration=float(self.clock.now() if t is None else t))

    def log_status(self, node_path: str, status: str, t: float | None = None) -> None:
        self._time(t)
        ent = "tree/" + node_path
        self.rec.log(ent, self.rr.Scalars([STATUS_CODE.get(status, -1.0)]))
        self.rec.log(ent + "/log", self.rr.TextLog(status, level="INFO" if status != "FAILURE" else "WARN"))

    def log_image(self, path: str, image: np.ndarray) -> None:
        self._time()
        self.rec.log(path, self.rr.Image(np.asarray(image)))

    def log_depth(self, path: str, depth: np.ndarray, meter: float = 1.0) -> None:
        """Depth in metres by default (meter = units per metre)."""
        self._time()
        self.rec.log(path, self.rr.DepthImage(np.asarray(depth, dtype=np.float32), meter=meter))

    def log_points(self, path: str, points: np.ndarray, colors: np.ndarray | None = None) -> None:
        self._time()
        self.rec.log(path, self.rr.Points3D(np.asarray(points, dtype=np.float32), colors=colors))

    def log_pose(self, path: str, pose: Any) -> None:
        """A drivers.types.Pose (position + quaternion xyzw) as a transform."""
        self._time()
        self.rec.log(path, self.rr.Transform3D(translation=list(pose.position),
                                               quaternion=self.rr.Quaternion(xyzw=list(pose.quaternion))))

    def log_scalar(self, path: str, value: float) -> None:
        self._time()
        self.rec.log(path, self.rr.Scalars([float(value)]))

    def log_text(self, path: str, text: str, level: str = "info") -> None:
        self._time()
        lvl = {"warning": "WARN", "warn": "WARN", "critical": "CRITICAL"}.get(level.lower(), level.upper())
        self.rec.log(path, self.rr.TextLog(str(text), level=lvl))

    def log_event(self, kind: str, data: dict) -> None:
        """A journal event as text on events/<kind> (at its own clock time)."""
        from .journal import to_json
        d = dict(data)
        self._time(d.pop("t", None))
        node = d.pop("node", None)
        level = "WARN" if kind in ("failure", "fault", "error", "guard_halt") else "INFO"
        self.rec.log(f"events/{kind}", self.rr.TextLog(f"{node or ''} {to_json(d)}".strip(), level=level))

    def close(self) -> None:
        try:
            self.rec.flush()
        finally:
            self.rec.disconnect()


__all__ = ["RerunRecorder", "NullRecorder", "STATUS_CODE"]

"""Denso position types at the b-CAP edge: P = (X, Y, Z mm, RX, RY, RZ deg, FIG), J = joints deg.

The rotation convention of RC8 P-type (RX, RY, RZ) is NOT verified here: DENSO documents it in the
RC8 programming manual, which we could not read. The default is rotations about the fixed X, then Y,
then Z axes (scipy "xyz"); `euler` makes it configurable. Adapter and emulator use this module, so
they agree with each other whatever the real convention turns out to be.
"""
from __future__ import annotations

import math
import re
from typing import Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.types import Pose


def pose_to_p(p: Pose, euler: str = "xyz") -> list[float]:
    rx, ry, rz = Rotation.from_quat(p.quaternion).as_euler(euler, degrees=True)
    x, y, z = (1000.0 * v for v in p.position)
    return [x, y, z, float(rx), float(ry), float(rz)]


def p_to_pose(v: Sequence[float], euler: str = "xyz") -> Pose:
    if len(v) < 6:
        raise ValueError(f"P-type needs 6 values, got {len(v)}")
    q = Rotation.from_euler(euler, [float(v[3]), float(v[4]), float(v[5])], degrees=True).as_quat()
    return Pose((v[0] / 1000.0, v[1] / 1000.0, v[2] / 1000.0), tuple(q))


def joints_to_deg(q: Sequence[float]) -> list[float]:
    return [math.degrees(float(x)) for x in q]


def deg_to_joints(v: Sequence[float], dof: int = 6) -> np.ndarray:
    if len(v) < dof:
        raise ValueError(f"J-type needs {dof} values, got {len(v)}")
    return np.radians(np.asarray(v[:dof], dtype=float))


def format_pose(kind: str, values: Sequence[float], fig: int | None = None) -> str:
    """`@P P(x, y, z, rx, ry, rz, fig)` / `@P J(j1, ..., j6)`: the string form of a Move target."""
    vals = list(values) + ([fig] if (fig is not None and kind == "P") else [])
    inner = ", ".join(f"{v:.6f}" if isinstance(v, float) else str(v) for v in vals)
    return f"@P {kind}({inner})"


_POSE_RE = re.compile(r"^\s*(?:@\w+\s+)?([PJT])\s*\(([^()]*)\)\s*$", re.IGNORECASE)


def parse_pose(arg) -> tuple[str, list[float]]:
    """Parse a Move target in either form the samples use: the string `"@P P(...)"` or the list
    `[[values], "P"|"J", "@E"]`. Returns (kind, values). Raises ValueError."""
    if isinstance(arg, str):
        m = _POSE_RE.match(arg)
        if not m:
            raise ValueError(f"cannot parse pose string {arg!r}")
        try:
            vals = [float(x) for x in m.group(2).split(",")]
        except ValueError:
            raise ValueError(f"non-numeric value in pose {arg!r}") from None
        return m.group(1).upper(), vals
    if isinstance(arg, list) and len(arg) >= 2 and isinstance(arg[0], list) \
            and isinstance(arg[1], str):
        return arg[1].upper(), [float(x) for x in arg[0]]
    raise ValueError(f"cannot parse pose argument {arg!r}")

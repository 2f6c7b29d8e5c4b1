"""The decaking cell's station-to-station moves (thesis 3.5.1 steps 3-9), as planning problems.

Built from the cell config's `stations:` section, the same names the decaking trees use. Each move
says whether the cup holds a part (the planner then carries a box of the insole's size), the
retreat (lift) at its start and the approach (straight descent) at its end.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.types import Pose

INSOLE_HALF = (0.125, 0.046, 0.006)  # m, a 250 x 92 x 12 mm insole under the cup


@dataclass(frozen=True)
class CellMove:
    name: str
    goal: np.ndarray          # 4x4 TCP pose in the world
    holding: bool
    retreat: float = 0.0      # m straight up first
    approach: float = 0.0     # m straight down to the goal at the end


def _tool_down(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    return Pose.from_xyz_rpy(x, y, z, np.pi, 0.0, yaw).as_matrix()


def _st(stations: dict, name: str) -> dict:
    s = stations[name]
    return s if isinstance(s, dict) else s.model_dump()


def decaking_moves(stations: dict, pick_offsets: list[tuple[float, float]] | None = None
                   ) -> list[CellMove]:
    """One decaking cycle per pick offset (dx, dy) in the origin bin: home -> pick -> brush ->
    flipper entrance -> flipper exit pick -> brush -> destination bin -> (next pick)."""
    ob, br = _st(stations, "origin_bin"), _st(stations, "brush")
    fe, fx = _st(stations, "flipper_entrance"), _st(stations, "flipper_exit")
    db, rb = _st(stations, "destination_bin"), _st(stations, "reject_bin")
    home = _st(stations, "home")
    offsets = pick_offsets or [(0.0, 0.0)]
    chute_yaw = float(np.radians(fe.get("rpy_deg", (0, 0, 0))[2]))
    brush_top = br["position"][2] + (br.get("size") or (0, 0, 0))[2]
    moves: list[CellMove] = []
    hx, hy, hz = home["position"]
    moves.append(CellMove("home", _tool_down(hx, hy, hz), False))
    for k, (dx, dy) in enumerate(offsets):
        ox, oy, oz = ob["position"]
        pick_z = oz + 0.03                       # a part lying on the bin floor
        moves.append(CellMove(f"pick_{k}", _tool_down(ox + dx, oy + dy, pick_z), False,
                              retreat=0.0 if k == 0 else 0.05, approach=0.06))
        bx, by, _ = br["position"]
        moves.append(CellMove(f"brush_{k}", _tool_down(bx, by, brush_top + 0.10), True,
                              retreat=0.06))
        moves.append(CellMove(f"flipper_entrance_{k}",
                              _tool_down(*fe["position"], chute_yaw), True, retreat=0.05))
        fxp = fx["position"]
        moves.append(CellMove(f"flipper_exit_{k}", _tool_down(fxp[0], fxp[1], fxp[2] + 0.015),
                              False, approach=0.06))
        # out of the flipper's tray over its 60 mm side walls (+ margin) before moving on
        moves.append(CellMove(f"brush2_{k}", _tool_down(bx, by, brush_top + 0.10), True,
                              retreat=0.09))
        dx_, dy_, dz_ = db["position"]
        moves.append(CellMove(f"destination_{k}", _tool_down(dx_, dy_, dz_ + 0.06), True,
                              retreat=0.06, approach=0.08))
    rx, ry, rz = rb["position"]
    moves.append(CellMove("reject", _tool_down(rx, ry, rz + 0.06), False, retreat=0.05))
    return moves

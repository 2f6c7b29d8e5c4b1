"""The cell config's optional `planning:` section (pydantic only, so config validation stays light)."""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field


class PlanningConfig(BaseModel):
    """The cell config's optional `planning:` section (all keys optional; SI units)."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = True
    margin_m: float = Field(0.01, ge=0.0, le=0.1, description="clearance to every body")
    line_margin_m: float = Field(0.004, ge=0.0, le=0.1,
                                 description="clearance along the straight approach/retreat lines "
                                             "(slow, at a station; the free moves keep margin_m)")
    time_limit_s: float = Field(1.0, gt=0, le=30, description="RRT-Connect time limit per move")
    resolution_rad: float = Field(0.01, gt=0, le=0.1,
                                  description="largest joint step between checked configurations")
    rrt_range_rad: float = Field(0.6, gt=0, le=3.0, description="RRT-Connect extension step")
    search_coarseness: float = Field(2.0, ge=1.0, le=5.0,
                                     description="RRT checks every this x resolution_rad; the "
                                                 "path is then re-checked (and repaired) at "
                                                 "resolution_rad")
    simplify_time_s: float = Field(0.03, ge=0, le=5,
                                   description="> 0: run OMPL's path simplifier to completion after RRT "
                                               "(deterministic with the seeded RNG); 0: skip it")
    cartesian_step_m: float = Field(0.005, gt=0, le=0.05)
    velocity_scale: float = Field(1.0, gt=0, le=1.0, description="fraction of each joint's vmax")
    acceleration_scale: float = Field(1.0, gt=0, le=1.0, description="fraction of each joint's amax")
    jerk_per_accel: float = Field(10.0, gt=0, le=1000,
                                  description="jerk limit = this x the acceleration limit (1/s); "
                                              "neither data sheet gives one")
    timing_dt_s: float = Field(0.008, gt=0, le=0.05, description="trajectory sample period")
    blend: bool = True
    blend_stops: bool = Field(True, description="also time each move with a stop at every corner "
                                                "(the top of a lift, a via height, above an "
                                                "approach) and round the stops where the turn "
                                                "keeps the TCP cap and clears every body "
                                                "(planning/timing.py blend_corners); the faster "
                                                "timing is executed")
    max_tcp_speed: float | None = Field(None, gt=0, le=5.0,
                                        description="m/s TCP speed cap (default: the cell's "
                                                    "safety.max_tcp_speed, 90 % of it)")
    transit_z: float | None = Field(None, description="decaking: lift/approach height override")
    via_heights_m: list[float] = Field([0.35, 0.5], max_length=6,
                                       description="before RRT: try lift-over paths through the "
                                                   "poses this high (world z) above start and goal")
    reuse_paths: bool = Field(True, description="try earlier RRT paths between nearby "
                                                "configurations (re-checked) before a new search")
    reuse_tolerance_rad: float = Field(1.0, gt=0, le=3.0,
                                       description="largest joint offset of start/goal from an "
                                                   "earlier path's ends for it to be tried")
    search_window_rad: float = Field(1.5, gt=0, le=6.3,
                                     description="RRT samples within the start-goal joint span "
                                                 "widened by this (then the full limits)")
    seed: int = 1

"""Schema of the cell config's `world:` section (simulation only). Unknown keys are errors.

SI units unless a field name says `_mm` / `_deg` (edge units for people editing YAML).
The `scene:` sub-dict is opaque here: it is handed to `sim_drivers.scene.build_scene(world, scene)`.
"""
from __future__ import annotations

from typing import Annotated, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class BasePose(_Strict):
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, world frame
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)


class VacuumConfig(_Strict):
    """Vacuum generator + cup seal model (defaults: Karcher NT 70/2-like, 40 mm cup)."""

    supply_kpa: float = Field(20.0, gt=0)  # vacuum the generator reaches on a perfect seal
    rise_time_constant_s: float = Field(0.12, gt=0)  # first-order rise when sealed
    fall_time_constant_s: float = Field(0.05, gt=0)  # decay on leak / switch-off
    open_leak_kpa: float = Field(0.8, ge=0)  # level reached with the cup open to air
    efficiency: float = Field(0.8, gt=0, le=1)  # holding force = level * area * efficiency
    cup_friction: float = Field(0.6, gt=0)  # shear capacity = friction * holding force
    switch_threshold_kpa: float = Field(10.0, gt=0)  # vacuum switch "seal ok" level
    switch_latency_s: float = Field(0.01, ge=0)
    relay_latency_s: float = Field(0.02, ge=0)
    normal_tolerance_deg: float = Field(15.0, gt=0, le=60)  # surface normal vs cup axis
    flatness_mm: float = Field(2.0, gt=0)  # lip compliance: max deviation over the footprint
    min_coverage: float = Field(0.92, gt=0, le=1)  # fraction of footprint rays on the part
    attach_distance_mm: float = Field(2.5, gt=0)  # lip must be this close to the surface
    overload_time_s: float = Field(0.03, ge=0)  # overload must last this long to break the seal
    seal_check_hz: float = Field(50.0, gt=0)  # ray-cast seal check rate (holding: 1/5 of it)


class SuctionTool(_Strict):
    type: Literal["suction"] = "suction"
    cup_diameter_mm: float = Field(40.0, gt=5, le=200)
    tube_length_mm: float = Field(90.0, gt=0)
    bellows_stroke_mm: float = Field(12.0, gt=0)
    bellows_stiffness: float = Field(1500.0, gt=0)  # N/m along the cup axis
    bellows_damping: float = Field(8.0, ge=0)  # N s/m (explicit per step: keep c*dt/m_cup < 1)
    vacuum: VacuumConfig = VacuumConfig()


class GripperTool(_Strict):
    """Robotiq Hand-E-like parallel gripper."""

    type: Literal["gripper"] = "gripper"
    stroke_mm: float = Field(50.0, gt=0)
    min_speed: float = Field(0.020, gt=0)  # m/s (Hand-E: 20-150 mm/s)
    max_speed: float = Field(0.150, gt=0)
    min_force: float = Field(20.0, gt=0)  # N (Hand-E: 20-185 N)
    max_force: float = Field(185.0, gt=0)
    finger_friction: float = Field(1.0, gt=0)
    command_latency_s: float = Field(0.03, ge=0)  # Modbus RTU round trip + controller
    width_noise_mm: float = Field(0.05, ge=0)
    detect_tolerance_mm: float = Field(1.0, gt=0)  # stopped this far short of the target = object


Tool = Annotated[Union[SuctionTool, GripperTool], Field(discriminator="type")]


class ArmConfig(_Strict):
    model: Literal["vs060", "ur5e"] = "vs060"
    base: BasePose = BasePose()
    tool: Tool = SuctionTool()
    home_deg: tuple[float, float, float, float, float, float] | None = None
    command_latency_s: float = Field(0.008, ge=0)  # controller cycle before a motion starts
    control_hz: float = Field(125.0, gt=0)  # motion/force loop rate (Denso slave mode: 8 ms)
    position_gain: float = Field(0.3, gt=0)  # pybullet motor gains (stiff servo)
    velocity_gain: float = Field(1.0, gt=0)


class LimitsConfig(_Strict):
    joint_accel_scale: float = Field(1.0, gt=0, le=1)  # fraction of the model's joint accel
    max_tcp_accel: float = Field(4.0, gt=0)  # m/s^2 for Cartesian moves
    guard_stop_decel: float = Field(3.0, gt=0)  # m/s^2 braking once a guard trips


class NoiseConfig(_Strict):
    ft_force_sigma: float = Field(0.06, ge=0)  # N (ATI Gamma-like)
    ft_torque_sigma: float = Field(0.003, ge=0)  # N m
    ft_bias_walk_force: float = Field(0.02, ge=0)  # N / sqrt(s) random-walk drift
    ft_bias_walk_torque: float = Field(0.001, ge=0)
    ft_filter_hz: float = Field(100.0, gt=0)  # sensor's own low-pass
    joint_encoder_sigma: float = Field(0.0, ge=0)  # rad on reported joint positions
    vacuum_sigma_kpa: float = Field(0.1, ge=0)


class WorldConfig(_Strict):
    physics_hz: float = Field(240.0, ge=60, le=2000)
    gravity: float = -9.81
    solver_iterations: int = Field(50, ge=5, le=500)
    # how far apart two bodies' bounding boxes may be and still count as touching for contact
    # caching and sleeping (pybullet's default 0.02 m each, so 40 mm between two bodies); None
    # keeps pybullet's. Process-wide in Bullet: SimWorld sets it per world, restores it on close
    contact_breaking_threshold_m: float | None = Field(None, gt=0, le=0.1)
    floor_z: float = -0.75  # shop floor below the table top (world z = 0 is the table top)
    arm: ArmConfig = ArmConfig()
    limits: LimitsConfig = LimitsConfig()
    noise: NoiseConfig = NoiseConfig()
    # owned by sim_drivers.scene (built with build_scene(world, scene)); null = no scene at all
    # (an empty world: unit tests of the arm and tool devices, the planner's collision world)
    scene: Optional[dict] = Field(default_factory=dict)

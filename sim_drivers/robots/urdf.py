"""URDF generation from the chain specs (and an optional tool), written into sim_drivers/robots/.

Collision shapes are capsules along each link's segment (joint origin to the next joint origin);
inertias are those of a solid cylinder of the link's mass along that segment, which is plausible
for hollow cast links of that size and keeps the dynamics well conditioned.

Tools (appended after the flange, all on the same multibody so the F/T joint sees them):
- every tool starts with a fixed `ft_joint` (ATI Gamma-like body: 75.4 mm x 33.3 mm, 0.255 kg);
  pybullet's joint reaction force at that joint is the wrist F/T reading.
- suction: a tube to the cup, then a prismatic `cup_joint` along the tool axis (the bellows;
  its spring is applied by the arm controller each physics step; lower limit = bellows stroke,
  a hard stop), the cup and a massless `tcp` link at the cup lip.
- gripper: a Hand-E-like body with two prismatic fingers and a `tcp` link between the fingertips.
"""
from __future__ import annotations

import hashlib
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import HERE, ChainSpec, chain


@dataclass(frozen=True)
class SuctionToolGeometry:
    tube_length: float = 0.090  # m, F/T body to the cup base
    tube_radius: float = 0.015
    cup_radius: float = 0.020
    cup_height: float = 0.015
    cup_mass: float = 0.10
    bellows_stroke: float = 0.012  # m of travel before the hard stop
    kind: str = "suction"


@dataclass(frozen=True)
class GripperToolGeometry:
    body_length: float = 0.110  # Hand-E-like body, flange side to finger base
    body_mass: float = 0.86
    finger_length: float = 0.040
    stroke: float = 0.050  # total opening (each finger stroke / 2)
    finger_mass: float = 0.05
    finger_friction: float = 1.0
    kind: str = "gripper"


FT_RADIUS, FT_LENGTH, FT_MASS = 0.0377, 0.0333, 0.255


def _rot_z_to(v: np.ndarray) -> tuple[float, float, float]:
    """rpy of a rotation taking local +z to the direction v."""
    n = np.linalg.norm(v)
    if n < 1e-9:
        return (0.0, 0.0, 0.0)
    v = v / n
    pitch = math.atan2(math.hypot(v[0], v[1]), v[2])
    yaw = math.atan2(v[1], v[0])
    # R = Rz(yaw) Ry(pitch) maps z to v; as extrinsic xyz rpy that is (0, pitch, yaw)
    return (0.0, pitch, yaw)


def _f(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in v)


def _cyl_inertia(m: float, r: float, length: float) -> tuple[float, float, float]:
    ixx = m * (3 * r * r + length * length) / 12.0
    return ixx, ixx, 0.5 * m * r * r


def _link(name: str, mass: float, shape: str, rpy=(0, 0, 0), xyz=(0, 0, 0),
          inertia: tuple[float, float, float] | None = None, friction: float | None = None) -> str:
    if mass <= 0:  # frame-only link: tiny inertia so pybullet does not default it to 1 kg
        return (f'  <link name="{name}"><inertial><mass value="1e-4"/>'
                f'<inertia ixx="1e-9" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="1e-9"/></inertial></link>\n')
    ixx, iyy, izz = inertia or (1e-5, 1e-5, 1e-5)
    contact = (f'    <contact><lateral_friction value="{friction}"/></contact>\n'
               if friction is not None else "")
    return (f'  <link name="{name}">\n'
            f'    <inertial><origin xyz="{_f(xyz)}" rpy="{_f(rpy)}"/><mass value="{mass:.6g}"/>'
            f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/>'
            f'</inertial>\n'
            f'    <visual><origin xyz="{_f(xyz)}" rpy="{_f(rpy)}"/><geometry>{shape}</geometry></visual>\n'
            f'    <collision><origin xyz="{_f(xyz)}" rpy="{_f(rpy)}"/><geometry>{shape}</geometry></collision>\n'
            f'{contact}'
            f'  </link>\n')


def _joint(name: str, kind: str, parent: str, child: str, xyz=(0, 0, 0), rpy=(0, 0, 0),
           axis=(0, 0, 1), limits: tuple[float, float, float, float] | None = None) -> str:
    s = (f'  <joint name="{name}" type="{kind}">\n    <parent link="{parent}"/><child link="{child}"/>\n'
         f'    <origin xyz="{_f(xyz)}" rpy="{_f(rpy)}"/>\n')
    if kind != "fixed":
        s += f'    <axis xyz="{_f(axis)}"/>\n'
    if limits is not None:
        lo, hi, eff, vel = limits
        s += f'    <limit lower="{lo:.6g}" upper="{hi:.6g}" effort="{eff:.6g}" velocity="{vel:.6g}"/>\n'
        s += '    <dynamics damping="0" friction="0"/>\n'
    return s + "  </joint>\n"


def _segment_link(name: str, mass: float, radius: float, seg: np.ndarray) -> str:
    length = float(np.linalg.norm(seg))
    mid = seg / 2.0
    rpy = _rot_z_to(seg)
    body = max(length - 0.0, 1e-4)
    shape = (f'<capsule radius="{radius:.4g}" length="{body:.4g}"/>' if length > 1e-3
             else f'<sphere radius="{radius:.4g}"/>')
    return _link(name, mass, shape, rpy=rpy, xyz=mid, inertia=_cyl_inertia(mass, radius, length))


def arm_urdf(spec: ChainSpec) -> str:
    out = [f'<?xml version="1.0"?>\n<robot name="{spec.model}">\n']
    j0 = spec.joints[0]
    out.append(_segment_link("base_link", spec.base_mass, spec.base_radius,
                             np.asarray(j0.origin_xyz) * 0.9))
    parent = "base_link"
    for i, j in enumerate(spec.joints):
        nxt = spec.joints[i + 1].origin_xyz if i + 1 < len(spec.joints) else spec.flange_xyz
        child = f"link_{i + 1}"
        out.append(_segment_link(child, j.link_mass, j.link_radius, np.asarray(nxt, dtype=float)))
        out.append(_joint(j.name, "revolute", parent, child, j.origin_xyz, j.origin_rpy, j.axis,
                          (j.lower, j.upper, j.effort, j.max_velocity)))
        parent = child
    out.append(_link("flange", 0.0, ""))
    out.append(_joint("flange_joint", "fixed", parent, "flange", spec.flange_xyz, spec.flange_rpy))
    return "".join(out)


def _ft_part() -> str:
    shape = f'<cylinder radius="{FT_RADIUS}" length="{FT_LENGTH}"/>'
    return (_link("ft_sensor", FT_MASS, shape, xyz=(0, 0, FT_LENGTH / 2),
                  inertia=_cyl_inertia(FT_MASS, FT_RADIUS, FT_LENGTH))
            + _joint("ft_joint", "fixed", "flange", "ft_sensor"))


def suction_urdf(t: SuctionToolGeometry) -> str:
    tube = f'<cylinder radius="{t.tube_radius}" length="{t.tube_length}"/>'
    cup = f'<cylinder radius="{t.cup_radius}" length="{t.cup_height}"/>'
    s = _ft_part()
    s += _link("tool_body", 0.12, tube, xyz=(0, 0, t.tube_length / 2),
               inertia=_cyl_inertia(0.12, t.tube_radius, t.tube_length))
    s += _joint("tool_mount", "fixed", "ft_sensor", "tool_body", (0, 0, FT_LENGTH))
    s += _link("cup", t.cup_mass, cup, xyz=(0, 0, t.cup_height / 2),
               inertia=_cyl_inertia(t.cup_mass, t.cup_radius, t.cup_height), friction=0.9)
    s += _joint("cup_joint", "prismatic", "tool_body", "cup", (0, 0, t.tube_length),
                axis=(0, 0, 1), limits=(-t.bellows_stroke, 0.0, 1000.0, 1.0))
    s += _link("tcp", 0.0, "")
    s += _joint("tcp_joint", "fixed", "cup", "tcp", (0, 0, t.cup_height))
    return s


def suction_tcp_offset(t: SuctionToolGeometry) -> float:
    """Flange to the cup lip at rest (m)."""
    return FT_LENGTH + t.tube_length + t.cup_height


def gripper_urdf(t: GripperToolGeometry) -> str:
    body = '<box size="0.075 0.05 {:.4g}"/>'.format(t.body_length)
    finger = '<box size="0.02 0.008 {:.4g}"/>'.format(t.finger_length)
    half = t.stroke / 2
    s = _ft_part()
    s += _link("tool_body", t.body_mass, body, xyz=(0, 0, t.body_length / 2),
               inertia=(0.0012, 0.0012, 0.0006))
    s += _joint("tool_mount", "fixed", "ft_sensor", "tool_body", (0, 0, FT_LENGTH))
    for side, sign in (("left", 1.0), ("right", -1.0)):
        # finger joint position = half opening; the finger's inner face is at y = sign * q
        s += _link(f"finger_{side}", t.finger_mass, finger,
                   xyz=(0, sign * 0.004, t.finger_length / 2),
                   inertia=(1e-5, 1e-5, 1e-5), friction=t.finger_friction)
        s += _joint(f"finger_{side}_joint", "prismatic", "tool_body", f"finger_{side}",
                    (0, 0, t.body_length), axis=(0, sign, 0), limits=(0.0, half, 200.0, 0.15))
    s += _link("tcp", 0.0, "")
    s += _joint("tcp_joint", "fixed", "tool_body", "tcp", (0, 0, t.body_length + t.finger_length * 0.75))
    return s


def gripper_tcp_offset(t: GripperToolGeometry) -> float:
    return FT_LENGTH + t.body_length + t.finger_length * 0.75


def urdf_text(model: str, tool: SuctionToolGeometry | GripperToolGeometry | None = None) -> str:
    text = arm_urdf(chain(model))
    if isinstance(tool, SuctionToolGeometry):
        text += suction_urdf(tool)
    elif isinstance(tool, GripperToolGeometry):
        text += gripper_urdf(tool)
    elif tool is not None:
        raise TypeError(f"unknown tool geometry {tool!r}")
    return text + "</robot>\n"


def urdf_path(model: str, tool: SuctionToolGeometry | GripperToolGeometry | None = None) -> Path:
    """Path of the generated URDF for `model` (and tool), regenerated when its content changed."""
    text = urdf_text(model, tool)
    if tool is None:
        name = f"{model}.urdf"
    else:
        key = hashlib.sha1(repr(sorted(asdict(tool).items())).encode()).hexdigest()[:8]
        name = f"{model}_{tool.kind}_{key}.urdf"
    path = HERE / name
    if not path.exists() or path.read_text() != text:
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(text)
        os.replace(tmp, path)  # atomic: another process may be loading it
    return path

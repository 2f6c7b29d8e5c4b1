"""Simulated grasp tests of Fig. 5.11 in pybullet: FCSO fingers versus flat fingers.

Our own parallel-jaw rig: a palm body held by a fixed constraint (moved like a robot flange) with
two prismatic fingers driven by position motors whose force is capped at the grip force (a
Robotiq Hand-E grips with 20..185 N at up to 150 mm/s; we use its 20 N floor and 20 mm/s by
default, see `RigSpec`). Finger and part collision shapes are convex decompositions (p.vhacd) of
the meshes; the pads are therefore approximated by their VHACD hulls.

- Precision test: the part is placed rotated by -3..3 degrees about the vertical (plus a seeded
  +-1 mm placement error, as a part placed by hand), gripped top-down at the planned grasp and
  lifted; the spread of its final pose in the hand is the largest pairwise distance between the
  10 final positions [mm] and the largest pairwise rotation angle [deg].
- Stability test: grip, lift 10 cm, then push the part down with a force ramping to 30 N; the
  force when the part has slipped 2 mm in the hand is the holding force (30 N: no slip).
"""
from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet as pb
import trimesh
from scipy.spatial.transform import Rotation

from .fuse import clean_mesh
from .setops import box, to_manifold

CACHE = Path(os.environ.get("FCSO_CACHE", Path(tempfile.gettempdir()) / "fcso_vhacd"))
CACHE_VERSION = {"planes": "2"}  # bump when a decomposition changes: cached shapes are by content


def vhacd(mesh: trimesh.Trimesh, resolution: int = 200000, tag: str = "m") -> str:
    """Convex decomposition of a mesh (metres) with pybullet's VHACD; cached by content.

    VHACD's concavity threshold is absolute, so the mesh is decomposed in millimetres; load the
    result with meshScale 1e-3 (see `_mesh_shape`)."""
    CACHE.mkdir(parents=True, exist_ok=True)
    h = hashlib.sha1(np.round(mesh.vertices, 7).tobytes() + mesh.faces.tobytes()
                     + str(resolution).encode()).hexdigest()[:16]
    src, out = CACHE / f"{tag}_{h}.obj", CACHE / f"{tag}_{h}_vhacd.obj"
    if not out.exists():
        mm = mesh.copy()
        mm.apply_scale(1000.0)
        mm.export(str(src))
        cid = pb.connect(pb.DIRECT)
        try:
            pb.vhacd(str(src), str(out), str(CACHE / f"{tag}_{h}.log"), resolution=resolution,
                     physicsClientId=cid)
        finally:
            pb.disconnect(cid)
    return str(out)


def octree_pieces(mesh: trimesh.Trimesh, min_cell: float = 3.0e-3, max_dev: float = 0.1e-3,
                  max_pieces: int = 4000, fill_depth: float | None = None) -> list[np.ndarray]:
    """Our own approximate convex decomposition: split the solid (manifold3d) into octree cells
    until the convex hull of the part inside a cell deviates from it by at most `max_dev` on
    average over the cell's face ((V_hull - V_piece) / side^2), or the cell is `min_cell` small.
    Solid interior cells and flat faces are kept whole; curved concave walls are cut finely.
    Each piece's hull becomes one convex child of the collision compound.
    `fill_depth`: fill everything deeper than this below the bounding box's faces (internal
    cavities a finger can never touch), which keeps the compound small enough to simulate."""
    solid = _fill(mesh, fill_depth)
    lo, hi = np.asarray(mesh.bounds, float)
    out: list[np.ndarray] = []
    stack = [(lo - 1e-6, hi + 1e-6)]
    while stack:
        if len(out) > max_pieces:
            raise RuntimeError(f"octree decomposition needs more than {max_pieces} pieces")
        a, b = stack.pop()
        cut = solid ^ box(a, b)
        if cut.is_empty():
            continue
        side = float(np.max(b - a))
        comps = cut.decompose()  # a cell can hold separate bits: never hull across a gap
        ok = []
        for piece in comps:
            if piece.volume() < 1e-13:
                continue
            hull = piece.hull()
            # mean gap between hull and piece over the hull surface
            if (hull.volume() - piece.volume()) / hull.surface_area() <= max_dev \
                    or side <= min_cell:
                ok.append(hull)
            else:
                ok = None
                break
        if ok is not None:
            out += [np.asarray(h.to_mesh().vert_properties, float)[:, :3] for h in ok]
            continue
        m = (a + b) / 2
        for ix in range(2):
            for iy in range(2):
                for iz in range(2):
                    sel = np.array([ix, iy, iz])
                    stack.append((np.where(sel, m, a), np.where(sel, b, m)))
    return out


def _fill(mesh: trimesh.Trimesh, fill_depth: float | None):
    """The solid, with everything deeper than `fill_depth` below its bounding box's faces
    made solid (internal cavities that no finger can reach)."""
    solid = to_manifold(mesh)
    lo, hi = np.asarray(mesh.bounds, float)
    if fill_depth is not None and np.all(hi - lo > 2 * fill_depth):
        solid = solid + box(lo + fill_depth, hi - fill_depth)
    return solid


def _mesh_shape(mesh: trimesh.Trimesh, tag: str, cid: int, method: str = "planes",
                fill_depth: float | None = None) -> int:
    """A pybullet collision shape of the mesh: `planes` (exact convex pieces, design.convex),
    `octree` (octree hulls) or `vhacd`."""
    if method == "vhacd":
        return pb.createCollisionShape(pb.GEOM_MESH, fileName=vhacd(mesh, tag=tag),
                                       meshScale=[1e-3] * 3, physicsClientId=cid)
    key = hashlib.sha1(np.round(mesh.vertices, 7).tobytes() + mesh.faces.tobytes()
                       + str(fill_depth).encode()).hexdigest()
    path = CACHE / f"{tag}_{key[:16]}_{method}{CACHE_VERSION.get(method, '')}.obj"
    if not path.exists():
        CACHE.mkdir(parents=True, exist_ok=True)
        if method == "planes":
            from .convex import convex_pieces
            pieces = convex_pieces(_fill(mesh, fill_depth))
        elif method == "octree":
            pieces = octree_pieces(mesh, fill_depth=fill_depth)
        else:
            raise ValueError(f"unknown collision method {method!r} (planes, octree, vhacd)")
        lines, base = [], 1
        for k, v in enumerate(pieces):
            hull = trimesh.convex.convex_hull(v * 1000.0)
            lines.append(f"o piece{k}")
            lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in hull.vertices]
            lines += [f"f {a + base} {b + base} {c + base}" for a, b, c in hull.faces]
            base += len(hull.vertices)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text("\n".join(lines) + "\n")
        tmp.replace(path)  # two processes may build the same shape
    # pybullet turns every object of an OBJ into one convex hull of a compound shape
    return pb.createCollisionShape(pb.GEOM_MESH, fileName=str(path), meshScale=[1e-3] * 3,
                                   physicsClientId=cid)


@dataclass
class RigSpec:
    opening: float = 0.050       # Hand-E stroke [m]
    grip_force: float = 20.0     # [N] per finger (Hand-E range 20..185 N)
    close_speed: float = 0.020   # [m/s]
    mu: float = 0.3              # PA12 on PA12 (dry nylon pairs: ~0.2..0.4)
    mu_table: float = 0.4
    density: float = 1010.0      # PA12 [kg/m^3]
    dt: float = 1.0 / 960.0      # at 1/240 s the wedge contacts kept 0.25-1.5 mm of penetration
    gear_ratio: float = -1.0     # pybullet sign convention: -1 makes both slides close together
    palm_height: float = 0.070   # palm above the fingertips [m]
    margin: float = 1e-4         # collision margin of part and fingers [m]
    fill_depth: float | None = 6e-3  # part interior deeper than this is solid in the collision model
    collision: str = "planes"    # planes (exact convex pieces) | octree | vhacd
    finger_mass: float = 0.05    # finger body welded to each slide [kg]
    weld_force: float = 2000.0   # [N] of the finger-to-slide weld
    weld_erp: float = 0.8
    gear_erp: float = 0.2
    solver_iterations: int = 150  # 60 left 0.04-0.14 mm of penetration: 0.52 deg of spread
    engine: dict = field(default_factory=dict)  # more setPhysicsEngineParameter settings


@dataclass
class Plan:
    """A grasp to execute: part mesh in its resting pose (world, on z = 0), palm pose."""

    part: trimesh.Trimesh
    centre: np.ndarray           # gripper centre at the fingertips (world)
    axis: int                    # closing axis 0 = x, 1 = y
    fingers: dict                # side -> finger mesh in the finger frame
    fill_depth: float | None = None  # overrides RigSpec.fill_depth (the pads' reach + a margin)


class Sim:
    """One pybullet DIRECT world with the table, the part and the rig."""

    def __init__(self, plan: Plan, rig: RigSpec):
        self.rig, self.plan = rig, plan
        self.cid = pb.connect(pb.DIRECT)
        c = self.cid
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setPhysicsEngineParameter(fixedTimeStep=rig.dt, numSolverIterations=int(rig.solver_iterations),
                                     physicsClientId=c, **rig.engine)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
        self.table = pb.createMultiBody(0, plane, physicsClientId=c)
        pb.changeDynamics(self.table, -1, lateralFriction=rig.mu_table, physicsClientId=c)
        # part: body frame = world frame of its resting pose, COM as inertial frame
        part = plan.part
        fill = plan.fill_depth if plan.fill_depth is not None else rig.fill_depth
        col = _mesh_shape(part, "part", c, rig.collision, fill_depth=fill)
        self.com = np.asarray(part.center_mass)
        self.part_col = col
        self.part = pb.createMultiBody(rig.density * part.volume, col,
                                       baseInertialFramePosition=self.com.tolist(),
                                       physicsClientId=c)
        # pybullet gives mesh hulls a 1 mm collision margin; at fingerpad scale that hides the
        # 4 mm deep features, so it is set to 0.1 mm on the part and the fingers
        # Bullet multiplies the two bodies' friction coefficients: the part gets 1 so that
        # part-finger pairs have mu and part-table pairs mu_table (with mu on both, the pads
        # had 0.3 * 0.3 = 0.09, and the flat fingers slipped at 0.09 * 2 * 20 N = 3.6 N)
        pb.changeDynamics(self.part, -1, lateralFriction=1.0, collisionMargin=rig.margin,
                          physicsClientId=c)
        # rig
        pw = 0.03
        palm_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.05, pw / 2, 0.01],
                                           physicsClientId=c)
        link_pos, link_orn = [], []
        for side in (-1, 1):
            e_u = np.array([side, 0.0, 0.0])
            e_s = np.cross(e_u, [0, 0, 1.0])
            R = np.column_stack([e_s, e_u, [0, 0, 1.0]])
            link_pos.append([side * rig.opening / 2, 0, -rig.palm_height])
            link_orn.append(Rotation.from_matrix(R).as_quat().tolist())
        self.yaw = 0.0 if plan.axis == 0 else np.pi / 2
        self.palm_orn = pb.getQuaternionFromEuler([0, 0, self.yaw])
        inertial = [0, 0.003, 0.03]  # finger COM in the slide's frame
        self.gripper = pb.createMultiBody(
            0.5, palm_col, basePosition=[0, 0, 1.0], baseOrientation=self.palm_orn,
            linkMasses=[0.05, 0.05], linkCollisionShapeIndices=[-1, -1],
            linkVisualShapeIndices=[-1, -1], linkPositions=link_pos,
            linkOrientations=link_orn, linkInertialFramePositions=[inertial] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2, linkParentIndices=[0, 0],
            linkJointTypes=[pb.JOINT_PRISMATIC] * 2, linkJointAxis=[[0, -1, 0]] * 2,
            physicsClientId=c)
        for j in range(2):
            pb.changeDynamics(self.gripper, j, jointLowerLimit=0.0,
                              jointUpperLimit=rig.opening / 2, physicsClientId=c)
        # The fingers' collision shapes are separate bodies welded to the slides: pybullet
        # ignores collisionMargin on multibody links and keeps its 1 mm default there, which
        # swells every pad piece by 1 mm (measured with probe spheres) so that a carved pad
        # cannot seat. On a base body the margin can be set.
        self.fingers = []
        for j, side in enumerate((-1, 1)):
            col = _mesh_shape(plan.fingers[side], "finger", c, rig.collision)
            ls = pb.getLinkState(self.gripper, j, computeForwardKinematics=1, physicsClientId=c)
            body = pb.createMultiBody(rig.finger_mass, col, basePosition=ls[4],
                                      baseOrientation=ls[5], physicsClientId=c)
            pb.changeDynamics(body, -1, lateralFriction=rig.mu, collisionMargin=rig.margin,
                              physicsClientId=c)
            weld = pb.createConstraint(self.gripper, j, body, -1, pb.JOINT_FIXED, [0, 0, 0],
                                       [-x for x in inertial], [0, 0, 0], physicsClientId=c)
            pb.changeConstraint(weld, maxForce=rig.weld_force, erp=rig.weld_erp,
                                physicsClientId=c)
            for link in (-1, 0, 1):
                pb.setCollisionFilterPair(self.gripper, body, link, -1, 0, physicsClientId=c)
            self.fingers.append(body)
        pb.setCollisionFilterPair(self.fingers[0], self.fingers[1], -1, -1, 0, physicsClientId=c)
        pb.setCollisionFilterPair(self.gripper, self.gripper, 0, 1, 0, physicsClientId=c)
        # the Hand-E's fingers are synchronised (rack and pinion): couple the two slides
        gear = pb.createConstraint(self.gripper, 0, self.gripper, 1, pb.JOINT_GEAR, [0, 1, 0],
                                   [0, 0, 0], [0, 0, 0], physicsClientId=c)
        pb.changeConstraint(gear, gearRatio=rig.gear_ratio, maxForce=2000, erp=rig.gear_erp,
                            physicsClientId=c)
        self.cons = pb.createConstraint(self.gripper, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0],
                                        [0, 0, 0], [0, 0, 1.0], childFrameOrientation=self.palm_orn,
                                        physicsClientId=c)
        self.target = 0.0  # finger closure [m]
        self._motors(0.0)

    def closure(self) -> tuple[float, float]:
        """The two fingers' closing travel [m]."""
        return tuple(pb.getJointState(self.gripper, j, physicsClientId=self.cid)[0]
                     for j in range(2))

    def set_closure(self, q: float) -> None:
        """Put both slides at closure q [m] and the finger bodies on them (static checks)."""
        for j, body in enumerate(self.fingers):
            pb.resetJointState(self.gripper, j, q, physicsClientId=self.cid)
            ls = pb.getLinkState(self.gripper, j, computeForwardKinematics=1,
                                 physicsClientId=self.cid)
            pb.resetBasePositionAndOrientation(body, ls[4], ls[5], physicsClientId=self.cid)

    def finger_gap(self, dist: float = 0.01) -> float:
        """The smallest signed distance [m] between the part and the fingers (< 0: overlap)."""
        pb.performCollisionDetection(physicsClientId=self.cid)
        d = [c[8] for f in self.fingers
             for c in pb.getClosestPoints(self.part, f, dist, physicsClientId=self.cid)]
        return min(d) if d else dist

    def close(self) -> None:
        pb.disconnect(self.cid)

    def _motors(self, q: float) -> None:
        pb.setJointMotorControlArray(self.gripper, [0, 1], pb.POSITION_CONTROL,
                                     targetPositions=[q, q],
                                     forces=[self.rig.grip_force] * 2,
                                     positionGains=[0.3, 0.3],
                                     physicsClientId=self.cid)

    def palm_at(self, p: np.ndarray) -> None:
        pb.changeConstraint(self.cons, (np.asarray(p) + [0, 0, self.rig.palm_height]).tolist(),
                            self.palm_orn, maxForce=5000, physicsClientId=self.cid)

    def step(self, n: int = 1, push: float = 0.0) -> None:
        for _ in range(n):
            if push:
                pos, _ = pb.getBasePositionAndOrientation(self.part, physicsClientId=self.cid)
                pb.applyExternalForce(self.part, -1, [0, 0, -push], pos, pb.WORLD_FRAME,
                                      physicsClientId=self.cid)
            pb.stepSimulation(physicsClientId=self.cid)

    def move(self, a: np.ndarray, b: np.ndarray, duration: float, push: float = 0.0) -> None:
        n = max(1, int(duration / self.rig.dt))
        for k in range(1, n + 1):
            self.palm_at(a + (b - a) * k / n)
            self.step(1, push)

    def place_part(self, yaw_deg: float, offset: np.ndarray) -> None:
        """Rest the part in its planned pose, rotated about its centre and shifted."""
        c = self.plan.part.bounds.mean(axis=0)
        c[2] = 0
        R = Rotation.from_euler("z", yaw_deg, degrees=True)
        pos = c + offset - R.apply(c)  # rotate the body frame about the part's centre
        # pybullet places a body by its inertial frame (the COM), not by its body frame: an
        # uncorrected reset put the cube 15 mm into the table, and the solver's pop-out left it
        # at a random pose before every grasp
        pb.resetBasePositionAndOrientation(self.part, (pos + R.apply(self.com)).tolist(),
                                           R.as_quat().tolist(), physicsClientId=self.cid)
        pb.resetBaseVelocity(self.part, [0, 0, 0], [0, 0, 0], physicsClientId=self.cid)

    def part_pose(self) -> tuple[np.ndarray, Rotation]:
        """The part's body frame (its resting-pose mesh frame) in the world."""
        pp, po = pb.getBasePositionAndOrientation(self.part, physicsClientId=self.cid)
        R = Rotation.from_quat(po)
        return np.asarray(pp) - R.apply(self.com), R  # pybullet reports the COM frame

    def part_in_palm(self) -> tuple[np.ndarray, Rotation]:
        """The part's body frame in the palm frame."""
        pp, R = self.part_pose()
        gp, go = pb.getBasePositionAndOrientation(self.gripper, physicsClientId=self.cid)
        Rg = Rotation.from_quat(go)
        return Rg.inv().apply(pp - gp), Rg.inv() * R

    def grasp(self, lift: float) -> bool:
        """Descend open, close with the grip force, lift; True if the part came up."""
        g = self.plan.centre
        above = g + [0, 0, 0.06]
        self.palm_at(above)
        self.step(int(0.3 / self.rig.dt))
        self.move(above, g, 0.6)
        self.step(int(0.1 / self.rig.dt))
        # close at the Hand-E speed until the motors stall on the part
        q, n = 0.0, int((self.rig.opening / 2) / self.rig.close_speed / self.rig.dt)
        for _ in range(n):
            q = min(self.rig.opening / 2, q + self.rig.close_speed * self.rig.dt)
            self._motors(q)
            self.step()
        self._motors(self.rig.opening / 2)
        self.step(int(0.4 / self.rig.dt))
        self.move(g, g + [0, 0, lift], 1.0)
        self.step(int(0.4 / self.rig.dt))
        z = pb.getBasePositionAndOrientation(self.part, physicsClientId=self.cid)[0][2]
        return z > lift * 0.8


def _spread(positions: list[np.ndarray], rotations: list[Rotation]) -> tuple[float, float]:
    P = np.asarray(positions)
    dmax = max(np.linalg.norm(P[i] - P[j]) for i in range(len(P)) for j in range(len(P)))
    amax = max((rotations[i].inv() * rotations[j]).magnitude()
               for i in range(len(P)) for j in range(len(P)))
    return float(dmax * 1000), float(np.degrees(amax))


@dataclass
class PrecisionResult:
    spread_mm: float
    spread_deg: float
    held: int
    trials: int
    final_positions_mm: list = field(default_factory=list)
    asymmetry_mm: list = field(default_factory=list)  # (q0 - q1) / 2 of each grasp: off-centre
    final_rotvecs_deg: list = field(default_factory=list)  # in-palm rotation vectors


def precision_test(plan: Plan, rig: RigSpec = RigSpec(), n: int = 10, max_deg: float = 3.0,
                   offset_mm: float = 1.0, seed: int = 0, lift: float = 0.05) -> PrecisionResult:
    """Fig. 5.11A: n grasps with the part rotated over [-max_deg, max_deg]."""
    rng = np.random.default_rng(seed)
    offs = rng.uniform(-offset_mm, offset_mm, size=(n, 2)) * 1e-3
    pos, rot, held, asym = [], [], 0, []
    sim = Sim(plan, rig)
    try:
        for k, yaw in enumerate(np.linspace(-max_deg, max_deg, n)):
            sim.close()
            sim = Sim(plan, rig)
            sim.place_part(float(yaw), np.array([offs[k, 0], offs[k, 1], 0.0]))
            sim.step(int(0.2 / rig.dt))
            ok = sim.grasp(lift)
            held += ok
            p, r = sim.part_in_palm()
            q0, q1 = sim.closure()
            asym.append(round((q0 - q1) / 2 * 1000, 3))
            pos.append(p)
            rot.append(r)
    finally:
        sim.close()
    mm, deg = _spread(pos, rot)
    return PrecisionResult(mm, deg, held, n, [list(np.round(np.asarray(p) * 1000, 3)) for p in pos],
                           asym, [list(np.round(r.as_rotvec(degrees=True), 3)) for r in rot])


@dataclass
class StabilityResult:
    holding_force_n: float       # mean over readings (max_force when it never slipped)
    readings_n: list
    slipped: list


def stability_test(plan: Plan, rig: RigSpec = RigSpec(), max_force: float = 30.0,
                   ramp_s: float = 3.0, slip_mm: float = 2.0, yaws=(-3.0, 0.0, 3.0),
                   lift: float = 0.10) -> StabilityResult:
    """Fig. 5.11B: grip, lift 10 cm, push down with a force ramping to max_force."""
    readings, slipped = [], []
    for yaw in yaws:
        sim = Sim(plan, rig)
        try:
            sim.place_part(yaw, np.zeros(3))
            sim.step(int(0.2 / rig.dt))
            if not sim.grasp(lift):
                readings.append(0.0)
                slipped.append(True)
                continue
            p0, _ = sim.part_in_palm()
            n = int(ramp_s / rig.dt)
            force, slip = max_force, False
            for k in range(1, n + 1):
                f = max_force * k / n
                sim.step(1, push=f)
                p, _ = sim.part_in_palm()
                if np.linalg.norm(p - p0) > slip_mm * 1e-3:
                    force, slip = f, True
                    break
            readings.append(float(force))
            slipped.append(slip)
        finally:
            sim.close()
    return StabilityResult(float(np.mean(readings)), readings, slipped)


def flat_pad_finger(finger: trimesh.Trimesh, L: float, W: float, T: float, D: float):
    """The flat-finger baseline: the same finger with a flat pad T - D thick."""
    from .fuse import fuse
    pad = box(np.array([-L / 2, -(T - D), 0.0]), np.array([L / 2, 0.0, W]))
    return clean_mesh(fuse(pad, finger, L, W))


def plan_from_result(res, pose: int = 0, flat: bool = False) -> Plan:
    """The planned grasp of pose `pose` of a pipeline Result, with FCSO or flat fingers."""
    from .parts import MM, flat_finger
    pr = res.poses[pose]
    pair = pr.kept[res.best.choice[pose]]
    st = res.cfg.sample
    g = res.cfg.gripper
    if flat:
        base = flat_finger(g.finger_width_mm, g.finger_thickness_mm, g.finger_length_mm)
        f = flat_pad_finger(base, st.length_mm * MM, st.width_mm * MM, st.thickness_mm * MM,
                            st.penetration_mm * MM)
        fingers = {-1: f, 1: f}
    else:
        fingers = {s: clean_mesh(res.fingers[s]) for s in (-1, 1)}
    # no pad feature stands more than D proud of the pad's base, so nothing deeper than D below
    # the part's faces can be touched; 0.5 mm more covers the -3..3 degree yaw of the tests
    return Plan(pr.pose.mesh, pair.center_world, pair.axis, fingers,
                fill_depth=(st.penetration_mm + 0.5) * MM)

"""Collision model of the cell for planning, in a pybullet DIRECT client of its own.

Built from the cell config's `world:` section (arm model, base, tool, scene stations), it holds the
same geometry the simulated world builds (sim_drivers/stations.py through `build_stations`) but no
physics, no parts in bins and no controllers, so the same model serves the simulated and the real
cell. The arm's collision shapes are grown by the clearance margin (exact for its capsules), so a
query is one `resetJointStatesMultiDof` + one `performCollisionDetection` and any penetration of
the grown shapes is a pair closer than the margin (arm-arm pairs: closer than twice the margin).
pybullet's closest-point queries per pair gave the same answers but cost ~8x more per check, and
its contact reporting misses positive distances below the breaking threshold, hence the growing:

    model = CollisionModel.from_cell_config(cfg)     # or CollisionModel(world_dict)
    hit = model.check(q)                             # None, or a Contact naming the two bodies
    model.attach_box("part-3", (0.125, 0.046, 0.01)) # held part rides on the TCP
    model.detach()

What is checked:
- every arm link (capsules of the generated URDF) and the tool (F/T body, tube, cup) against every
  station body (table, bins, brush rack, flipper, shadow boxes); the base link is mounted on the
  table, so that one pair is skipped;
- self-collision between arm link groups, except those at most two joints apart (links that touch
  through a joint by construction, and link 4 vs the tool across the J5 wrist, whose capsules meet
  at J5 angles the real wrist reaches) and pairs already within the margin at the home pose;
- a held part (attached on pick, detached on release) against the stations and the arm links other
  than the tool it is held by.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import pybullet as p

from sim_drivers.robots import Kinematics, chain, transform

TOOL_LINKS = ("flange", "ft_sensor", "tool_body", "cup", "tcp", "finger_left", "finger_right")


@dataclass(frozen=True)
class Contact:
    """Closest pair within the margin: which bodies, and the signed distance (m, < 0 = overlap)."""

    a: str
    b: str
    distance: float

    def __str__(self) -> str:
        return f"{self.a} vs {self.b}"


class CollisionModel:
    """Arm + tool + stations (+ held part) in its own pybullet DIRECT client."""

    def __init__(self, world: Any, margin: float = 0.01, stations: Sequence[str] | None = None):
        from sim_drivers.scene import SceneConfig, build_stations
        from sim_drivers.world import tool_geometry
        from sim_drivers.robots.urdf import (SuctionToolGeometry, gripper_tcp_offset,
                                             suction_tcp_offset, urdf_text)
        from sim_drivers.world_config import WorldConfig

        cfg = world if isinstance(world, WorldConfig) else WorldConfig.model_validate(world or {})
        self.config = cfg
        self.margin = float(margin)
        self.client = p.connect(p.DIRECT)
        cid = self.client
        arm = cfg.arm
        self.model = arm.model
        self.spec = chain(arm.model)
        geom = tool_geometry(arm.tool)
        offset = (suction_tcp_offset(geom) if isinstance(geom, SuctionToolGeometry)
                  else gripper_tcp_offset(geom))
        base_rpy = [math.radians(a) for a in arm.base.rpy_deg]
        self.kinematics = Kinematics(arm.model, tool=transform((0.0, 0.0, offset)),
                                     base=transform(arm.base.position, base_rpy))
        self.home = (np.radians(arm.home_deg) if arm.home_deg is not None
                     else np.asarray(self.spec.home, float))
        self._urdf = _inflated_urdf(urdf_text(arm.model, geom), self.margin)
        self.arm = p.loadURDF(self._urdf, basePosition=arm.base.position,
                              baseOrientation=p.getQuaternionFromEuler(base_rpy),
                              useFixedBase=True, flags=p.URDF_USE_SELF_COLLISION,
                              physicsClientId=cid)
        self.link_names: dict[int, str] = {-1: "base_link"}
        joint_ids: dict[str, int] = {}
        for j in range(p.getNumJoints(self.arm, physicsClientId=cid)):
            info = p.getJointInfo(self.arm, j, physicsClientId=cid)
            joint_ids[info[1].decode()] = j
            self.link_names[j] = info[12].decode()
        self.joints = [joint_ids[j.name] for j in self.spec.joints]
        self.tcp_link = next(i for i, n in self.link_names.items() if n == "tcp")
        self.tool_links = {i for i, n in self.link_names.items() if n in TOOL_LINKS}
        # stations: exactly what the simulated world builds from the same `scene:` section
        scene = cfg.scene or {}
        scene_cfg = SceneConfig.model_validate(scene) if scene else SceneConfig(layout="empty")
        infos = build_stations(cid, scene_cfg)
        self.obstacles: dict[int, str] = {}
        for name, info in infos.items():
            if stations is not None and name not in stations:
                for b in info.bodies:
                    p.removeBody(b, physicsClientId=cid)
                continue
            for b in info.bodies:
                if p.getNumJoints(b, physicsClientId=cid) == 0 and _has_collision(cid, b):
                    self.obstacles[b] = name
        self.stations = {n: i for n, i in infos.items() if stations is None or n in stations}
        for body, name in self.obstacles.items():
            if name == "table":  # the base is mounted on the table
                p.setCollisionFilterPair(self.arm, body, -1, -1, 0, physicsClientId=cid)
        self.allowed: set[frozenset[str]] = set()  # pairs allowed to touch (held part on its support)
        self._slack = 0.0  # > 0: clearances down to margin - slack pass (reduced_margin)
        # the cell's safety workspace (min, max corners, world m): the safety layer refuses a
        # trajectory whose TCP leaves it, so a plan must stay inside (set by the planner service)
        self.workspace: tuple[np.ndarray, np.ndarray] | None = None
        self.held: int | None = None
        self.held_name = ""
        self.held_T = np.eye(4)
        self._self_pairs = self._self_collision_pairs()
        self.checks = 0  # number of configurations checked (for benches)

    @classmethod
    def from_cell_config(cls, cfg: Any, margin: float | None = None) -> "CollisionModel":
        """From a validated CellConfig (its `world:` and optional `planning:` sections)."""
        planning = getattr(cfg, "planning", None) or {}
        m = margin if margin is not None else float(planning.get("margin_m", 0.01))
        return cls(getattr(cfg, "world", None) or {}, margin=m)

    # --- set-up -------------------------------------------------------------------------------
    def _group(self, link: int) -> int:
        """Rigid group of a link: the tool and the flange ride on the last arm link."""
        last = self.joints[-1]
        return last if link in self.tool_links or link > last else link

    def _self_collision_pairs(self) -> list[tuple[int, int]]:
        links = [-1] + list(range(p.getNumJoints(self.arm, physicsClientId=self.client)))
        links = [l for l in links if _has_collision(self.client, self.arm, l)]
        order = [-1] + self.joints
        rank = {g: i for i, g in enumerate(order)}
        self.set_joints(self.home)
        pairs = []
        for i, a in enumerate(links):
            for b in links[i + 1:]:
                ga, gb = self._group(a), self._group(b)
                if ga == gb or abs(rank[ga] - rank[gb]) <= 2:
                    # same rigid body, joined by a joint, or across the wrist (link 4 and the
                    # tool sit 70 mm either side of J5: the capsule model makes them meet at
                    # J5 angles the real wrist reaches; J5's own limits keep them apart)
                    continue
                if p.getClosestPoints(self.arm, self.arm, 0.0, linkIndexA=a, linkIndexB=b,
                                      physicsClientId=self.client):
                    continue  # overlapping by construction of the capsule model (see docstring)
                pairs.append((a, b))
        enabled = set(pairs)
        for i, a in enumerate(links):
            for b in links[i + 1:]:
                if (a, b) not in enabled:
                    p.setCollisionFilterPair(self.arm, self.arm, a, b, 0, physicsClientId=self.client)
        return pairs

    # --- held part ----------------------------------------------------------------------------
    def attach_box(self, name: str, half_extents: Sequence[float],
                   tcp_T_part: np.ndarray | None = None) -> None:
        """Attach a box-shaped held part to the TCP. Default: centred under the cup, its top face
        on the cup lip (the part hangs below the TCP along the tool's +z)."""
        self.detach()
        h = [float(v) + self.margin for v in half_extents]  # inflated like the arm
        T = np.eye(4) if tcp_T_part is None else np.asarray(tcp_T_part, float)
        if tcp_T_part is None:
            T = transform((0.0, 0.0, h[2] - self.margin + 0.001))
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=h, physicsClientId=self.client)
        # mass > 0: bullet never tests static-static pairs (nothing is ever stepped here)
        self.held = p.createMultiBody(0.1, shape, -1, physicsClientId=self.client)
        self._held_filters()
        self.held_name, self.held_T = name, T
        self._held_pos, self._held_quat = T[:3, 3].tolist(), _quat(T[:3, :3])

    def _held_filters(self) -> None:

        for link in self.link_names:
            if link in self.tool_links or self._group(link) == self.joints[-1]:
                p.setCollisionFilterPair(self.held, self.arm, -1, link, 0, physicsClientId=self.client)

    def detach(self) -> None:
        if self.held is not None:
            p.removeBody(self.held, physicsClientId=self.client)
        self.held, self.held_name = None, ""

    # --- queries ------------------------------------------------------------------------------
    def set_joints(self, q: Sequence[float]) -> None:
        p.resetJointStatesMultiDof(self.arm, self.joints, [[float(v)] for v in q],
                                   physicsClientId=self.client)
        if self.held is not None:
            # TCP pose from pybullet's own FK of the same chain (one call; numpy FK is ~10x slower)
            ls = p.getLinkState(self.arm, self.tcp_link, computeForwardKinematics=True,
                                physicsClientId=self.client)
            pos, quat = p.multiplyTransforms(ls[4], ls[5], self._held_pos, self._held_quat)
            p.resetBasePositionAndOrientation(self.held, pos, quat, physicsClientId=self.client)

    def check(self, q: Sequence[float]) -> Contact | None:
        """Closest pair within the clearance margin at configuration q, or None when q is clear."""
        self.checks += 1
        cid = self.client
        self.set_joints(q)
        if self.workspace is not None:
            tcp = np.asarray(p.getLinkState(self.arm, self.tcp_link, computeForwardKinematics=True,
                                            physicsClientId=cid)[4])
            lo, hi = self.workspace
            out = float(max(np.max(lo - tcp), np.max(tcp - hi)))
            if out > 0.0:
                return Contact("tcp", "the safety workspace boundary", -out)
        p.performCollisionDetection(physicsClientId=cid)
        best = None
        slack = self._slack
        for c in p.getContactPoints(physicsClientId=cid):
            limit = 0.0
            if slack:
                limit = -slack * (2 if (c[1] in (self.arm, self.held) and c[2] in (self.arm, self.held)) else 1)
            if c[8] < limit and (best is None or c[8] < best[8]):
                if self.allowed and frozenset((self._name(c[1], c[3]), self._name(c[2], c[4]))) in self.allowed:
                    continue
                best = c
        if best is None:
            return None
        # both sides inflated (arm-arm, arm-held part): the margin counts twice
        both = best[1] in (self.arm, self.held) and best[2] in (self.arm, self.held)
        distance = float(best[8]) + self.margin * (2 if both else 1)
        return Contact(self._name(best[1], best[3]), self._name(best[2], best[4]), distance)

    @contextlib.contextmanager
    def reduced_margin(self, margin: float):
        """Within this block a clearance of `margin` (< the model's) is enough: for the slow
        straight approach and retreat lines at a station, where a pick point 9 mm from a tray
        wall is reachable although the free moves keep 10 mm."""
        saved = self._slack
        self._slack = max(0.0, self.margin - float(margin))
        try:
            yield self
        finally:
            self._slack = saved

    def _name(self, body: int, link: int) -> str:
        if body == self.arm:
            return self.link_names.get(link, f"link {link}")
        if body == self.held:
            return f"held part {self.held_name}"
        return self.obstacles.get(body, f"body {body}")

    def is_valid(self, q: Sequence[float]) -> bool:
        return self.check(q) is None

    def segment_clear(self, q0: Sequence[float], q1: Sequence[float], resolution: float
                      ) -> tuple[bool, Contact | None, float]:
        """Check the straight joint segment q0 -> q1 every `resolution` rad (largest joint step);
        returns (clear, first contact, fraction where it was found). The end point is included,
        the start point is not (it was checked as the previous segment's end)."""
        a, b = np.asarray(q0, float), np.asarray(q1, float)
        n = max(1, int(math.ceil(float(np.max(np.abs(b - a))) / resolution)))
        for k in range(1, n + 1):
            s = k / n
            hit = self.check(a + s * (b - a))
            if hit is not None:
                return False, hit, s
        return True, None, 1.0

    def close(self) -> None:
        import os

        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None
        if os.path.exists(self._urdf):
            os.unlink(self._urdf)

    def __del__(self) -> None:  # pragma: no cover - best effort at interpreter exit
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass


def _inflated_urdf(text: str, margin: float) -> str:
    """The arm's URDF with every collision shape grown by `margin` (capsules and spheres exactly:
    a capsule grown by r is the set of points within r of it; boxes and cylinders slightly more
    at their edges, which is on the safe side). Written to a temporary file for loadURDF."""
    import re
    import tempfile

    def grow(m: "re.Match[str]") -> str:
        return f'{m.group(1)}"{float(m.group(2)) + margin:.6g}"'

    def grow_len(m: "re.Match[str]") -> str:
        return f'{m.group(1)}"{float(m.group(2)) + 2 * margin:.6g}"'

    def grow_box(m: "re.Match[str]") -> str:
        vals = " ".join(f"{float(v) + 2 * margin:.6g}" for v in m.group(1).split())
        return f'<box size="{vals}"'

    text = re.sub(r'(<(?:capsule|cylinder|sphere) radius=)"([0-9.eE+-]+)"', grow, text)
    text = re.sub(r'(<cylinder radius="[0-9.eE+-]+" length=)"([0-9.eE+-]+)"', grow_len, text)
    text = re.sub(r'<box size="([0-9.eE+ -]+)"', grow_box, text)
    f = tempfile.NamedTemporaryFile("w", suffix=".urdf", prefix="planning_", delete=False)
    with f:
        f.write(text)
    return f.name


def _has_collision(client: int, body: int, link: int = -1) -> bool:
    return bool(p.getCollisionShapeData(body, link, physicsClientId=client))


def _quat(R: np.ndarray) -> list[float]:
    """Rotation matrix -> quaternion (x, y, z, w) like pybullet (Shepperd's method; scipy's
    Rotation costs ~50 us per call, which a collision check cannot afford)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    i = int(np.argmax([R[0, 0], R[1, 1], R[2, 2]]))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * math.sqrt(max(1e-12, 1.0 + R[i, i] - R[j, j] - R[k, k]))
    q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
    q[i] = 0.25 * s
    q[j] = (R[j, i] + R[i, j]) / s
    q[k] = (R[k, i] + R[i, k]) / s
    return q

"""Suction-cup physics: seal check by ray casts, vacuum level dynamics, attach/drop of a part.

Per physics step (a world controller):
1. Seal check: rays along the cup axis from just inside the lip over the cup footprint
   (centre + rings, area-weighted). The cup seals on a body when
   - the rays covering at least `min_coverage` of the footprint hit that same body with a
     surface normal within `normal_tolerance_deg` of the cup axis (a hit on a steeper facet is
     a leak at that point; the aligned share also scales the seal quality),
   - the hit points deviate from their best-fit plane by at most `flatness_mm` (lip compliance)
     and that plane is within `normal_tolerance_deg` of the cup face,
   - that plane is within `attach_distance_mm` of the lip where it comes nearest (the lip
     touches it; the bellows turns the lip onto the plane, within the tolerance).
   A tilted, curved, too small or too distant surface leaks.
2. Vacuum level: first order toward `supply_kpa * quality` when sealed (quality drops with
   flatness residual), toward `open_leak_kpa` when leaking, toward 0 when the relay is off;
   rise and fall time constants differ. The relay switches `relay_latency_s` after the command.
3. Hold: when sealed on a dynamic body and the holding force exceeds the part's weight, the part
   is attached by a fixed constraint at its current relative pose. Each step the constraint's
   reaction gives the load on the cup (weight incl. powder, brushing friction, inertia, tilt
   moment); the equivalent axial load F_n + F_t / mu + M / (r / 2) is compared to the holding
   force F = level * area * efficiency. A load above F for `overload_time_s` breaks the seal:
   the constraint is removed and the part falls by physics.
   A held part's contacts carry no rolling or spinning friction (restored on release). The scene
   gives parts a little of both (0.0005 / 0.001) so that they settle instead of creeping on a
   table or in a pile; on a part the cup moves they stand for torques of a few mN m (6 N on the
   bristles) against the cup's ~0.3 N m peel limit, while their constraint rows on every contact
   of the held part (bristles, cup) cost ~37 % of the physics of the decaking job (measured:
   14.9 -> 9.3 s on the 3-part job).

Ground truth (which body is held) is on the world (`world.attached`, `SuctionCup.held`), never
in the device interface. Faults read from world.faults: `seal_loss` (True: the cup leaks),
`vacuum_supply_kpa` (a weaker pump), `vacuum_stuck` (the level reading freezes), `part_slip`
((dx, dy, dz) m: the held part slips out of the cup by that offset; consumed once).
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np
import pybullet as p

from .world_config import SuctionTool


class SuctionCup:
    def __init__(self, world, tool: SuctionTool):
        self.world = world
        self.tool = tool
        self.cfg = tool.vacuum
        self.radius = tool.cup_diameter_mm / 2000.0
        self.area = math.pi * self.radius ** 2
        self._tan_tol = math.tan(math.radians(self.cfg.normal_tolerance_deg))
        self.relay = False  # effective relay state
        self._pending: deque[tuple[float, bool]] = deque()
        self.level = 0.0  # kPa below ambient (true)
        self.history: deque[tuple[float, float]] = deque(maxlen=max(2, int(
            (self.cfg.switch_latency_s + 0.1) * world.physics_hz)))
        self.held: int | None = None
        self.constraint: int | None = None
        self._held_friction: tuple[float, float] | None = None   # the held part's own, restored
        self.overload_for = 0.0
        self.last_load = 0.0
        self.sealed = False
        self.seal_body: int | None = None
        self.quality = 0.0
        self.drops = 0
        self.rng = world.child_rng("vacuum")
        self._rays = self._footprint()
        self._xy = np.array([(x, y, 0.0) for x, y, _ in self._rays])
        self._w = np.array([wt for _, _, wt in self._rays])
        self._w_total = float(self._w.sum())
        # the seal geometry is re-checked at a sensor-like rate, not every physics step: a free
        # cup at `seal_check_hz`, a cup holding a part (fixed to it) 5x less often
        self._check_every = max(1, int(round(world.physics_hz / self.cfg.seal_check_hz)))
        self._count = 0
        world.add_controller(self._step)
        world.suction_cup = self      # the simulated operator's hands take a part off the cup

    # --- geometry -----------------------------------------------------------------------------
    def _footprint(self) -> list[tuple[float, float, float]]:
        """(x, y, weight) in the cup frame: centre plus rings; weights are annular areas."""
        rings = [(0.0, 1), (0.45, 6), (0.75, 10), (0.95, 14)]
        edges = [0.0, 0.25, 0.6, 0.85, 1.0]
        pts = []
        for k, (rr, n) in enumerate(rings):
            w = (edges[k + 1] ** 2 - edges[k] ** 2) / n
            for i in range(n):
                a = 2 * math.pi * i / n + (0.3 * k)
                pts.append((rr * self.radius * math.cos(a), rr * self.radius * math.sin(a), w))
        return pts

    def check_seal(self) -> tuple[int | None, float, dict]:
        """(body it seals on or None, seal quality 0..1, diagnostics)."""
        w = self.world
        T = w.link_pose(w.tool_link)  # the cup lip, bellows compression included
        R, o = T[:3, :3], T[:3, 3]
        n = R[:, 2]
        # far enough for the far side of a plane tilted by the tolerance (the near side touching)
        reach = (self.cfg.attach_distance_mm / 1000.0 + self.cfg.flatness_mm / 1000.0
                 + self.radius * self._tan_tol)
        back = 0.003  # start inside the cup: rays ignore the shape they start in
        starts = o + self._xy @ R.T - back * n
        ends = starts + (back + reach) * n
        hits = list(p.rayTestBatch(starts.tolist(), ends.tolist(), physicsClientId=w.client))
        # a ray may still report the cup itself (e.g. exactly on its axis): recast past it
        again = [i for i, h in enumerate(hits) if h[0] == w.arm_body]
        if again:
            s2 = (starts[again] + (back - 2e-4) * n).tolist()
            for i, h in zip(again, p.rayTestBatch(s2, ends[again].tolist(), physicsClientId=w.client)):
                hits[i] = h
        still = [i for i in again if hits[i][0] == w.arm_body]
        if still:
            # the centre ray starts inside the cup's own shape and meets it again from the lip:
            # take the nearest hit that is not the arm (pybullet's reportHitNumber lists a ray's
            # hits in no set order, so the first three are compared); without this the centre's
            # 6 % of the footprint counted as a miss on every pick
            s3, e3 = starts[still].tolist(), ends[still].tolist()
            later = [p.rayTestBatch(s3, e3, reportHitNumber=k, physicsClientId=w.client) for k in (0, 1, 2)]
            for j, i in enumerate(still):
                found = [c[j] for c in later if c[j][0] >= 0 and c[j][0] != w.arm_body]
                if found:
                    hits[i] = min(found, key=lambda h: h[2])
        weights = self._w
        bodies = np.fromiter((h[0] for h in hits), dtype=int, count=len(hits))
        valid = (bodies >= 0) & (bodies != w.arm_body)
        diag: dict = {"coverage": 0.0}
        if not valid.any():
            return None, 0.0, diag
        cand = set(bodies[valid].tolist())
        body = max(cand, key=lambda c: weights[bodies == c].sum()) if len(cand) > 1 else cand.pop()
        on = bodies == body
        coverage = float(weights[on].sum() / self._w_total)
        diag["coverage"] = coverage
        idx = np.nonzero(on)[0]
        pts = np.array([hits[i][3] for i in idx])
        normals = np.array([hits[i][4] for i in idx])
        cos_tol = math.cos(math.radians(self.cfg.normal_tolerance_deg))
        align = normals @ (-n)
        diag["min_alignment_deg"] = float(math.degrees(math.acos(min(1.0, max(-1.0, align.min())))))
        local = (pts - o) @ R  # cup coordinates; z = distance from the lip along the axis
        diag["distance_mm"] = float(local[:, 2].mean() * 1000)
        near = float("inf")   # the plane's distance from the lip where it comes nearest
        if len(local) >= 3:  # best-fit plane z = a x + b y + c (normal equations, 3x3)
            A = np.column_stack([local[:, 0], local[:, 1], np.ones(len(local))])
            AtA = A.T @ A
            if abs(np.linalg.det(AtA)) > 1e-18:
                coef = np.linalg.solve(AtA, A.T @ local[:, 2])
                resid = float(np.max(np.abs(A @ coef - local[:, 2])))
                slope = math.hypot(coef[0], coef[1])
                tilt = math.degrees(math.atan(slope))
                near = float(coef[2]) - self.radius * slope
            else:  # all hits on a line: no support for a seal
                resid, tilt = float("inf"), 90.0
        else:
            resid, tilt = float("inf"), 90.0
        diag["flatness_mm"], diag["tilt_deg"] = resid * 1000, tilt
        diag["near_mm"] = near * 1000
        # a hit whose surface normal is off the cup axis is a leak there (the lip on a hull
        # facet's edge or a rolled rim), not a veto of the whole seal: the collision hulls are
        # faceted, and one or two outer-ring rays on a facet 40-70 deg off the axis (all hits
        # within 0.5-2 mm of one plane) refused seals on insoles that a bellows lip covers. The
        # aligned share of the footprint must reach min_coverage; it also scales the quality.
        aligned = float(weights[idx][align >= cos_tol].sum() / self._w_total)
        diag["aligned_coverage"] = aligned
        # the lip must touch the plane where it is nearest; the bellows then turns the lip onto a
        # plane up to normal_tolerance_deg off the cup face. (The test was the farthest hit: on a
        # plane 7 deg off, pressed 4 mm, the lip's far side stayed 7 mm off and a pick with full
        # coverage and 0.3 mm flatness did not seal; the tolerance allowed ~4 deg in effect.)
        ok = (aligned >= self.cfg.min_coverage
              and resid * 1000 <= self.cfg.flatness_mm and tilt <= self.cfg.normal_tolerance_deg
              and near * 1000 <= self.cfg.attach_distance_mm)
        if not ok:
            return None, 0.0, diag
        quality = max(0.0, 1.0 - 0.4 * resid * 1000 / self.cfg.flatness_mm) * (aligned / coverage)
        scene = getattr(w, "scene", None)
        factor = getattr(scene, "seal_factor", None)  # e.g. a loose powder layer leaks
        if callable(factor):
            quality *= float(factor(body))
        return body, quality, diag

    # --- the per-step model -------------------------------------------------------------------
    def command(self, on: bool) -> None:
        self._pending.append((self.world.time + self.cfg.relay_latency_s, bool(on)))

    def holding_force(self) -> float:
        return self.level * 1000.0 * self.area * self.cfg.efficiency

    def _step(self, world, dt: float) -> None:
        while self._pending and self._pending[0][0] <= world.time + 1e-12:
            self.relay = self._pending.popleft()[1]
        cfg = self.cfg
        supply = float(world.faults.get("vacuum_supply_kpa", cfg.supply_kpa))
        if self.relay:
            every = self._check_every * (5 if self.held is not None else 1)
            if self.held is not None:
                # a part held by the constraint stays sealed: the lip geometry changes as the
                # bellows extends under the part's weight, and a real cup does not unseal from
                # that; overload (below) and the seal_loss fault are what release it
                body, quality = self.held, self.quality
            elif self._count % every == 0:
                body, quality, _ = self.check_seal()
            else:
                body, quality = self.seal_body, self.quality
            self._count += 1
            if world.faults.get("seal_loss"):
                body, quality = None, 0.0
            if self.held is not None and body != self.held:
                # the held part's surface is what the cup is on; if the check loses it (the part
                # slid), the seal is gone too
                body, quality = (None, 0.0) if world.faults.get("seal_loss") else (body, quality)
            self.sealed = body is not None
            self.seal_body, self.quality = body, quality
            target = supply * quality if self.sealed else cfg.open_leak_kpa
        else:
            self.sealed, self.seal_body, self.quality = False, None, 0.0
            self._count = 0
            target = 0.0
        tau = cfg.rise_time_constant_s if target > self.level else cfg.fall_time_constant_s
        self.level += (target - self.level) * (1.0 - math.exp(-dt / tau))
        self.history.append((world.time, self.level))
        self._hold(world, dt)

    def _hold(self, world, dt: float) -> None:
        # a leaking seal holds nothing: the vacuum left in the hose does not act on the part
        F = self.holding_force() if self.sealed else 0.0
        if self.held is None:
            if self.relay and self.sealed and self.seal_body is not None:
                if p.getDynamicsInfo(self.seal_body, -1, physicsClientId=world.client)[0] <= 0:
                    # a fixed body: a station (sealed on, nothing to lift) or a part frozen in an
                    # output bin (sim_drivers/rest.py `freeze_in`), which is a free body again
                    thaw = getattr(getattr(world, "scene", None), "thaw", None)
                    body = thaw(self.seal_body) if thaw is not None else self.seal_body
                    if body == self.seal_body:
                        return
                    self.seal_body = body
                weight = world.body_mass(self.seal_body) * abs(world.config.gravity)
                if F > 1.2 * weight:
                    self._attach(self.seal_body)
            return
        if self.constraint is None:
            return
        slip = world.faults.pop("part_slip", None)
        if slip is not None:
            # fault campaign: the part slips out of the cup sideways (cell.faults `part_slip`)
            body = self.held
            self.release()
            self.drops += 1
            pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=world.client)
            p.resetBasePositionAndOrientation(body, [a + b for a, b in zip(pos, slip)], orn,
                                              physicsClientId=world.client)
            return
        load = self.load()
        self.last_load = load
        if load > F:
            self.overload_for += dt
        else:
            self.overload_for = 0.0
        if self.overload_for > self.cfg.overload_time_s or F < 0.05:
            self.release()
            self.drops += 1 if self.relay else 0
        else:
            # cap what the constraint may transmit, so gross overloads cannot be held by the solver
            p.changeConstraint(self.constraint, maxForce=max(3.0 * F, 1.0),
                               physicsClientId=world.client)

    def _attach(self, body: int) -> None:
        w = self.world
        from scipy.spatial.transform import Rotation

        # createConstraint frames are relative to the links' centre-of-mass frames; the base
        # pose pybullet reports is the part's COM frame, so the joint sits at the part's COM
        ls = p.getLinkState(w.arm_body, w.cup_link, physicsClientId=w.client)
        Tcom = np.eye(4)
        Tcom[:3, :3] = np.array(p.getMatrixFromQuaternion(ls[1])).reshape(3, 3)
        Tcom[:3, 3] = ls[0]
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=w.client)
        Tb = np.eye(4)
        Tb[:3, :3] = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        Tb[:3, 3] = pos
        rel = np.linalg.inv(Tcom) @ Tb  # part pose in the cup's COM frame, kept as it is
        q_rel = Rotation.from_matrix(rel[:3, :3]).as_quat()
        parent_pos, child_pos = rel[:3, 3], np.zeros(3)
        self.constraint = p.createConstraint(
            w.arm_body, w.cup_link, body, -1, p.JOINT_FIXED, [0, 0, 0],
            parentFramePosition=parent_pos.tolist(), childFramePosition=child_pos.tolist(),
            parentFrameOrientation=q_rel.tolist(), childFrameOrientation=[0, 0, 0, 1],
            physicsClientId=w.client)
        p.changeConstraint(self.constraint, maxForce=max(3.0 * self.holding_force(), 1.0),
                           physicsClientId=w.client)
        self.held = body
        self.overload_for = 0.0
        w.attached[body] = self.constraint
        info = p.getDynamicsInfo(body, -1, physicsClientId=w.client)
        self._held_friction = (info[6], info[7])      # rolling, spinning
        p.changeDynamics(body, -1, rollingFriction=0.0, spinningFriction=0.0,
                         physicsClientId=w.client)

    def release(self) -> None:
        w = self.world
        if self.constraint is not None:
            p.removeConstraint(self.constraint, physicsClientId=w.client)
        if self.held is not None:
            w.attached.pop(self.held, None)
            if self._held_friction is not None:
                rolling, spinning = self._held_friction
                p.changeDynamics(self.held, -1, rollingFriction=rolling, spinningFriction=spinning,
                                 physicsClientId=w.client)
        self._held_friction = None
        self.constraint, self.held, self.overload_for = None, None, 0.0

    def load(self) -> float:
        """Equivalent axial load (N) on the cup: F_n + F_t / mu + M / (r / 2)."""
        w = self.world
        f = np.asarray(p.getConstraintState(self.constraint, physicsClientId=w.client), dtype=float)
        T = w.link_pose(w.tool_link)
        R = T[:3, :3]
        # getConstraintState: force/torque the constraint applies, in world axes; the load on
        # the cup is its negative. Express in the cup frame (+z out of the cup, toward the part).
        force = R.T @ f[:3]
        torque = R.T @ f[3:]
        pull = force[2]  # + = the part pulls away from the cup
        shear = math.hypot(force[0], force[1])
        moment = math.hypot(torque[0], torque[1])
        return max(0.0, pull) + shear / self.cfg.cup_friction + moment / (0.5 * self.radius)

    def reading(self) -> tuple[float, bool]:
        """(level reading kPa, switch) as the sensor reports them (noise, switch latency)."""
        w = self.world
        if w.faults.get("vacuum_stuck") is not None:
            lvl = float(w.faults["vacuum_stuck"])
        else:
            lvl = max(0.0, self.level + w.config.noise.vacuum_sigma_kpa * float(self.rng.standard_normal()))
        delayed = self.level
        t_sw = w.time - self.cfg.switch_latency_s
        for t, v in self.history:
            if t <= t_sw + 1e-12:
                delayed = v
        return lvl, delayed >= self.cfg.switch_threshold_kpa

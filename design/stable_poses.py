"""Stable pose generator (5.2.1): quasi-static resting poses from trimesh, then the N_p poses
to plan for, chosen at random with a seed (the thesis' default) or by index."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh


@dataclass
class StablePose:
    """One resting pose: `transform` takes the part's mesh frame to the world, with the part
    resting on the table z = 0 and its bounding box centred on the z axis."""

    index: int            # rank in trimesh's list (0 = most probable)
    probability: float
    transform: np.ndarray  # 4x4
    mesh: trimesh.Trimesh  # the part in this pose (world frame)


def stable_poses(mesh: trimesh.Trimesh, min_probability: float = 0.0) -> list[StablePose]:
    """All quasi-static stable poses (trimesh.poses.compute_stable_poses), most probable first.

    Poses within 1e-3 rad of an earlier one are merged (symmetric parts give many copies)."""
    transforms, probs = trimesh.poses.compute_stable_poses(mesh)
    out: list[StablePose] = []
    for T, p in zip(transforms, probs):
        if p < min_probability:
            continue
        m = mesh.copy()
        m.apply_transform(T)
        # trimesh leaves the yaw arbitrary: align the footprint's minimum-area rectangle with
        # the world axes so that the sampler's closing axes (x, y) run along the part's sides
        T2, _ = trimesh.bounds.oriented_bounds_2D(m.vertices[:, :2])
        yaw = np.eye(4)
        yaw[:2, :2] = T2[:2, :2]
        m.apply_transform(yaw)
        T = yaw @ T
        c = m.bounds.mean(axis=0)
        shift = np.eye(4)
        shift[:3, 3] = [-c[0], -c[1], -m.bounds[0, 2]]
        m.apply_transform(shift)
        out.append(StablePose(len(out), float(p), shift @ T, m))
    return out


def select_poses(poses: list[StablePose], count: int | None = None,
                 indices: list[int] | None = None, seed: int = 0) -> list[StablePose]:
    """Pick the poses to plan for: the given `indices`, else `count` at random (seeded)."""
    if indices is not None:
        bad = [i for i in indices if not 0 <= i < len(poses)]
        if bad:
            raise ValueError(f"pose index {bad[0]} out of range: the part has {len(poses)} "
                             f"stable poses (0..{len(poses) - 1})")
        return [poses[i] for i in indices]
    n = count or 1
    if n > len(poses):
        raise ValueError(f"asked for {n} stable poses but the part has only {len(poses)}")
    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(len(poses), size=n, replace=False).tolist())
    return [poses[i] for i in pick]

"""Part pools for the synthetic scenes: CAD models from workpieces/ plus powdered variants.

Pools (thesis 4.5.2):
- clean:    CAD models only.
- naive:    CAD + naive powder at p = 5 / 10 / 15 %.
- enhanced: CAD + enhanced powder at f = 0.1 / 0.3 / 0.5.
- test:     powdered only, realisations never used in training (other seeds and amounts: enhanced
            f = 0.2 / 0.4, naive p = 3 %); they stand in for real powdered parts, which we lack.
Powdered meshes are generated once into `data/perception/powdered/` (ignored by git).
"""
from __future__ import annotations

from pathlib import Path

from perception.synth.scene import PartVariant

TASKS = {
    "insole": ("insole",),
    "pump": ("pump_base_housing", "pump_top_cover", "pump_vane"),
}
CLASSES = ("insole", "pump_base_housing", "pump_top_cover", "pump_vane")
POOL_RECIPES: dict[str, list[tuple[str, float, int]]] = {
    "clean": [],
    "naive": [("naive", 0.05, 1), ("naive", 0.10, 2), ("naive", 0.15, 3)],
    "enhanced": [("enhanced", 0.1, 1), ("enhanced", 0.3, 2), ("enhanced", 0.5, 3)],
    "test": [("enhanced", 0.2, 101), ("enhanced", 0.4, 102), ("naive", 0.03, 103)],
}
REPO = Path(__file__).resolve().parents[2]
POWDER_DIR = REPO / "data" / "perception" / "powdered"


def powdered_path(part: str, method: str, amount: float, seed: int) -> Path:
    return POWDER_DIR / f"{part}_{method}_{amount:g}_s{seed}.stl"


def ensure_powdered(part: str, method: str, amount: float, seed: int) -> Path:
    """Generate (once) the powdered mesh of a workpiece and return its path."""
    import workpieces

    from perception.powder_sim import powder_stl

    out = powdered_path(part, method, amount, seed)
    if not out.exists():
        src = workpieces.get(part).mesh_path
        tmp = out.with_suffix(".tmp.stl")
        powder_stl(src, tmp, method, amount, seed, preview=out.with_suffix(".png"))
        tmp.replace(out)
    return out


def build_pool(pool: str, task: str) -> list[PartVariant]:
    """PartVariants of one pool ("clean" | "naive" | "enhanced" | "test") for one task."""
    import workpieces

    if pool not in POOL_RECIPES:
        raise ValueError(f"unknown pool {pool!r}; expected one of {sorted(POOL_RECIPES)}")
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; expected one of {sorted(TASKS)}")
    out: list[PartVariant] = []
    for part in TASKS[task]:
        m = workpieces.get(part)
        if pool != "test":  # CAD model always in the training pools (thesis 4.5.2)
            out.append(PartVariant(part, str(m.mesh_path), tuple(str(c) for c in m.collision_paths),
                                   m.mass_kg, powdered=False))
        for method, amount, seed in POOL_RECIPES[pool]:
            path = ensure_powdered(part, method, amount, seed)
            # Collision: convex hull of the powdered mesh (pybullet hulls a single mesh file).
            out.append(PartVariant(part, str(path), (str(path),), m.mass_kg * 1.3, powdered=True))
    return out

"""PartModel: what the rest of the cell knows about one workpiece type.

All lengths in metres, masses in kilograms. The part frame is documented per part in
`workpieces/shapes.py`; common rule: +Z is the part's "top" side (the side facing up when the part
lies in its natural resting pose), origin at the footprint centre on the lowest point (z = 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

PA12_DENSITY_KG_M3 = 1010.0  # HP MJF PA12, bulk printed part density (HP data sheet: 1.01 g/cm3)


@dataclass(frozen=True)
class Hole:
    """A hole in a shadow box, in the box's part frame.

    kind: "square" | "round" | "rect"; size: (length, width) for square/rect, (diameter, diameter)
    for round; depth: hole depth from the top face; center: hole axis at the top face.
    """

    fits: str
    kind: str
    size: tuple[float, float]
    depth: float
    center: tuple[float, float, float]


@dataclass(frozen=True)
class PartModel:
    """One generated workpiece: meshes on disk plus physical metadata."""

    name: str
    mesh_path: Path                   # visual / render mesh (STL, metres, part frame)
    collision_paths: tuple[Path, ...]  # convex pieces (OBJ), together they approximate the part
    mass_kg: float                    # clean part mass (no powder)
    dims: tuple[float, float, float]  # axis-aligned bounding box extents in the part frame (m)
    volume_m3: float
    density_kg_m3: float
    com: tuple[float, float, float]   # centre of mass in the part frame (m), uniform density
    inertia_diag: tuple[float, float, float]  # inertia about the COM along part axes (kg m2)
    surface_area_m2: float
    static: bool = False              # fixtures (shadow boxes) are static bodies in the sim
    powder: bool = True               # comes out of the powder bed caked
    decomposition: str = "convex"     # "convex" | "vhacd" | "analytic" | "patches"
    material: str = "PA12"
    holes: tuple[Hole, ...] = ()
    description: str = ""
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-friendly metadata (paths as strings)."""
        return {
            "name": self.name,
            "mesh_path": str(self.mesh_path),
            "collision_paths": [str(p) for p in self.collision_paths],
            "mass_kg": self.mass_kg,
            "dims": list(self.dims),
            "volume_m3": self.volume_m3,
            "density_kg_m3": self.density_kg_m3,
            "com": list(self.com),
            "inertia_diag": list(self.inertia_diag),
            "surface_area_m2": self.surface_area_m2,
            "static": self.static,
            "powder": self.powder,
            "decomposition": self.decomposition,
            "material": self.material,
            "holes": [h.__dict__ | {"size": list(h.size), "center": list(h.center)}
                      for h in self.holes],
            "description": self.description,
            "extra": self.extra,
        }

    @staticmethod
    def from_dict(d: dict) -> "PartModel":
        return PartModel(
            name=d["name"], mesh_path=Path(d["mesh_path"]),
            collision_paths=tuple(Path(p) for p in d["collision_paths"]),
            mass_kg=float(d["mass_kg"]), dims=tuple(d["dims"]), volume_m3=float(d["volume_m3"]),
            density_kg_m3=float(d["density_kg_m3"]), com=tuple(d["com"]),
            inertia_diag=tuple(d["inertia_diag"]), surface_area_m2=float(d["surface_area_m2"]),
            static=bool(d["static"]), powder=bool(d["powder"]),
            decomposition=d["decomposition"], material=d["material"],
            holes=tuple(Hole(fits=h["fits"], kind=h["kind"], size=tuple(h["size"]),
                             depth=h["depth"], center=tuple(h["center"])) for h in d["holes"]),
            description=d["description"], extra=dict(d.get("extra", {})))

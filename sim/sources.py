"""Where the library's first objects come from: pybullet_data's files and trimesh primitives."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import trimesh

from more.core.errors import MoreError
from more.sim.meshes import pybullet_data_dir


@dataclass(frozen=True)
class MeshSource:
    """Where an object's surface comes from: a file in pybullet_data or a primitive."""

    kind: Literal["file", "primitive"]
    ref: str  # file path relative to pybullet_data, or a primitive name


PRIMITIVES = {
    "prim_cube": lambda: trimesh.creation.box((1.0, 1.0, 1.0)),
    "prim_flat_box": lambda: trimesh.creation.box((1.0, 0.7, 0.35)),
    "prim_long_box": lambda: trimesh.creation.box((1.0, 0.3, 0.3)),
    "prim_plank": lambda: trimesh.creation.box((1.0, 0.5, 0.15)),
    "prim_cylinder": lambda: trimesh.creation.cylinder(radius=0.5, height=1.0, sections=24),
    "prim_disk": lambda: trimesh.creation.cylinder(radius=0.5, height=0.3, sections=24),
    "prim_tall_cylinder": lambda: trimesh.creation.cylinder(radius=0.25, height=1.0, sections=24),
    "prim_capsule": lambda: trimesh.creation.capsule(height=0.6, radius=0.25, count=[16, 16]),
    "prim_cone": lambda: trimesh.creation.cone(radius=0.5, height=0.8, sections=24),
    "prim_sphere": lambda: trimesh.creation.icosphere(subdivisions=2, radius=0.5),
    "prim_ellipsoid": lambda: _ellipsoid((0.5, 0.35, 0.25)),
    "prim_torus": lambda: trimesh.creation.torus(0.35, 0.15, 24, 12),
    "prim_prism": lambda: trimesh.creation.cylinder(radius=0.5, height=0.6, sections=3),
    "prim_hex_prism": lambda: trimesh.creation.cylinder(radius=0.5, height=0.5, sections=6),
}

RIGID_FILES = {
    "toy_concave_box": "toys/concave_box.obj",
    "toy_cube": "toys/cube.obj",
    "toy_cylinder": "toys/cylinder.obj",
    "toy_prism": "toys/prism.obj",
    "toy_shape_sorter": "toys/shape_sorter.obj",
    "mug": "objects/mug.obj",
    "duck": "duck.obj",
    "teddy": "teddy2_VHACD_CHs.obj",
    "bunny": "bunny.obj",
    "torus": "torus/torus_textured.obj",
    "soccerball": "soccerball.obj",
}

DEFORM_SOURCES = {
    "sphere": MeshSource("primitive", "prim_sphere"),
    "box": MeshSource("primitive", "prim_cube"),
    "flat_box": MeshSource("primitive", "prim_flat_box"),
    "ellipsoid": MeshSource("primitive", "prim_ellipsoid"),
    "torus": MeshSource("primitive", "prim_torus"),
    "capsule": MeshSource("primitive", "prim_capsule"),
    "cylinder": MeshSource("primitive", "prim_cylinder"),
    "cone": MeshSource("primitive", "prim_cone"),
    "bunny": MeshSource("file", "bunny.obj"),
    "duck": MeshSource("file", "duck.obj"),
    "teddy": MeshSource("file", "teddy2_VHACD_CHs.obj"),
}

N_RANDOM_URDFS = 1000


def _ellipsoid(radii: tuple[float, float, float]) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    m.apply_scale(radii)
    return m


def rigid_sources() -> dict[str, MeshSource]:
    out: dict[str, MeshSource] = {}
    for i in range(N_RANDOM_URDFS):
        out[f"rigid/rand_{i:03d}"] = MeshSource("file", f"random_urdfs/{i:03d}/{i:03d}.obj")
    for name, rel in RIGID_FILES.items():
        out[f"rigid/{name}"] = MeshSource("file", rel)
    for name in PRIMITIVES:
        out[f"rigid/{name}"] = MeshSource("primitive", name)
    return out


def load_source(src: MeshSource, asset_id: str) -> trimesh.Trimesh:
    if src.kind == "primitive":
        return PRIMITIVES[src.ref]()
    path = pybullet_data_dir() / src.ref
    if not path.exists():
        raise MoreError(f"asset {asset_id}: mesh file {src.ref} is missing from pybullet_data")
    loaded = trimesh.load(path, force="mesh", process=True)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MoreError(f"asset {asset_id}: {src.ref} holds no triangle mesh")
    return loaded

"""Assets from a user's own mesh files: ``rigid/file:PATH``, ``deform/file:PATH``,
``tool/file:PATH``, checked as the library's own objects are."""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh

from more.core.errors import MoreError
from more.core.io import atomic_path
from more.sim.meshes import PROCESSING_VERSION, cache_dir
from more.sim.tool_library import ToolAsset, ToolPart

FILE_PREFIX = {"rigid": "rigid/file:", "deform": "deform/file:", "tool": "tool/file:"}
"""Ids of assets read from a user's mesh file: the prefix, then the file's absolute path."""
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")
"""Mesh formats read (through trimesh)."""
FILE_EXTENT_M = {"rigid": (0.05, 0.20), "deform": (0.05, 0.15), "tool": (0.01, 0.20)}
"""Largest bounding-box side a file's mesh may have, metres: the library's sizes with a
margin (it draws 6-15 cm rigid objects and 6-14 cm deformables, smaller for FEM), so a
mesh in millimetres is caught."""


def read_mesh(path: Path, what: str) -> trimesh.Trimesh:
    """One triangle mesh from ``path``, or one ``MoreError`` line saying what is wrong."""
    if not path.is_file():
        raise MoreError(f"{path}: no such {what} mesh file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MoreError(f"{path}: a {what} mesh is one of {', '.join(MESH_SUFFIXES)}")
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types on a bad file
        raise MoreError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MoreError(f"{path}: holds no triangle mesh")
    if not np.isfinite(loaded.vertices).all():
        raise MoreError(f"{path}: the mesh has non-finite vertices")
    return loaded


def file_of(asset_id: str, family: str) -> Path:
    return Path(asset_id.removeprefix(FILE_PREFIX[family]))


def check_extent(mesh: trimesh.Trimesh, path: Path, family: str) -> float:
    lo, hi = FILE_EXTENT_M[family]
    size = float((mesh.bounds[1] - mesh.bounds[0]).max())
    if not lo <= size <= hi:
        raise MoreError(
            f"{path}: the mesh is {size:.4g} across; a {family} mesh must be {lo * 100:g}-"
            f"{hi * 100:g} cm across, in metres (a mesh in millimetres is 1000x too large)"
        )
    return size


def convex_hull(mesh: trimesh.Trimesh, path: Path) -> trimesh.Trimesh:
    """The mesh's convex hull, what physics collides with; refused unless it has a volume."""
    try:
        hull = mesh.convex_hull
    except Exception:  # qhull raises on flat or degenerate input
        hull = None
    if hull is None or not hull.is_volume:
        raise MoreError(f"{path}: the mesh's convex hull encloses no volume (a flat mesh?)")
    return hull


def file_digest(path: Path) -> str:
    return hashlib.sha1(path.read_bytes()).hexdigest()[:16]


def object_file_id(path: Path | str, family: Literal["rigid", "deform"]) -> str:
    """Check a user's object mesh as the library's objects are checked; returns its id.

    Requirements: one triangle mesh in metres (:data:`MESH_SUFFIXES`), its largest side
    within :data:`FILE_EXTENT_M`; a rigid object's convex hull must enclose a volume
    (it is what physics collides with), and a deformable must tetrahedralise into at
    most :data:`DEFORM_MAX_NODES` FEM nodes. The mesh keeps its size; it is centred as
    the library's objects are (rigid: at its hull's centre of mass; deformable: at its
    bounding box's centre) and placed upright on the table as given, z up.
    """
    path = Path(path).resolve()
    from more.sim.assets import load_deform, load_rigid  # lazy: assets imports this module

    asset_id = FILE_PREFIX[family] + str(path)
    if family == "rigid":
        load_rigid(asset_id)
    else:
        load_deform(asset_id)
    return asset_id


def tool_file_id(path: Path | str) -> str:
    """Check a user's pushing tool mesh; returns its id (``tool/file:PATH``).

    The mesh is the tool in its own frame, metres: the origin is the point the planner
    places (the tool's centre), the working face points along +x, z up. It is one rigid
    part: its largest side within :data:`FILE_EXTENT_M` and its convex hull (what
    physics collides with) a volume, with the origin inside its bounding box and some
    of it ahead of the origin along +x (the face the planner puts on the object).
    """
    path = Path(path).resolve()
    tool_id = FILE_PREFIX["tool"] + str(path)
    file_tool(tool_id)
    return tool_id


@functools.lru_cache(maxsize=16)
def file_tool(tool_id: str) -> ToolAsset:
    path = file_of(tool_id, "tool")
    mesh = read_mesh(path, "tool")
    check_extent(mesh, path, "tool")
    lo, hi = mesh.bounds
    if not ((lo <= 0.0) & (hi >= 0.0)).all():
        raise MoreError(
            f"{path}: the tool's origin lies outside its bounding box ({lo.round(4).tolist()} "
            f"to {hi.round(4).tolist()} m); model the tool around its own origin"
        )
    if hi[0] <= 0.0:
        raise MoreError(f"{path}: nothing of the tool lies ahead of its origin along +x")
    hull = convex_hull(mesh, path)
    hull_path = cache_dir() / "hulls" / f"tool-{file_digest(path)}-v{PROCESSING_VERSION}.obj"
    if not hull_path.exists():
        with atomic_path(hull_path) as tmp:
            hull.export(tmp, file_type="obj")
    half = tuple(float(v) for v in (hi - lo) / 2.0)
    part = ToolPart("mesh", (half[0], half[1], half[2]), mesh_file=str(path),
                    hull_file=str(hull_path))  # fmt: skip
    return ToolAsset(tool_id, "pushing", (part,), f"tool mesh {path.name}", float(hi[0]))

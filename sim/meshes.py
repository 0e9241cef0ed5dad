"""Mesh utilities of the asset library: where derived files live, normalisation,
tetrahedral meshing (tetgen) and its ``.vtk`` files, and surface sampling."""

from __future__ import annotations

import contextlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from more.core.errors import MoreError
from more.core.geometry_np import fps_np

DEFORM_TARGET_FACES = (300, 200, 140, 100)
"""Surface triangle counts tried in turn until tetgen's mesh fits :data:`DEFORM_MAX_NODES`."""
PROCEDURAL_TARGET_FACES = (300, 200, 140, 100, 70)
"""The same for the procedural library, which also tries 70 triangles before voxelising
(the first 11 keep the list above, so their meshes stay as they were)."""
DEFORM_MAX_NODES = 300
"""Meshes with more FEM nodes than this are refused: pybullet's cost grows fast with nodes."""
DENSE_SAMPLES_PER_POINT = 16
"""Dense surface samples per requested point before farthest point sampling."""
PROCESSING_VERSION = 2
"""Bump when the normalisation or meshing changes, so cached files are rebuilt. 2: the
procedural shapes' powers and exponentials go through the C library (sim/shapes.py), so
a cache built on an AVX512 machine by version 1 holds other meshes than the library's."""


def cache_dir() -> Path:
    """Folder for derived asset files (``$MORE_CACHE_DIR`` or ``~/.cache/more-wm``)."""
    root = os.environ.get("MORE_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "more-wm"


def pybullet_data_dir() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def normalise(mesh: trimesh.Trimesh, size: float) -> trimesh.Trimesh:
    """Scale so the largest bbox side is ``size`` and centre the bbox at the origin."""
    mesh = mesh.copy()
    extents = mesh.bounds[1] - mesh.bounds[0]
    mesh.apply_translation(-(mesh.bounds[0] + mesh.bounds[1]) / 2.0)
    mesh.apply_scale(size / float(extents.max()))
    return mesh


def _closed_coarse_surface(
    mesh: trimesh.Trimesh, size: float, target_faces: int, voxelise: bool
) -> trimesh.Trimesh:
    """A watertight surface of about ``target_faces`` triangles.

    Primitives are already closed; scanned or hull-soup meshes (bunny, duck, teddy)
    are voxelised, filled and re-surfaced by marching cubes first, since tetgen
    needs a closed, non-self-intersecting input.
    """
    import open3d as o3d

    if voxelise or not mesh.is_watertight:
        vox = mesh.voxelized(pitch=size / 20.0).fill()
        mesh = vox.marching_cubes
        mesh.apply_transform(vox.transform)
        mesh = normalise(mesh, size)
    if len(mesh.faces) < target_faces // 2:
        # A box has 12 long triangles, which would give a handful of tetrahedra:
        # split the surface so the FEM has nodes wherever the tool may touch.
        v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=size / 4.0)
        mesh = trimesh.Trimesh(v, f, process=True)
    if len(mesh.faces) > target_faces:
        o3 = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces)
        )
        o3 = o3.simplify_quadric_decimation(target_number_of_triangles=target_faces)
        o3 = o3.remove_degenerate_triangles().remove_duplicated_vertices()
        o3 = o3.remove_non_manifold_edges()
        mesh = trimesh.Trimesh(np.asarray(o3.vertices), np.asarray(o3.triangles), process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh


def tetrahedralise(
    mesh: trimesh.Trimesh,
    size: float,
    asset_id: str,
    targets: tuple[int, ...] = DEFORM_TARGET_FACES,
) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedralise with tetgen, coarsening until the node count fits the FEM budget."""
    import tetgen

    last_error = ""
    for voxelise in (False, True):
        for target in targets:
            surface = _closed_coarse_surface(mesh, size, target, voxelise)
            try:
                tg = tetgen.TetGen(np.asarray(surface.vertices), np.asarray(surface.faces))
                # tetgen drops _skipped.* debug files into the working directory.
                with tempfile.TemporaryDirectory() as scratch, contextlib.chdir(scratch):
                    nodes, tets = tg.tetrahedralize(
                        order=1, quality=True, minratio=1.5, mindihedral=12
                    )[:2]
            except Exception as exc:  # tetgen raises bare RuntimeErrors on bad input
                last_error = f"tetgen failed ({exc})"
                continue
            if len(nodes) <= DEFORM_MAX_NODES:
                return _drop_unused_nodes(np.asarray(nodes, np.float64), np.asarray(tets, np.int64))
            last_error = f"{len(nodes)} FEM nodes > {DEFORM_MAX_NODES}"
    raise MoreError(f"asset {asset_id}: cannot build a small tetrahedral mesh: {last_error}")


def _drop_unused_nodes(nodes: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    used = np.unique(tets)
    if len(used) == len(nodes):
        return nodes, tets
    remap = np.full(len(nodes), -1, dtype=np.int64)  # unused nodes would float freely
    remap[used] = np.arange(len(used))
    return nodes[used], remap[tets]


def boundary_faces(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Triangles that belong to exactly one tetrahedron, wound with outward normals."""
    local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    faces = tets[:, local].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    faces = faces[counts[inverse.ravel()] == 1]
    # Orient each face away from its tetrahedron's centroid (tet orientation varies).
    owner = np.repeat(np.arange(len(tets)), 4)[counts[inverse.ravel()] == 1]
    centre = nodes[tets[owner]].mean(axis=1)
    tri = nodes[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", normal, tri.mean(axis=1) - centre) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


def write_vtk_tets(path: Path, nodes: np.ndarray, tets: np.ndarray) -> None:
    """Write a legacy ASCII VTK unstructured grid of tetrahedra (cell type 10)."""
    lines = [
        "# vtk DataFile Version 2.0",
        "more-wm tetrahedral mesh",
        "ASCII",
        "DATASET UNSTRUCTURED_GRID",
        f"POINTS {len(nodes)} double",
    ]
    lines += [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in nodes]
    lines.append(f"CELLS {len(tets)} {5 * len(tets)}")
    lines += [f"4 {a} {b} {c} {d}" for a, b, c, d in tets]
    lines.append(f"CELL_TYPES {len(tets)}")
    lines += ["10"] * len(tets)
    Path(path).write_text("\n".join(lines) + "\n")


def read_vtk_tets(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read what :func:`write_vtk_tets` wrote."""
    tokens = Path(path).read_text().split()
    try:
        p = tokens.index("POINTS")
        n = int(tokens[p + 1])
        nodes = np.array(tokens[p + 3 : p + 3 + 3 * n], dtype=np.float64).reshape(n, 3)
        c = tokens.index("CELLS")
        m = int(tokens[c + 1])
        cells = np.array(tokens[c + 3 : c + 3 + 5 * m], dtype=np.int64).reshape(m, 5)
    except (ValueError, IndexError) as exc:
        raise MoreError(f"{path}: not a tetrahedral VTK file ({exc})") from exc
    return nodes, cells[:, 1:]


# --------------------------------------------------------------------------- sampling


@dataclass(frozen=True)
class SurfaceSamples:
    """Points on a surface with their triangle and barycentric coordinates.

    ``points = sum_k bary[:, k, None] * vertices[faces[face_index, k]]``, so the same
    material points can be re-evaluated on a deformed mesh with the same topology.
    """

    points: np.ndarray  # float64 (N, 3)
    normals: np.ndarray  # float64 (N, 3) outward unit normals
    face_index: np.ndarray  # int64 (N,)
    bary: np.ndarray  # float64 (N, 3)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator
) -> SurfaceSamples:
    """``n`` points uniform by area on a triangle mesh (no FPS)."""
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not np.isfinite(area).all() or area.sum() <= 0:
        raise MoreError("cannot sample a surface with zero area")
    face_index = rng.choice(len(faces), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    fold = u + v > 1.0  # reflect into the triangle: uniform barycentric samples
    u[fold], v[fold] = 1.0 - u[fold], 1.0 - v[fold]
    bary = np.stack([1.0 - u - v, u, v], axis=1)
    points = np.einsum("nk,nkd->nd", bary, tri[face_index])
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    return SurfaceSamples(points, normal[face_index], face_index, bary)


def sample_surface_fps(
    vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator
) -> SurfaceSamples:
    """Dense uniform samples, then farthest point sampling down to ``n`` (even coverage)."""
    dense = sample_surface(vertices, faces, n * DENSE_SAMPLES_PER_POINT, rng)
    idx = fps_np(dense.points.astype(np.float32), n)
    return SurfaceSamples(
        dense.points[idx], dense.normals[idx], dense.face_index[idx], dense.bary[idx]
    )

"""The asset library: rigid objects, deformable objects and tools, each with a stable id.

Ids are plain strings that never change between releases:

- ``rigid/rand_000`` … ``rigid/rand_999``: pybullet_data's procedural ``random_urdfs``;
- ``rigid/<name>``: pybullet_data's toys and objects (mug, duck, teddy, bunny …) and
  trimesh primitives (``rigid/prim_*``);
- ``deform/<name>``: closed surfaces tetrahedralised with tetgen for NeoHookean FEM;
- ``tool/<name>``: tools in the paper's four functional kinds (pushing, holding,
  lifting, flattening).

Geometry is normalised on load: every object is scaled so that its largest
bounding-box side is a size drawn once per id (stable, from the id's hash) in
:data:`RIGID_SIZE_RANGE_M` / :data:`DEFORM_SIZE_RANGE_M`. A rigid object's body
frame sits at its convex hull's centre of mass (what both engines simulate); a
deformable's rest mesh is centred on its bounding-box centre.

Rigid objects collide as their convex hull while their points are sampled on the
true surface, so concave ones (mug, concave box, torus) rest and get pushed as
their hull would.

The held-out split (:func:`split_of`) is a property of the library, not of a
dataset: the trainer and the evaluation read it to report generalisation to
objects never seen in training.

Derived files (convex hulls, tetrahedral ``.vtk`` meshes) are cached under
``$MORE_CACHE_DIR`` (default ``~/.cache/more-wm``), written atomically and keyed
by the id and the processing version, so a crash never leaves a bad cache entry.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh

from more.core.errors import MoreError
from more.core.geometry import fps_np
from more.core.io import atomic_path

RIGID_SIZE_RANGE_M = (0.06, 0.15)
"""Largest bounding-box side of a rigid object, metres (inside the 5–20 cm the library
promises, and small enough for the tools to push)."""
DEFORM_SIZE_RANGE_M = (0.06, 0.10)
"""Largest side of a deformable object, metres; small keeps FEM stable and fast."""
DEFORM_TARGET_FACES = (300, 200, 140, 100)
"""Surface triangle counts tried in turn until tetgen's mesh fits :data:`DEFORM_MAX_NODES`."""
DEFORM_MAX_NODES = 300
"""Meshes with more FEM nodes than this are refused: pybullet's cost grows fast with nodes."""
HULL_MAX_VERTICES = 64
"""Convex-hull vertices kept for rigid collision (both backends collide with the hull)."""
DENSE_SAMPLES_PER_POINT = 16
"""Dense surface samples per requested point before farthest point sampling."""
PROCESSING_VERSION = 1
"""Bump when the normalisation or meshing changes, so cached files are rebuilt."""

Split = Literal["train", "val", "test"]
SPLIT_FRACTIONS = {"test": 0.1, "val": 0.1}
"""Share of each object family held out; at least one object each."""


def cache_dir() -> Path:
    """Folder for derived asset files (``$MORE_CACHE_DIR`` or ``~/.cache/more-wm``)."""
    root = os.environ.get("MORE_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "more-wm"


def pybullet_data_dir() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath())


def _id_hash(asset_id: str) -> int:
    return int.from_bytes(hashlib.sha1(asset_id.encode()).digest()[:8], "little")


def _stable_uniform(asset_id: str, lo: float, hi: float) -> float:
    return lo + (hi - lo) * (_id_hash(asset_id) % 10_000) / 9_999.0


# --------------------------------------------------------------------------- sources


@dataclass(frozen=True)
class _MeshSource:
    """Where an object's surface comes from: a file in pybullet_data or a primitive."""

    kind: Literal["file", "primitive"]
    ref: str  # file path relative to pybullet_data, or a primitive name


_PRIMITIVES = {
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

_RIGID_FILES = {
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

_DEFORM_SOURCES = {
    "sphere": _MeshSource("primitive", "prim_sphere"),
    "box": _MeshSource("primitive", "prim_cube"),
    "flat_box": _MeshSource("primitive", "prim_flat_box"),
    "ellipsoid": _MeshSource("primitive", "prim_ellipsoid"),
    "torus": _MeshSource("primitive", "prim_torus"),
    "capsule": _MeshSource("primitive", "prim_capsule"),
    "cylinder": _MeshSource("primitive", "prim_cylinder"),
    "cone": _MeshSource("primitive", "prim_cone"),
    "bunny": _MeshSource("file", "bunny.obj"),
    "duck": _MeshSource("file", "duck.obj"),
    "teddy": _MeshSource("file", "teddy2_VHACD_CHs.obj"),
}

N_RANDOM_URDFS = 1000


def _ellipsoid(radii: tuple[float, float, float]) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    m.apply_scale(radii)
    return m


def _rigid_sources() -> dict[str, _MeshSource]:
    out: dict[str, _MeshSource] = {}
    for i in range(N_RANDOM_URDFS):
        out[f"rigid/rand_{i:03d}"] = _MeshSource("file", f"random_urdfs/{i:03d}/{i:03d}.obj")
    for name, rel in _RIGID_FILES.items():
        out[f"rigid/{name}"] = _MeshSource("file", rel)
    for name in _PRIMITIVES:
        out[f"rigid/{name}"] = _MeshSource("primitive", name)
    return out


RIGID_IDS: tuple[str, ...] = tuple(_rigid_sources())
DEFORM_IDS: tuple[str, ...] = tuple(f"deform/{n}" for n in _DEFORM_SOURCES)


def _load_source(src: _MeshSource, asset_id: str) -> trimesh.Trimesh:
    if src.kind == "primitive":
        return _PRIMITIVES[src.ref]()
    path = pybullet_data_dir() / src.ref
    if not path.exists():
        raise MoreError(f"asset {asset_id}: mesh file {src.ref} is missing from pybullet_data")
    loaded = trimesh.load(path, force="mesh", process=True)
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MoreError(f"asset {asset_id}: {src.ref} holds no triangle mesh")
    return loaded


def _normalise(mesh: trimesh.Trimesh, size: float) -> trimesh.Trimesh:
    """Scale so the largest bbox side is ``size`` and centre the bbox at the origin."""
    mesh = mesh.copy()
    extents = mesh.bounds[1] - mesh.bounds[0]
    mesh.apply_translation(-(mesh.bounds[0] + mesh.bounds[1]) / 2.0)
    mesh.apply_scale(size / float(extents.max()))
    return mesh


# --------------------------------------------------------------------------- objects


@dataclass
class RigidAsset:
    """A rigid object. Body frame: origin at the hull's centre of mass, metres.

    Attributes:
        surface: the normalised surface mesh, in the body frame (points are sampled here).
        hull_vertices: float64 (H, 3) convex-hull vertices, body frame: what both physics
            backends collide with.
        hull_path: the hull as an ``.obj`` file (SAPIEN loads collision from files).
    """

    id: str
    surface: trimesh.Trimesh
    hull_vertices: np.ndarray
    hull_path: Path
    size: float

    @property
    def half_height(self) -> float:
        """Distance from the body origin to the lowest hull vertex (resting upright)."""
        return float(-self.hull_vertices[:, 2].min())


@dataclass
class DeformAsset:
    """A deformable object: a tetrahedral mesh for NeoHookean FEM, in metres.

    Attributes:
        nodes: float64 (V, 3) tetrahedral nodes, rest shape, centred on the bbox centre.
        tets: int64 (E, 4) node indices.
        surface_faces: int64 (F, 3) boundary triangles of the tet mesh (outward wound).
        vtk_path: the legacy ASCII ``.vtk`` file pybullet's ``loadSoftBody`` reads.
    """

    id: str
    nodes: np.ndarray
    tets: np.ndarray
    surface_faces: np.ndarray
    vtk_path: Path
    size: float

    @property
    def surface(self) -> trimesh.Trimesh:
        return trimesh.Trimesh(self.nodes, self.surface_faces, process=False)


def split_of(asset_id: str) -> Split:
    """The held-out split of an object id: a fixed property of the library."""
    family = RIGID_IDS if asset_id.startswith("rigid/") else DEFORM_IDS
    if asset_id not in family:
        raise MoreError(f"unknown object id {asset_id!r}")
    return _splits(family)[asset_id]


@functools.cache
def _splits(family: tuple[str, ...]) -> dict[str, Split]:
    # Rank ids by a hash so that the split is stable and independent of list order.
    ranked = sorted(family, key=lambda i: hashlib.sha1(f"split:{i}".encode()).hexdigest())
    n_test = max(1, round(SPLIT_FRACTIONS["test"] * len(ranked)))
    n_val = max(1, round(SPLIT_FRACTIONS["val"] * len(ranked)))
    out: dict[str, Split] = {}
    for k, asset_id in enumerate(ranked):
        out[asset_id] = "test" if k < n_test else "val" if k < n_test + n_val else "train"
    return out


def object_ids(family: Literal["rigid", "deform"], split: str = "all") -> list[str]:
    """Object ids of a family, optionally restricted to one split (``train|val|test|all``)."""
    ids = RIGID_IDS if family == "rigid" else DEFORM_IDS
    if split == "all":
        return list(ids)
    if split not in ("train", "val", "test"):
        raise MoreError(f"unknown split {split!r}; choose train, val, test or all")
    return [i for i in ids if split_of(i) == split]


@functools.lru_cache(maxsize=256)
def load_rigid(asset_id: str) -> RigidAsset:
    """Load, normalise and hull a rigid object (cached on disk and in memory)."""
    if asset_id.startswith(FILE_PREFIX["rigid"]):
        path = _file_of(asset_id, "rigid")
        mesh = _read_mesh(path, "rigid object")
        size = _check_extent(mesh, path, "rigid")
        _convex_hull(mesh, path)
        stem = f"file-{_file_digest(path)}"
    else:
        sources = _rigid_sources()
        if asset_id not in sources:
            raise MoreError(
                f"unknown rigid object id {asset_id!r} (see `more.sim.assets.RIGID_IDS`), "
                "or a mesh file"
            )
        size = _stable_uniform(asset_id, *RIGID_SIZE_RANGE_M)
        mesh = _load_source(sources[asset_id], asset_id)
        stem = asset_id.replace("/", "__")
    surface = _normalise(mesh, size)
    hull = surface.convex_hull
    if len(hull.vertices) > HULL_MAX_VERTICES:
        hull = _reduce_hull(hull, HULL_MAX_VERTICES)
    com = hull.center_mass if hull.is_volume else hull.vertices.mean(axis=0)
    surface.apply_translation(-com)
    hull.apply_translation(-com)
    path = cache_dir() / "hulls" / f"{stem}-v{PROCESSING_VERSION}.obj"
    if not path.exists():
        with atomic_path(path) as tmp:
            hull.export(tmp, file_type="obj")
    return RigidAsset(asset_id, surface, np.asarray(hull.vertices), path, size)


def _reduce_hull(hull: trimesh.Trimesh, n: int) -> trimesh.Trimesh:
    """Keep ``n`` hull vertices chosen by FPS (spread over the shape), re-hulled."""
    idx = fps_np(np.asarray(hull.vertices, dtype=np.float32), n)
    return trimesh.convex.convex_hull(hull.vertices[idx])


@functools.lru_cache(maxsize=64)
def load_deform(asset_id: str) -> DeformAsset:
    """Load a deformable object, tetrahedralising it on first use (cached as ``.vtk``)."""
    name = asset_id.removeprefix("deform/")
    if asset_id.startswith(FILE_PREFIX["deform"]):
        source = _file_of(asset_id, "deform")
        mesh = _read_mesh(source, "deformable object")
        size = _check_extent(mesh, source, "deform")
        name = f"file-{_file_digest(source)}"
    elif not asset_id.startswith("deform/") or name not in _DEFORM_SOURCES:
        raise MoreError(
            f"unknown deformable object id {asset_id!r} (see DEFORM_IDS), or a mesh file"
        )
    else:
        size = _stable_uniform(asset_id, *DEFORM_SIZE_RANGE_M)
        mesh = None
    path = cache_dir() / "tets" / f"{name}-v{PROCESSING_VERSION}.vtk"
    if not path.exists():
        if mesh is None:
            mesh = _load_source(_DEFORM_SOURCES[name], asset_id)
        surface = _normalise(mesh, size)
        nodes, tets = _tetrahedralise(surface, size, asset_id)
        with atomic_path(path) as tmp:
            write_vtk_tets(tmp, nodes, tets)
    # Always the file's nodes (9 significant digits), so a run that builds the cache
    # simulates exactly what every later run reads from it.
    nodes, tets = read_vtk_tets(path)
    faces = boundary_faces(nodes, tets)
    return DeformAsset(asset_id, nodes, tets, faces, path, size)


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
        mesh = _normalise(mesh, size)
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


def _tetrahedralise(
    mesh: trimesh.Trimesh, size: float, asset_id: str
) -> tuple[np.ndarray, np.ndarray]:
    """Tetrahedralise with tetgen, coarsening until the node count fits the FEM budget."""
    import tetgen

    last_error = ""
    for voxelise in (False, True):
        for target in DEFORM_TARGET_FACES:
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


@functools.lru_cache(maxsize=512)
def canonical_samples(asset_id: str, n: int) -> SurfaceSamples:
    """The ``n`` FPS surface points of an object in its rest/body frame, computed once.

    Episodes of the same object share this set (with a per-episode permutation),
    which keeps generation cheap: FPS over dense samples costs more than a rigid
    episode's physics.
    """
    rng = np.random.default_rng(_id_hash(f"samples:{asset_id}:{n}") % 2**32)
    if asset_id.startswith("rigid/"):
        s = load_rigid(asset_id).surface
        return sample_surface_fps(np.asarray(s.vertices), np.asarray(s.faces), n, rng)
    d = load_deform(asset_id)
    return sample_surface_fps(d.nodes, d.surface_faces, n, rng)


# --------------------------------------------------------------------------- tools


ToolKind = Literal["pushing", "holding", "lifting", "flattening"]


@dataclass(frozen=True)
class ToolPart:
    """A primitive of a tool, in the tool frame.

    ``shape`` is ``box`` (``size`` = half extents), ``cylinder`` (``size`` =
    (radius, half length, unused), axis along the part's local z) or ``mesh`` (a
    tool from a file; ``size`` = its bounding box's half extents, collision = its
    hull). ``finger`` is +1/-1 for the two gripper fingers, which slide along the
    tool's y axis by half the opening width; 0 for fixed parts.
    """

    shape: Literal["box", "cylinder", "mesh"]
    size: tuple[float, float, float]
    T_tool_part: tuple[tuple[float, ...], ...] = (
        (1.0, 0.0, 0.0, 0.0),
        (0.0, 1.0, 0.0, 0.0),
        (0.0, 0.0, 1.0, 0.0),
        (0.0, 0.0, 0.0, 1.0),
    )
    finger: int = 0
    mesh_file: str = ""
    """``mesh`` parts (a tool from a file): the mesh, in the part frame, metres."""
    hull_file: str = ""
    """``mesh`` parts: the mesh's convex hull as ``.obj``, what both backends collide with."""

    def mesh(self) -> trimesh.Trimesh:
        if self.shape == "mesh":
            m = _read_mesh(Path(self.mesh_file), "tool")
        elif self.shape == "box":
            m = trimesh.creation.box(2.0 * np.asarray(self.size))
        else:
            m = trimesh.creation.cylinder(
                radius=self.size[0], height=2.0 * self.size[1], sections=24
            )
        m.apply_transform(np.asarray(self.T_tool_part))
        return m


@dataclass(frozen=True)
class ToolAsset:
    """A tool: rigid parts in the tool frame. Convention: the tool's working face
    points along +x of the tool frame (pushers), or the fingers close along y (gripper),
    or the flat face points down along -z (plates, rollers, spatula)."""

    id: str
    kind: ToolKind
    parts: tuple[ToolPart, ...]
    description: str
    contact_offset: float = field(default=0.0)
    """Distance from the tool origin to its working face along the push axis, metres."""

    def part_poses(self, T_world_tool: np.ndarray, width: float = 0.0) -> list[np.ndarray]:
        """World pose (4x4) of each part; ``width`` is the gripper opening, metres."""
        poses = []
        for part in self.parts:
            T = np.asarray(part.T_tool_part, dtype=np.float64).copy()
            if part.finger:
                T[1, 3] += part.finger * width / 2.0
            poses.append(T_world_tool @ T)
        return poses


def _rot_x(angle: float) -> tuple[tuple[float, ...], ...]:
    c, s = np.cos(angle), np.sin(angle)
    return ((1.0, 0.0, 0.0, 0.0), (0.0, c, -s, 0.0), (0.0, s, c, 0.0), (0.0, 0.0, 0.0, 1.0))


FINGER_HALF = (0.008, 0.006, 0.025)
"""Half extents of one gripper finger (x, y, z), metres; fingers close along y."""

TOOLS: dict[str, ToolAsset] = {
    t.id: t
    for t in (
        ToolAsset(
            "tool/flat_pusher",
            "pushing",
            (ToolPart("box", (0.006, 0.035, 0.02)),),
            "flat plate pusher, face along +x",
            0.006,
        ),
        ToolAsset(
            "tool/cylinder_pusher",
            "pushing",
            (ToolPart("cylinder", (0.01, 0.025, 0.0)),),
            "vertical round pusher",
            0.01,
        ),
        ToolAsset(
            "tool/two_finger_gripper",
            "holding",
            (ToolPart("box", FINGER_HALF, finger=+1), ToolPart("box", FINGER_HALF, finger=-1)),
            "parallel two-finger gripper, fingers close along y",
        ),
        ToolAsset(
            "tool/spatula",
            "lifting",
            (ToolPart("box", (0.04, 0.03, 0.002)),),
            "thin horizontal blade, edge along +x",
            0.04,
        ),
        ToolAsset(
            "tool/plate",
            "flattening",
            (ToolPart("box", (0.05, 0.05, 0.005)),),
            "flat square plate, presses down along -z",
            0.005,
        ),
        ToolAsset(
            "tool/roller",
            "flattening",
            (ToolPart("cylinder", (0.015, 0.05, 0.0), _rot_x(np.pi / 2)),),
            "horizontal roller, axis along y",
            0.015,
        ),
        ToolAsset(
            "tool/blade_pusher",
            "pushing",
            (ToolPart("box", (0.003, 0.05, 0.015)),),
            "thin wide blade pusher, face along +x",
            0.003,
        ),
    )
}
TOOL_IDS: tuple[str, ...] = tuple(TOOLS)


def load_tool(tool_id: str) -> ToolAsset:
    """A library tool, or a tool from a mesh file (``tool/file:PATH``, see :func:`tool_file_id`)."""
    if tool_id.startswith(FILE_PREFIX["tool"]):
        return _file_tool(tool_id)
    if tool_id not in TOOLS:
        raise MoreError(
            f"unknown tool id {tool_id!r}; known: {', '.join(TOOL_IDS)}, or a mesh file"
        )
    return TOOLS[tool_id]


BASE_TOOL_IDS = (
    "tool/flat_pusher",
    "tool/cylinder_pusher",
    "tool/two_finger_gripper",
    "tool/spatula",
    "tool/plate",
    "tool/roller",
    "tool/blade_pusher",
)
"""The tools of generator versions 1-2 and of the tasks: always in the train split, so
every (regime, action) keeps a training tool and older datasets' tools stay seen."""
TOOL_HELD_OUT_PER_KIND = 6
"""A functional kind holds out one tool for test and one for val per this many tools."""


def tool_split_of(tool_id: str) -> Split:
    """The held-out split of a library tool: a fixed property of the library.

    Rule: within each functional kind, the tools other than :data:`BASE_TOOL_IDS` are
    ranked by a hash of their id; the first ``n // TOOL_HELD_OUT_PER_KIND`` (``n`` the
    kind's tool count) are test, the next as many val, the rest train. A tool's split
    depends only on the ids of its kind, never on list order.
    """
    if tool_id not in TOOLS:
        load_tool(tool_id)  # raises the unknown-id error
        raise MoreError(f"{tool_id}: a tool from a file has no split")
    return _tool_splits()[tool_id]


@functools.cache
def _tool_splits() -> dict[str, Split]:
    out: dict[str, Split] = {}
    for kind in ("pushing", "holding", "lifting", "flattening"):
        ids = [t for t in TOOL_IDS if TOOLS[t].kind == kind]
        k = len(ids) // TOOL_HELD_OUT_PER_KIND
        held = sorted(
            (t for t in ids if t not in BASE_TOOL_IDS),
            key=lambda t: hashlib.sha1(f"tool-split:{t}".encode()).hexdigest(),
        )
        for t in ids:
            out[t] = "train"
        for t in held[:k]:
            out[t] = "test"
        for t in held[k : 2 * k]:
            out[t] = "val"
    return out


def tool_ids(split: str = "all") -> list[str]:
    """Library tool ids, optionally restricted to one split (``train|val|test|all``)."""
    if split == "all":
        return list(TOOL_IDS)
    if split not in ("train", "val", "test"):
        raise MoreError(f"unknown split {split!r}; choose train, val, test or all")
    return [t for t in TOOL_IDS if tool_split_of(t) == split]


# --------------------------------------------------------------------------- your own meshes

FILE_PREFIX = {"rigid": "rigid/file:", "deform": "deform/file:", "tool": "tool/file:"}
"""Ids of assets read from a user's mesh file: the prefix, then the file's absolute path."""
MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")
"""Mesh formats read (through trimesh)."""
FILE_EXTENT_M = {"rigid": (0.05, 0.20), "deform": (0.05, 0.15), "tool": (0.01, 0.20)}
"""Largest bounding-box side a file's mesh may have, metres: the library's own ranges
(deformables smaller, for FEM), so a mesh in millimetres is caught."""


def _read_mesh(path: Path, what: str) -> trimesh.Trimesh:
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


def _file_of(asset_id: str, family: str) -> Path:
    return Path(asset_id.removeprefix(FILE_PREFIX[family]))


def _check_extent(mesh: trimesh.Trimesh, path: Path, family: str) -> float:
    lo, hi = FILE_EXTENT_M[family]
    size = float((mesh.bounds[1] - mesh.bounds[0]).max())
    if not lo <= size <= hi:
        raise MoreError(
            f"{path}: the mesh is {size:.4g} across; a {family} mesh must be {lo * 100:g}-"
            f"{hi * 100:g} cm across, in metres (a mesh in millimetres is 1000x too large)"
        )
    return size


def _convex_hull(mesh: trimesh.Trimesh, path: Path) -> trimesh.Trimesh:
    """The mesh's convex hull, what physics collides with; refused unless it has a volume."""
    try:
        hull = mesh.convex_hull
    except Exception:  # qhull raises on flat or degenerate input
        hull = None
    if hull is None or not hull.is_volume:
        raise MoreError(f"{path}: the mesh's convex hull encloses no volume (a flat mesh?)")
    return hull


def _file_digest(path: Path) -> str:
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
    _file_tool(tool_id)
    return tool_id


@functools.lru_cache(maxsize=16)
def _file_tool(tool_id: str) -> ToolAsset:
    path = _file_of(tool_id, "tool")
    mesh = _read_mesh(path, "tool")
    _check_extent(mesh, path, "tool")
    lo, hi = mesh.bounds
    if not ((lo <= 0.0) & (hi >= 0.0)).all():
        raise MoreError(
            f"{path}: the tool's origin lies outside its bounding box ({lo.round(4).tolist()} "
            f"to {hi.round(4).tolist()} m); model the tool around its own origin"
        )
    if hi[0] <= 0.0:
        raise MoreError(f"{path}: nothing of the tool lies ahead of its origin along +x")
    hull = _convex_hull(mesh, path)
    hull_path = cache_dir() / "hulls" / f"tool-{_file_digest(path)}-v{PROCESSING_VERSION}.obj"
    if not hull_path.exists():
        with atomic_path(hull_path) as tmp:
            hull.export(tmp, file_type="obj")
    half = tuple(float(v) for v in (hi - lo) / 2.0)
    part = ToolPart("mesh", (half[0], half[1], half[2]), mesh_file=str(path),
                    hull_file=str(hull_path))  # fmt: skip
    return ToolAsset(tool_id, "pushing", (part,), f"tool mesh {path.name}", float(hi[0]))


@functools.lru_cache(maxsize=64)
def tool_samples(tool_id: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` surface points of a tool, in the frames of its parts.

    Returns (points float64 (n, 3) in the part frame, part index int64 (n,)). Points
    are split over parts by area, each part's set chosen by FPS.
    """
    tool = load_tool(tool_id)
    meshes = []
    for part in tool.parts:
        m = part.mesh()
        m.apply_transform(np.linalg.inv(np.asarray(part.T_tool_part)))  # back to part frame
        meshes.append(m)
    areas = np.array([m.area for m in meshes])
    counts = np.floor(n * areas / areas.sum()).astype(int)
    counts[np.argmax(areas)] += n - counts.sum()
    rng = np.random.default_rng(_id_hash(f"tool:{tool_id}:{n}") % 2**32)
    pts, owner = [], []
    for k, (m, c) in enumerate(zip(meshes, counts, strict=True)):
        if c == 0:
            continue
        s = sample_surface_fps(np.asarray(m.vertices), np.asarray(m.faces), int(c), rng)
        pts.append(s.points)
        owner.append(np.full(int(c), k))
    return np.concatenate(pts), np.concatenate(owner)

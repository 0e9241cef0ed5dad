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

import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import trimesh

from more.core.errors import MoreError
from more.core.geometry_np import fps_np
from more.core.io import atomic_path
from more.sim import library, shapes
from more.sim.meshes import (  # noqa: F401 - re-exported
    DEFORM_MAX_NODES,
    DEFORM_TARGET_FACES,
    DENSE_SAMPLES_PER_POINT,
    PROCEDURAL_TARGET_FACES,
    PROCESSING_VERSION,
    SurfaceSamples,
    boundary_faces,
    cache_dir,
    normalise,
    pybullet_data_dir,
    read_vtk_tets,
    sample_surface,
    sample_surface_fps,
    tetrahedralise,
    write_vtk_tets,
)
from more.sim.sources import (  # noqa: F401 - re-exported
    DEFORM_SOURCES,
    N_RANDOM_URDFS,
    PRIMITIVES,
    load_source,
    rigid_sources,
)
from more.sim.tool_library import (  # noqa: F401 - re-exported: the public names live here
    BASE_TOOL_IDS,
    FINGER_HALF,
    TOOL_IDS,
    TOOLS,
    ToolAsset,
    ToolKind,
    ToolPart,
    tool_ids,
    tool_split_of,
    unknown_tool,
)
from more.sim.user_meshes import (  # noqa: F401 - re-exported
    FILE_EXTENT_M,
    FILE_PREFIX,
    MESH_SUFFIXES,
    check_extent,
    convex_hull,
    file_digest,
    file_of,
    file_tool,
    object_file_id,
    read_mesh,
    tool_file_id,
)

RIGID_SIZE_RANGE_M = (0.06, 0.15)
"""Largest bounding-box side of a rigid object, metres (inside the 5–20 cm the library
promises, and small enough for the tools to push)."""
DEFORM_SIZE_RANGE_M = (0.06, 0.10)
"""Largest side of a deformable object, metres; small keeps FEM stable and fast."""
HULL_MAX_VERTICES = 64
"""Convex-hull vertices kept for rigid collision (both backends collide with the hull)."""

Split = Literal["train", "val", "test"]
SPLIT_FRACTIONS = {"test": 0.1, "val": 0.1}
"""Share of the objects outside the held-out families held out one by one (each id's
split is drawn from a hash of the id)."""


def _id_hash(asset_id: str) -> int:
    return int.from_bytes(hashlib.sha1(asset_id.encode()).digest()[:8], "little")


def _stable_uniform(asset_id: str, lo: float, hi: float) -> float:
    return lo + (hi - lo) * (_id_hash(asset_id) % 10_000) / 9_999.0


RIGID_IDS: tuple[str, ...] = tuple(rigid_sources())
BASE_DEFORM_IDS: tuple[str, ...] = tuple(f"deform/{n}" for n in DEFORM_SOURCES)
"""The first 11 deformables (generator versions 1-2)."""
_PROCEDURAL = frozenset(shapes.candidate_ids())
"""Every procedural candidate (the build loads them all; only those that passed are listed)."""
_LIBRARY = [o for o in library.read_library() if o["passed"]]
DEFORM_IDS: tuple[str, ...] = BASE_DEFORM_IDS + tuple(str(o["id"]) for o in _LIBRARY)
_SLIPPERY = frozenset(str(o["id"]) for o in _LIBRARY if not o.get("graspable", True))


def library_digest() -> str:
    """12 hex digits naming what generation may draw: every object id with its split, the
    deformables whose grasp slips, and every tool id with its split. Datasets record it
    (``GenerateConfig.dataset_config``): a rebuilt ``sim/deform_library.json`` draws
    other shapes from the same seeds, so a folder begun on another library is refused."""
    lines = [f"{i} {split_of(i)}" for i in (*RIGID_IDS, *DEFORM_IDS)]
    lines += [f"slippery {i}" for i in sorted(_SLIPPERY)]
    lines += [f"{t} {tool_split_of(t)}" for t in TOOL_IDS]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()[:12]


def graspable(asset_id: str) -> bool:
    """False for a library shape whose check grasp slipped (a flat sheet, say): a deform_p
    episode of it is likely discarded as ``grasp_slip``."""
    return asset_id not in _SLIPPERY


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


HELD_OUT_FAMILIES: dict[str, tuple[str, ...]] = {
    "test": ("rigid/object", "deform/plush"),
    "val": ("rigid/toy", "deform/ring"),
}
"""Whole families held out: no member of one is ever in train. Test holds out the
everyday objects (mug, duck, teddy, bunny, torus, soccer ball) and the plush toys; val
the toys and the rings. The other families hold out single instances
(:data:`SPLIT_FRACTIONS`)."""


def object_family(asset_id: str) -> str:
    """``rigid/rand|prim|toy|object`` or ``deform/base|<procedural family>``."""
    name = asset_id.split("/", 1)[1]
    if asset_id.startswith("rigid/"):
        head = name.split("_", 1)[0]
        return f"rigid/{head}" if head in ("rand", "prim", "toy") else "rigid/object"
    return f"deform/{shapes.family_of(asset_id)}" if asset_id in _PROCEDURAL else "deform/base"


def split_of(asset_id: str) -> Split:
    """The held-out split of an object id: a fixed property of the library."""
    split = _splits(RIGID_IDS if asset_id.startswith("rigid/") else DEFORM_IDS).get(asset_id)
    if split is None:
        raise unknown_object(asset_id)
    return split


def unknown_object(asset_id: str, family: str | None = None) -> MoreError:
    """The error for an object id not in the library, naming the nearest ids (of
    ``family``, rigid or deform, when the caller needs one)."""
    import difflib

    if family is not None:
        ids = RIGID_IDS if family == "rigid" else DEFORM_IDS
        pool = ids
    else:
        ids = RIGID_IDS if asset_id.startswith("rigid/") else DEFORM_IDS
        pool = RIGID_IDS + DEFORM_IDS
    near = difflib.get_close_matches(asset_id, ids, n=4, cutoff=0.5)
    if not near:  # a bare name: try it under every prefix allowed
        near = difflib.get_close_matches(asset_id, pool, n=4, cutoff=0.3)
    hint = f"nearest: {', '.join(near)}" if near else "see RIGID_IDS and DEFORM_IDS"
    return MoreError(f"unknown object id {asset_id!r} ({hint}), or a mesh file")


@functools.cache
def _splits(ids: tuple[str, ...]) -> dict[str, Split]:
    out: dict[str, Split] = {}
    for split, families in HELD_OUT_FAMILIES.items():
        out.update({i: split for i in ids if object_family(i) in families})  # type: ignore[misc]
    # The other ids: a hash of the id alone picks the split, so that it never depends on
    # the order of the ids nor on which other shapes passed the library's checks.
    for asset_id in ids:
        if asset_id not in out:
            u = int(hashlib.sha1(f"split:{asset_id}".encode()).hexdigest()[:8], 16) / 2**32
            test, val = SPLIT_FRACTIONS["test"], SPLIT_FRACTIONS["val"]
            out[asset_id] = "test" if u < test else "val" if u < test + val else "train"
    return out


def object_ids(family: Literal["rigid", "deform"], split: str = "all") -> list[str]:
    """Object ids of a family, optionally restricted to one split (``train|val|test|all``)."""
    ids = RIGID_IDS if family == "rigid" else DEFORM_IDS
    if split == "all":
        return list(ids)
    if split not in ("train", "val", "test"):
        raise MoreError(f"unknown split {split!r}; choose train, val, test or all")
    splits = _splits(ids)
    return [i for i in ids if splits[i] == split]


@functools.lru_cache(maxsize=256)
def load_rigid(asset_id: str) -> RigidAsset:
    """Load, normalise and hull a rigid object (cached on disk and in memory)."""
    if asset_id.startswith(FILE_PREFIX["rigid"]):
        path = file_of(asset_id, "rigid")
        mesh = read_mesh(path, "rigid object")
        size = check_extent(mesh, path, "rigid")
        convex_hull(mesh, path)
        stem = f"file-{file_digest(path)}"
    else:
        sources = rigid_sources()
        if asset_id not in sources:
            raise unknown_object(asset_id)
        size = _stable_uniform(asset_id, *RIGID_SIZE_RANGE_M)
        mesh = load_source(sources[asset_id], asset_id)
        stem = asset_id.replace("/", "__")
    surface = normalise(mesh, size)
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
        source = file_of(asset_id, "deform")
        mesh = read_mesh(source, "deformable object")
        size = check_extent(mesh, source, "deform")
        name = f"file-{file_digest(source)}"
    elif asset_id in _PROCEDURAL:
        params = shapes.candidate_params(asset_id)
        size = float(str(params["size"]))
        mesh = None
    elif not asset_id.startswith("deform/") or name not in DEFORM_SOURCES:
        raise unknown_object(asset_id)
    else:
        size = _stable_uniform(asset_id, *DEFORM_SIZE_RANGE_M)
        mesh = None
    path = cache_dir() / "tets" / f"{name}-v{PROCESSING_VERSION}.vtk"
    if not path.exists():
        if mesh is None and asset_id in _PROCEDURAL:
            mesh = shapes.build_surface(shapes.family_of(asset_id), params)
        elif mesh is None:
            mesh = load_source(DEFORM_SOURCES[name], asset_id)
        surface = normalise(mesh, size)
        targets = PROCEDURAL_TARGET_FACES if asset_id in _PROCEDURAL else DEFORM_TARGET_FACES
        nodes, tets = tetrahedralise(surface, size, asset_id, targets)
        with atomic_path(path) as tmp:
            write_vtk_tets(tmp, nodes, tets)
    # Always the file's nodes (9 significant digits), so a run that builds the cache
    # simulates exactly what every later run reads from it.
    try:
        nodes, tets = read_vtk_tets(path)
    except (MoreError, OSError) as exc:
        raise MoreError(
            f"{asset_id}: the cached tet mesh {path} cannot be read ({exc}); delete the file "
            "and it is rebuilt on next use (or `more sim library --rebuild`)"
        ) from None
    faces = boundary_faces(nodes, tets)
    return DeformAsset(asset_id, nodes, tets, faces, path, size)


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


def load_tool(tool_id: str) -> ToolAsset:
    """A library tool, or a tool from a mesh file (``tool/file:PATH``, see :func:`tool_file_id`)."""
    if tool_id.startswith(FILE_PREFIX["tool"]):
        return file_tool(tool_id)
    if tool_id not in TOOLS:
        raise unknown_tool(tool_id)
    return TOOLS[tool_id]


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

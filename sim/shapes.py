"""Procedural deformable shapes: the families the deformable library is drawn from.

Each candidate is ``deform/<family>_<k:03d>``; its parameters are drawn from
``SeedSequence([LIBRARY_SEED, family code, k])``, so the library is the same on
every machine. :func:`build_surface` turns a candidate's parameters into a
watertight triangle surface (any scale: :mod:`more.sim.assets` normalises it to
the candidate's ``size`` and tetrahedralises it).

Families:

- ``superellipsoid``: ``|x/a|^(2/e2) + |y/b|^(2/e2))^(e2/e1) + |z/c|^(2/e1) = 1``,
  from pillows and cubes with rounded edges (small exponents) to lens and star-ish
  shapes (exponents near 2);
- ``blob``: a sphere whose radius is a random field of Gaussian bumps and dents;
- ``limb``: a chain of capsules along a random bent path (arms, tails, sausages);
- ``plush``: a body with a head and four or five capsule limbs (plush toys);
- ``ring``: tori, from fat doughnuts to thin rings, elliptic sections, oval centre lines;
- ``slab``: rounded boxes a quarter to a half as thick as they are wide;
- ``sheet``: thin rounded plates (5-10 % as thick as wide);
- ``pbmesh``: meshes of pybullet_data (robot links, toys, stones, random URDF objects),
  stretched along its axes.

Signed-distance families are surfaced by marching cubes (scikit-image) on a grid
around the shape, which gives a closed, consistently wound mesh.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import trimesh

LIBRARY_SEED = 20
"""Seed of the procedural library (changing it changes every procedural object)."""
FAMILY_COUNTS = {
    "superellipsoid": 60,
    "blob": 60,
    "limb": 40,
    "plush": 40,
    "ring": 40,
    "slab": 35,
    "sheet": 30,
    "pbmesh": 45,
}
"""Candidates per family; those failing the library build's checks are left out."""
FAMILY_CODE = {name: k for k, name in enumerate(FAMILY_COUNTS)}
SIZE_RANGE_M = {
    "superellipsoid": (0.06, 0.13),
    "blob": (0.06, 0.13),
    "limb": (0.08, 0.14),
    "plush": (0.08, 0.14),
    "ring": (0.07, 0.13),
    "slab": (0.07, 0.14),
    "sheet": (0.08, 0.14),
    "pbmesh": (0.06, 0.13),
}
"""Largest bounding-box side per family, metres (larger than the first 11, 6-10 cm, so
pushes bend them)."""
GRID = 40
"""Marching-cubes samples along the longest side of a signed-distance shape."""
PBMESH_VOXELS = 16
"""Voxels along a pybullet_data mesh's longest side (finer ones exceed the node budget)."""

PBMESH_FILES = (
    "a1/meshes/calf.obj",
    "a1/meshes/hip.obj",
    "a1/meshes/trunk.obj",
    "aliengo/meshes/thigh.obj",
    "domino/domino.obj",
    "duck_vhacd.obj",
    "jenga/jenga.obj",
    "kuka_iiwa/meshes/link_1.obj",
    "kuka_iiwa/meshes/link_3.obj",
    "kuka_iiwa/meshes/link_5.obj",
    "laikago/chassis_zup_lores.obj",
    "laikago/lower_leg3_lores.obj",
    "laikago/upper_leg_left_lores.obj",
    "lego/lego.obj",
    "mini_cheetah/meshes/mini_body.obj",
    "mini_cheetah/meshes/mini_upper_link.obj",
    "objects/mug.obj",
    "quadruped/tmotor3.obj",
    "racecar/meshes/cone.obj",
    "racecar/meshes/left_front_wheel.obj",
    "soccerball.obj",
    "stone.obj",
    "toys/shape_sorter.obj",
    "franka_panda/meshes/collision/hand.obj",
    "franka_panda/meshes/collision/link2.obj",
)
"""pybullet_data meshes the ``pbmesh`` family draws from (besides random URDF objects)."""


def _pow(x: np.ndarray, y: float | np.ndarray) -> np.ndarray:
    """``x ** y`` elementwise through the C library's ``pow``, the same on every x86 CPU.

    numpy computes fractional powers (and ``exp``) with AVX512 kernels where the CPU has
    them, and those differ from the C library's in the last bit. The quadric
    decimation and tetgen turn a last-bit difference of a surface into another mesh:
    on an AVX512 machine, 102 of 337 library shapes came out with other node counts
    than the library was built with. Scalar calls on a few hundred vertices cost
    nothing next to the meshing.
    """
    out = np.frompyfunc(math.pow, 2, 1)(np.asarray(x, np.float64), y)
    return np.asarray(out, dtype=np.float64)


def _exp(x: np.ndarray) -> np.ndarray:
    """``exp`` elementwise through the C library, for the reason :func:`_pow` gives."""
    return np.asarray(np.frompyfunc(math.exp, 1, 1)(np.asarray(x, np.float64)), np.float64)


def candidate_ids() -> list[str]:
    """Every procedural candidate id, family by family."""
    return [f"deform/{fam}_{k:03d}" for fam, n in FAMILY_COUNTS.items() for k in range(n)]


def family_of(asset_id: str) -> str:
    """The family of a procedural id (``deform/blob_007`` -> ``blob``)."""
    return asset_id.removeprefix("deform/").rsplit("_", 1)[0]


def candidate_params(asset_id: str) -> dict[str, object]:
    """The parameters of a candidate, drawn from its seed (JSON-friendly values)."""
    family = family_of(asset_id)
    k = int(asset_id.rsplit("_", 1)[1])
    rng = np.random.default_rng(np.random.SeedSequence([LIBRARY_SEED, FAMILY_CODE[family], k]))
    params = _DRAW[family](rng)
    params["size"] = float(rng.uniform(*SIZE_RANGE_M[family]))
    return {key: _plain(v) for key, v in params.items()}


def _plain(v: object) -> object:
    if isinstance(v, np.ndarray):
        return np.round(v, 6).tolist()
    if isinstance(v, float | np.floating):
        return round(float(v), 6)
    return v


def build_surface(family: str, params: dict[str, object]) -> trimesh.Trimesh:
    """A watertight surface of the shape (arbitrary scale)."""
    return _BUILD[family](params)


# --------------------------------------------------------------------------- draws


def _draw_superellipsoid(rng: np.random.Generator) -> dict[str, object]:
    return {
        "radii": rng.uniform(0.45, 1.0, 3),
        "e1": float(rng.uniform(0.3, 1.6)),
        "e2": float(rng.uniform(0.3, 1.6)),
    }


def _draw_blob(rng: np.random.Generator) -> dict[str, object]:
    n = int(rng.integers(3, 9))
    centres = rng.normal(size=(n, 3))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    return {
        "centres": centres,
        "amplitudes": rng.uniform(-0.25, 0.45, n),
        "widths": rng.uniform(0.35, 0.8, n),
        "stretch": rng.uniform(0.6, 1.0, 3),
    }


def _draw_limb(rng: np.random.Generator) -> dict[str, object]:
    n = int(rng.integers(2, 5))
    heading, points = 0.0, [np.zeros(3)]
    for _ in range(n):
        heading += rng.uniform(-0.9, 0.9)
        step = rng.uniform(0.8, 1.4)
        points.append(points[-1] + step * np.array([np.cos(heading), np.sin(heading), 0.0]))
    return {"points": np.array(points), "radii": rng.uniform(0.3, 0.6, n + 1)}


def _draw_plush(rng: np.random.Generator) -> dict[str, object]:
    n_limbs = int(rng.integers(4, 6))
    angles = np.sort(rng.uniform(0, 2 * np.pi, n_limbs))
    return {
        "body": rng.uniform(0.8, 1.2, 3) * np.array([1.0, 0.8, 0.7]),
        "head": float(rng.uniform(0.45, 0.7)),
        "limb_angles": angles,
        "limb_length": rng.uniform(0.6, 1.1, n_limbs),
        "limb_radius": float(rng.uniform(0.22, 0.35)),
    }


def _draw_ring(rng: np.random.Generator) -> dict[str, object]:
    return {
        "minor": float(rng.uniform(0.18, 0.45)),  # tube radius / major radius
        "section": float(rng.uniform(0.6, 1.6)),  # tube height / tube width
        "oval": float(rng.uniform(0.7, 1.0)),  # centre line: y semi-axis / x semi-axis
    }


def _draw_slab(rng: np.random.Generator) -> dict[str, object]:
    return {
        "dims": [1.0, float(rng.uniform(0.5, 1.0)), float(rng.uniform(0.25, 0.5))],
        "round": float(rng.uniform(0.1, 0.5)),
    }


def _draw_sheet(rng: np.random.Generator) -> dict[str, object]:
    return {
        "dims": [1.0, float(rng.uniform(0.5, 1.0)), float(rng.uniform(0.05, 0.1))],
        "round": float(rng.uniform(0.3, 0.9)),
    }


def _draw_pbmesh(rng: np.random.Generator) -> dict[str, object]:
    if rng.random() < 0.5:
        ref = PBMESH_FILES[int(rng.integers(len(PBMESH_FILES)))]
    else:
        i = int(rng.integers(1000))
        ref = f"random_urdfs/{i:03d}/{i:03d}.obj"
    return {"file": ref, "stretch": rng.uniform(0.7, 1.0, 3)}


_DRAW: dict[str, Callable[[np.random.Generator], dict[str, object]]] = {
    "superellipsoid": _draw_superellipsoid,
    "blob": _draw_blob,
    "limb": _draw_limb,
    "plush": _draw_plush,
    "ring": _draw_ring,
    "slab": _draw_slab,
    "sheet": _draw_sheet,
    "pbmesh": _draw_pbmesh,
}


# --------------------------------------------------------------------------- surfaces


def _radial(radius: Callable[[np.ndarray], np.ndarray]) -> trimesh.Trimesh:
    """A star-shaped surface: the unit icosphere with each vertex at ``radius(direction)``."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    d = np.asarray(sphere.vertices)
    return trimesh.Trimesh(d * radius(d)[:, None], sphere.faces, process=True)


def _superellipsoid(p: dict) -> trimesh.Trimesh:
    a, b, c = p["radii"]
    e1, e2 = p["e1"], p["e2"]

    def radius(d: np.ndarray) -> np.ndarray:
        # f is homogeneous of degree 2/e1 along a ray, so f(t d) = 1 at t = f(d)^(-e1/2).
        xy = _pow(_pow(np.abs(d[:, 0] / a), 2 / e2) + _pow(np.abs(d[:, 1] / b), 2 / e2), e2 / e1)
        f = xy + _pow(np.abs(d[:, 2] / c), 2 / e1)
        return _pow(f, -e1 / 2)

    return _radial(radius)


def _blob(p: dict) -> trimesh.Trimesh:
    c, amp, w = np.asarray(p["centres"]), np.asarray(p["amplitudes"]), np.asarray(p["widths"])

    def radius(d: np.ndarray) -> np.ndarray:
        sq = ((d[:, None, :] - c[None]) ** 2).sum(-1)
        return np.maximum(1.0 + (amp * _exp(-sq / (2 * w**2))).sum(1), 0.4)

    mesh = _radial(radius)
    mesh.apply_scale(p["stretch"])
    return mesh


def _capsules(segments: list[tuple[np.ndarray, np.ndarray, float, float]]) -> Callable:
    """Signed distance of a union of tapered capsules (a, b, radius at a, radius at b)."""

    def sdf(q: np.ndarray) -> np.ndarray:
        out = np.full(len(q), np.inf)
        for a, b, ra, rb in segments:
            ab = b - a
            t = np.clip(((q - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
            dist = np.linalg.norm(q - (a + t[:, None] * ab), axis=1) - (ra + t * (rb - ra))
            out = np.minimum(out, dist)
        return out

    return sdf


def _marching(sdf: Callable, lo: np.ndarray, hi: np.ndarray) -> trimesh.Trimesh:
    """The zero level set of ``sdf`` inside the box ``lo``-``hi`` (padded), by marching cubes."""
    from skimage.measure import marching_cubes

    pitch = float((hi - lo).max()) / GRID
    lo, hi = lo - 2 * pitch, hi + 2 * pitch
    axes = [np.arange(lo[i], hi[i] + pitch, pitch) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    values = sdf(grid.reshape(-1, 3)).reshape(grid.shape[:3])
    verts, faces, _, _ = marching_cubes(values, level=0.0, spacing=(pitch,) * 3)
    mesh = trimesh.Trimesh(verts + lo, faces, process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh


def _limb(p: dict) -> trimesh.Trimesh:
    pts, r = np.asarray(p["points"]), np.asarray(p["radii"])
    segs = [(pts[i], pts[i + 1], r[i], r[i + 1]) for i in range(len(pts) - 1)]
    return _marching(_capsules(segs), pts.min(0) - r.max(), pts.max(0) + r.max())


def _plush(p: dict) -> trimesh.Trimesh:
    body = np.asarray(p["body"])
    head, lr = float(p["head"]), float(p["limb_radius"])
    head_c = np.array([0.0, 0.0, body[2] + 0.6 * head])
    segs = [(head_c, head_c, head, head)]
    for ang, length in zip(p["limb_angles"], p["limb_length"], strict=True):
        root = 0.7 * body * np.array([np.cos(ang), np.sin(ang), -0.3])
        tip = root + length * np.array([np.cos(ang), np.sin(ang), -0.25])
        segs.append((root, tip, lr, 0.8 * lr))
    capsules = _capsules(segs)

    def sdf(q: np.ndarray) -> np.ndarray:
        ellipsoid = (np.linalg.norm(q / body, axis=1) - 1.0) * body.min()
        return np.minimum(ellipsoid, capsules(q))

    reach = body.max() + max(p["limb_length"]) + lr
    return _marching(sdf, np.array([-reach, -reach, -reach]), np.array([reach, reach, reach]))


def _ring(p: dict) -> trimesh.Trimesh:
    minor, section, oval = float(p["minor"]), float(p["section"]), float(p["oval"])

    def sdf(q: np.ndarray) -> np.ndarray:
        # Distance to an oval centre line (approximate, exact for a circle), then to
        # an elliptic tube section of half width ``minor`` and half height ``minor*section``.
        rho = np.linalg.norm(q[:, :2] / [1.0, oval], axis=1) - 1.0
        rho *= np.where(np.abs(q[:, 1]) > np.abs(q[:, 0]), oval, 1.0)
        return np.sqrt(rho**2 + (q[:, 2] / section) ** 2) - minor

    h = minor * section
    return _marching(
        sdf, np.array([-1 - minor, -oval - minor, -h]), np.array([1 + minor, oval + minor, h])
    )


SHEET_CELLS = 10
"""Grid cells along the longest side of a slab or sheet's structured tet mesh."""
_KUHN = ((0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7))
"""The six tetrahedra of a cube along its 0-7 diagonal (corner bit i = step along axis i);
every cube of a grid split alike gives a conforming mesh."""


def box_tets(p: dict) -> tuple[np.ndarray, np.ndarray]:
    """A slab or sheet meshed directly: a structured grid of cubes, six tets each, with its
    outline rounded into a superellipse (tetgen would need hundreds of nodes across a
    thin plate to meet its quality bound)."""
    dims = np.asarray(p["dims"], dtype=np.float64)
    n = np.maximum(1, np.round(SHEET_CELLS * dims / dims.max())).astype(int)
    n[2] = max(n[2], 2 if dims[2] / dims.max() > 0.2 else 1)
    axes = [np.linspace(-0.5, 0.5, k + 1) for k in n]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    # Square -> superellipse: scale each in-plane point by |.|_inf / |.|_q (q = 2 is an
    # ellipse, large q keeps the corners); z is left alone.
    q = 2.0 + 8.0 * (1.0 - float(p["round"]))
    uv = 2.0 * grid[:, :2]
    inf = np.abs(uv).max(1)
    lq = _pow(_pow(np.abs(uv), q).sum(1), 1.0 / q)
    grid[:, :2] *= np.where(lq > 0, inf / np.maximum(lq, 1e-12), 1.0)[:, None]
    nodes = grid * dims
    idx = np.arange(len(grid)).reshape(*(n + 1))
    tets = []
    for i, j, k in np.ndindex(*n):
        corner = [idx[i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1)] for c in range(8)]
        tets += [[corner[a] for a in t] for t in _KUHN]
    tet = np.asarray(tets, dtype=np.int64)
    e = nodes[tet]
    vol = np.einsum("ij,ij->i", np.cross(e[:, 1] - e[:, 0], e[:, 2] - e[:, 0]), e[:, 3] - e[:, 0])
    tet[vol < 0] = tet[vol < 0][:, [0, 2, 1, 3]]
    return nodes, tet


def _rounded_box(p: dict) -> trimesh.Trimesh:
    from more.sim.meshes import boundary_faces

    nodes, tets = box_tets(p)
    return trimesh.Trimesh(nodes, boundary_faces(nodes, tets), process=False)


def _pbmesh(p: dict) -> trimesh.Trimesh:
    from scipy.ndimage import gaussian_filter
    from skimage.measure import marching_cubes

    from more.sim.meshes import pybullet_data_dir

    mesh = trimesh.load(pybullet_data_dir() / str(p["file"]), force="mesh", process=True)
    assert isinstance(mesh, trimesh.Trimesh)  # force="mesh" gives one mesh
    mesh.apply_scale(p["stretch"])
    # Link meshes are open or self-intersecting soups: voxelise and fill them, then blur
    # the occupancy so that thin features (which tetgen meshes with hundreds of nodes)
    # melt into the body, and re-surface at the half level.
    pitch = float((mesh.bounds[1] - mesh.bounds[0]).max()) / PBMESH_VOXELS
    occupancy = np.pad(mesh.voxelized(pitch=pitch).fill().matrix.astype(float), 3)
    smooth = gaussian_filter(occupancy, sigma=1.0)
    verts, faces, _, _ = marching_cubes(smooth, level=0.5, spacing=(pitch,) * 3)
    out = trimesh.Trimesh(verts, faces, process=True)
    trimesh.repair.fix_normals(out)
    return out


_BUILD: dict[str, Callable[[dict], trimesh.Trimesh]] = {
    "superellipsoid": _superellipsoid,
    "blob": _blob,
    "limb": _limb,
    "plush": _plush,
    "ring": _ring,
    "slab": _rounded_box,
    "sheet": _rounded_box,
    "pbmesh": _pbmesh,
}

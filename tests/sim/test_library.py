"""The deformable library: the shipped build, its determinism, its checks, its split."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import trimesh

from more.core.errors import MoreError
from more.sim import assets as A
from more.sim import library as L
from more.sim import shapes as S
from tests.sim.conftest import outputs_with_and_without_avx512

SHIPPED = L.read_library()
PASSED = [o for o in SHIPPED if o["passed"]]


def test_the_shipped_library_lists_every_candidate_with_its_outcome() -> None:
    assert [o["id"] for o in SHIPPED] == sorted(S.candidate_ids()) and len(SHIPPED) >= 330
    assert A.DEFORM_IDS == A.BASE_DEFORM_IDS + tuple(o["id"] for o in PASSED)
    for o in SHIPPED:
        # the parameters are the seed's: anyone regenerates the same shape
        assert o["params"] == S.candidate_params(str(o["id"])), o["id"]
        assert o["family"] == S.family_of(str(o["id"]))
        assert bool(o["reason"]) != bool(o["passed"]), o  # a failure says why
        assert o["fem_nodes"] <= A.DEFORM_MAX_NODES
    assert set(Counter(o["family"] for o in PASSED)) == set(S.FAMILY_COUNTS)


def test_the_library_holds_300_checked_deformables() -> None:
    # 13 pybullet_data-mesh candidates are not checked yet: pybullet's loadSoftBody did
    # not return on them (docs/simulation.md); an unchecked candidate is never used.
    unchecked = {o["id"] for o in SHIPPED if o["reason"] == L.UNCHECKED}
    assert all(i.startswith("deform/pbmesh_") for i in unchecked)
    assert not unchecked & set(A.DEFORM_IDS)
    assert len(A.DEFORM_IDS) - len(A.BASE_DEFORM_IDS) >= 300
    assert len(A.object_ids("deform", "test")) >= 30 and len(A.object_ids("deform", "val")) >= 30


def test_shapes_are_deterministic_from_the_seed() -> None:
    for family in S.FAMILY_COUNTS:
        i = f"deform/{family}_001"
        a = S.build_surface(family, S.candidate_params(i))
        b = S.build_surface(family, S.candidate_params(i))
        assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert S.candidate_params("deform/blob_003") != S.candidate_params("deform/blob_004")


@pytest.mark.slow
@pytest.mark.parametrize("family", list(S.FAMILY_COUNTS))
def test_one_shape_per_family_is_a_closed_mesh_within_the_budget(family: str) -> None:
    o = next(o for o in PASSED if o["family"] == family)
    d = A.load_deform(str(o["id"]))
    assert 40 <= len(d.nodes) == o["fem_nodes"] <= A.DEFORM_MAX_NODES
    surface = d.surface
    assert surface.is_watertight and surface.volume > 0  # closed, wound outward
    # every tet has a volume (a flat one would blow up in FEM), and they fill the surface
    e = d.nodes[d.tets]
    cross = np.cross(e[:, 1] - e[:, 0], e[:, 2] - e[:, 0])
    vol = np.abs(np.einsum("ij,ij->i", cross, e[:, 3] - e[:, 0])) / 6
    assert vol.min() > 0 and vol.sum() == pytest.approx(surface.volume, rel=1e-6)
    # the surface is scaled to the size; decimating it to tetgen's triangle budget pulls
    # the extreme vertices of curved shapes in by a few percent
    assert np.ptp(d.nodes, axis=0).max() == pytest.approx(o["params"]["size"], rel=0.05)


@pytest.mark.slow
def test_check_reruns_the_stability_checks_and_agrees_with_the_shipped_outcome() -> None:
    # one that passed and one that failed: the checks run afresh in pybullet
    failed = [o for o in SHIPPED if not o["passed"] and o["fem_nodes"]]
    for o in [PASSED[0], *failed[:1]]:
        fresh = L.check_candidate(str(o["id"])).as_json()
        assert L.compare(SHIPPED, [fresh]) == [], (o, fresh)


@pytest.mark.slow  # two candidates' checks in FEM, about 15 s
def test_the_build_resumes_from_its_cache_and_kills_a_stuck_check(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MORE_CACHE_DIR", str(tmp_path))  # the worker processes inherit it
    small = [str(o["id"]) for o in sorted(PASSED, key=lambda o: (o["fem_nodes"], o["id"]))]
    a, b, c = small[:3]
    first, _ = L.build([a], progress=False)
    assert L.compare(SHIPPED, first) == [] and first[0]["passed"]
    stamp = L._cache_path(a).stat().st_mtime_ns
    out, _ = L.build([b, a], progress=False)
    assert L._cache_path(a).stat().st_mtime_ns == stamp  # read back, not rerun
    assert [o["id"] for o in out] == sorted([a, b]) and L.compare(SHIPPED, out) == []
    L.write_library(out, tmp_path / "lib.json")
    assert L.read_library(tmp_path / "lib.json") == out
    # A check still running at the time limit is killed and left out with its reason
    # (cached: a rebuild does not sit in it again; --check reruns it).
    monkeypatch.setattr(L, "CHECK_TIMEOUT_S", 0.5)
    out, seconds = L.build([c], progress=False)
    assert out[0]["reason"] == "timed out after 0.5 s: stuck in pybullet" and not out[0]["passed"]
    assert json.loads(L._cache_path(c).read_text()) == out[0] and seconds < 20


@pytest.mark.slow  # ~20 s: every coarsening and the voxelised fallback are tried
def test_a_mesh_tetgen_cannot_mesh_is_reported_and_nothing_is_written(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MORE_CACHE_DIR", str(tmp_path / "cache"))
    # a 14 cm x 14 cm sheet 1 mm thick: no mesh of it fits the node budget
    path = tmp_path / "foil.obj"
    trimesh.creation.box((0.14, 0.14, 0.001)).export(path)
    with pytest.raises(MoreError, match="cannot build a small tetrahedral mesh"):
        A.object_file_id(path, "deform")
    assert not list((tmp_path / "cache").rglob("*.vtk"))  # never half-written


def test_a_damaged_cache_file_names_itself_and_the_fix(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MORE_CACHE_DIR", str(tmp_path))
    A.load_deform.cache_clear()
    try:
        vtk = A.load_deform("deform/sphere").vtk_path
        vtk.write_text("# vtk DataFile Version 2.0\nPOINTS 12 double\n0 0")
        A.load_deform.cache_clear()
        with pytest.raises(MoreError, match=f"{vtk}.*delete the file and it is rebuilt"):
            A.load_deform("deform/sphere")
    finally:
        A.load_deform.cache_clear()
    bad = tmp_path / "lib.json"
    bad.write_text(json.dumps({"header": {}}))
    with pytest.raises(MoreError, match=f"{bad}.*more sim library"):
        L.read_library(bad)


def test_unknown_objects_name_the_nearest_ids() -> None:
    with pytest.raises(MoreError, match="nearest: deform/teddy"):
        A.load_deform("deform/tedy")
    with pytest.raises(MoreError, match="nearest: rigid/mug"):
        A.load_rigid("rigid/mugg")
    good = str(PASSED[0]["id"])  # e.g. deform/blob_000, asked as deform/bolb_000
    fam = S.family_of(good)
    with pytest.raises(MoreError, match=f"nearest: {good}"):
        A.split_of(good.replace(fam, fam[0] + fam[2] + fam[1] + fam[3:]))


def test_held_out_objects_are_many_and_whole_families_never_reach_train() -> None:
    from more.sim import generate as G

    for family in ("rigid", "deform"):
        parts = {s: set(A.object_ids(family, s)) for s in ("train", "val", "test")}
        if family == "rigid":  # deformables: test_the_library_holds_300_checked_deformables
            assert len(parts["test"]) >= 30 and len(parts["val"]) >= 30
        fams = {s: {A.object_family(i) for i in ids} for s, ids in parts.items()}
        for split, held in A.HELD_OUT_FAMILIES.items():
            mine = [f for f in held if f.startswith(family)]
            assert mine and set(mine) <= fams[split]
            assert not set(mine) & (fams["train"] | fams[{"test": "val", "val": "test"}[split]])
        # single instances are held out of the other families as well
        assert fams["test"] - set(A.HELD_OUT_FAMILIES["test"]) and fams["val"] - set(
            A.HELD_OUT_FAMILIES["val"]
        )
    # through the generator's own draw: a train dataset never sees a held-out object
    held = {i for f in ("rigid", "deform") for s in ("val", "test") for i in A.object_ids(f, s)}
    for regime in ("rigid_np", "deform_np", "deform_p"):
        spec = G.EpisodeSpec(regime, "pybullet", 0, 20, 16, 8, 20.0, "train")
        drawn = {G._draw(spec, np.random.default_rng(j)).object_id for j in range(400)}
        assert drawn and not drawn & held, regime


_SURFACE_DIGESTS = """
import hashlib, sys
import numpy as np
from more.sim import shapes as S
for i in sys.argv[1:]:
    p = S.candidate_params(i)
    if S.family_of(i) in ("slab", "sheet"):
        v = S.box_tets(p)[0]
    else:
        v = np.asarray(S.build_surface(S.family_of(i), p).vertices)
    print(i, hashlib.sha256(np.ascontiguousarray(v, np.float64).tobytes()).hexdigest())
"""


@pytest.mark.slow  # three interpreters that import trimesh, a few seconds
def test_the_shapes_do_not_depend_on_numpys_cpu_kernels() -> None:
    # numpy's AVX512 kernels round fractional powers and exponentials differently from
    # the C library in the last bit, and the meshing turns that into other meshes. With
    # those kernels turned off, every family's vertices must come out bit for bit the
    # same (on a CPU without AVX512 both runs take the same path).
    ids = [f"deform/{f}_{k:03d}" for f in S.FAMILY_COUNTS if f != "pbmesh" for k in (0, 7)]
    on, off = outputs_with_and_without_avx512(_SURFACE_DIGESTS, ids)
    assert on == off and on.count("\n") == len(ids)


def test_a_cached_check_belongs_to_its_meshes(monkeypatch: pytest.MonkeyPatch) -> None:
    """A PROCESSING_VERSION bump (meshes rebuilt) gives every candidate a new cache key:
    a resumed library build read the old meshes' outcomes (the check's own version alone
    keyed them)."""
    from more.sim import meshes

    before = L._cache_path("deform/bunny")
    monkeypatch.setattr(meshes, "PROCESSING_VERSION", meshes.PROCESSING_VERSION + 1)
    assert L._cache_path("deform/bunny") != before

"""The asset library: counts, stable ids, normalisation, the held-out split, tet meshes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from more.core.errors import MoreError
from more.sim import assets as A


def test_library_has_the_promised_variety() -> None:
    assert len(set(A.RIGID_IDS)) == len(A.RIGID_IDS) >= 300
    assert len(set(A.DEFORM_IDS)) == len(A.DEFORM_IDS) > 11  # >= 300: test_library.py
    assert len(A.TOOL_IDS) >= 30
    kinds = {A.load_tool(t).kind for t in A.TOOL_IDS}
    assert kinds == {"pushing", "holding", "lifting", "flattening"}


def test_ids_are_stable_strings() -> None:
    # Ids are part of every dataset: renaming one would orphan recorded episodes.
    assert A.RIGID_IDS[0] == "rigid/rand_000" and A.RIGID_IDS[999] == "rigid/rand_999"
    assert "deform/sphere" in A.DEFORM_IDS and "tool/two_finger_gripper" in A.TOOL_IDS
    # the first 11 deformables and 7 tools keep their ids (tasks and old datasets use them)
    assert A.DEFORM_IDS[:11] == A.BASE_DEFORM_IDS and A.TOOL_IDS[:7] == A.BASE_TOOL_IDS
    assert "deform/teddy" in A.BASE_DEFORM_IDS and "tool/blade_pusher" in A.BASE_TOOL_IDS


def test_split_is_stable_disjoint_and_covers_each_family() -> None:
    for family in ("rigid", "deform"):
        parts = {s: set(A.object_ids(family, s)) for s in ("train", "val", "test")}
        assert all(parts.values()), parts
        assert not (
            parts["train"] & parts["val"]
            or parts["train"] & parts["test"]
            or parts["val"] & parts["test"]
        )
        assert set.union(*parts.values()) == set(A.object_ids(family))
    # The split depends on the id alone, not on the order ids are listed in.
    assert A.split_of("rigid/rand_123") == A._splits(tuple(reversed(A.RIGID_IDS)))["rigid/rand_123"]


@pytest.mark.parametrize("asset_id", [*A.RIGID_IDS[1000:], *A.RIGID_IDS[:1000:97]])
def test_rigid_objects_are_normalised_and_centred(asset_id: str) -> None:
    asset = A.load_rigid(asset_id)
    extent = asset.surface.bounds[1] - asset.surface.bounds[0]
    assert 0.05 <= extent.max() <= 0.20
    assert np.isclose(extent.max(), asset.size, rtol=1e-6)
    hull = trimesh.Trimesh(asset.hull_vertices).convex_hull
    # Every sampled object's hull encloses a volume, and the body frame is the hull's
    # centre of mass (what physics uses); a flat hull would have no mass to simulate.
    assert hull.is_volume, asset_id
    assert np.allclose(hull.center_mass, 0.0, atol=1e-6)
    assert asset.hull_path.exists()


@pytest.mark.parametrize("asset_id", A.BASE_DEFORM_IDS)  # the rest: tests/sim/test_library.py
def test_deformables_have_small_closed_tet_meshes(asset_id: str) -> None:
    d = A.load_deform(asset_id)
    assert 40 <= len(d.nodes) <= A.DEFORM_MAX_NODES
    assert d.tets.min() == 0 and d.tets.max() == len(d.nodes) - 1
    surface = d.surface
    assert surface.is_watertight and surface.volume > 0  # outward winding
    extent = d.nodes.max(axis=0) - d.nodes.min(axis=0)
    assert 0.05 <= extent.max() <= 0.15
    # The file pybullet loads holds the same mesh, as pybullet itself reads it.
    import pybullet as p
    import pybullet_utils.bullet_client as bc

    from more.core.io import quiet_stdout

    with quiet_stdout():
        c = bc.BulletClient(connection_mode=p.DIRECT)
        c.resetSimulation(p.RESET_USE_DEFORMABLE_WORLD)
        body = c.loadSoftBody(str(d.vtk_path), basePosition=[0.0, 0.0, 0.0], mass=0.1,
                              useNeoHookean=1, NeoHookeanMu=100.0,
                              NeoHookeanLambda=100.0)  # fmt: skip
    try:
        count, nodes = c.getMeshData(body, -1, flags=p.MESH_DATA_SIMULATION_MESH)
        assert count == len(d.nodes) and np.allclose(nodes, d.nodes, atol=1e-9)
    finally:
        c.disconnect()


def test_barycentric_samples_lie_on_the_surface_and_follow_deformation() -> None:
    d = A.load_deform("deform/sphere")
    s = A.canonical_samples("deform/sphere", 256)
    again = np.einsum("nk,nkd->nd", s.bary, d.nodes[d.surface_faces[s.face_index]])
    assert np.allclose(again, s.points)
    from tests.mesh_distance import point_to_mesh  # Open3D's, independent of ours

    dist = point_to_mesh(d.nodes, d.surface_faces, s.points)
    assert dist.max() < 1e-6
    # Under an affine deformation of the nodes, barycentric points move exactly with it.
    M = np.array([[1.2, 0.1, 0.0], [0.0, 0.8, 0.0], [0.0, 0.2, 1.1]])
    moved = np.einsum("nk,nkd->nd", s.bary, (d.nodes @ M.T)[d.surface_faces[s.face_index]])
    assert np.allclose(moved, s.points @ M.T)


def test_tool_samples_cover_every_part() -> None:
    for tool_id in A.TOOL_IDS:
        pts, owner = A.tool_samples(tool_id, 100)
        assert pts.shape == (100, 3)
        assert set(owner.tolist()) == set(range(len(A.load_tool(tool_id).parts)))


def test_unknown_assets_are_refused() -> None:
    for bad in ("rigid/nope", "deform/nope", "sphere"):
        with pytest.raises(MoreError, match="unknown"):
            (A.load_deform if "deform" in bad else A.load_rigid)(bad)
    with pytest.raises(MoreError, match="unknown tool"):
        A.load_tool("tool/hammer")
    with pytest.raises(MoreError, match="unknown split"):
        A.object_ids("rigid", "holdout")


def test_a_cold_cache_gives_the_nodes_a_warm_one_reads(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The run that tetrahedralises (and writes the cache) must simulate the very nodes
    # every later run reads back, or the same seed gives other arrays on a fresh machine.
    monkeypatch.setenv("MORE_CACHE_DIR", str(tmp_path))
    A.load_deform.cache_clear()
    try:
        cold = A.load_deform("deform/sphere")
        assert cold.vtk_path.parent.parent == tmp_path
        A.load_deform.cache_clear()
        warm = A.load_deform("deform/sphere")
    finally:
        A.load_deform.cache_clear()
    assert np.array_equal(cold.nodes, warm.nodes) and np.array_equal(cold.tets, warm.tets)

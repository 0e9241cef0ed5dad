"""The tool library: each tool's contact offset and frame convention, swept in pybullet.

Each tool is built in pybullet from its parts exactly as generation builds it
(``Scene.add_kinematic``), and a static wall (pushers, hooks, spatulas: the face
along +x) or the table (flattening tools: the face down along -z) is approached
along the tool's axis; pybullet's own distance query (``getClosestPoints``) gives
where first contact happens, which must equal the declared contact offset. The
gripper's inner finger faces are found the same way. The tool's sampled surface
points must lie on its pybullet collision shape.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from more.core.errors import MoreError
from more.sim import assets as A
from more.sim import interactions as I
from more.sim.scene import make_scene
from more.sim.tool_library import KINDS


def _scene_with(tool: A.ToolAsset, T_world_tool: np.ndarray, width: float = 0.0):
    scene = make_scene("pybullet", 1.0 / 240.0)
    handles = [
        scene.add_kinematic(p, T, 0.8)
        for p, T in zip(tool.parts, tool.part_poses(T_world_tool, width), strict=True)
    ]
    return scene, handles


def _gap(scene, handles: list[int], other: int) -> float:
    """Smallest pybullet distance between any tool part and body ``other``."""
    c = scene.client
    d = [min(p[8] for p in c.getClosestPoints(h, other, 1.0)) for h in handles]
    return float(min(d))


def _wall(scene, x_face: float, axis: int) -> int:
    """A static slab whose face (normal -axis) lies at coordinate ``x_face`` along ``axis``."""
    c, p = scene.client, scene._p
    half = [0.5, 0.5, 0.5]
    pos = [0.0, 0.0, 0.0]
    pos[axis] = x_face + 0.5
    shape = c.createCollisionShape(p.GEOM_BOX, halfExtents=half)
    return int(c.createMultiBody(0.0, shape, basePosition=pos))


FACE_AXIS = {"pushing": 0, "lifting": 0, "flattening": 2}


@pytest.mark.parametrize("tool_id", [t for t in A.TOOL_IDS if A.TOOLS[t].kind != "holding"])
def test_the_first_contact_is_at_the_declared_offset(tool_id: str) -> None:
    tool = A.load_tool(tool_id)
    axis = FACE_AXIS[tool.kind]
    # Pushers and spatulas face +x: the wall stands ahead at x = 0.1. Flattening tools
    # face -z: the "wall" is the table below, approached from above (flip the frame).
    T = np.eye(4)
    if axis == 2:
        T[:3, :3] = Rotation.from_euler("x", np.pi).as_matrix()  # tool -z -> world +z
    start = 0.1
    scene, handles = _scene_with(tool, T)
    try:
        wall = _wall(scene, start, axis)
        gap = _gap(scene, handles, wall)
    finally:
        scene.close()
    # first contact after moving ``gap``: the face is ``start - gap`` ahead of the origin
    assert start - gap == pytest.approx(tool.contact_offset, abs=2e-4), (tool_id, gap)


@pytest.mark.parametrize("tool_id", [t for t in A.TOOL_IDS if A.TOOLS[t].kind == "holding"])
def test_gripper_fingers_close_along_y_and_width_is_centre_to_centre(tool_id: str) -> None:
    tool = A.load_tool(tool_id)
    fy = tool.finger_half[1]
    width = 0.06
    scene, handles = _scene_with(tool, np.eye(4), width)
    try:
        c, p = scene.client, scene._p
        probe = c.createMultiBody(0.0, c.createCollisionShape(p.GEOM_SPHERE, radius=1e-3))
        # the probe at the origin: each finger's inner face is width/2 - finger half y away
        gaps = [min(q[8] for q in c.getClosestPoints(h, probe, 1.0)) + 1e-3 for h in handles]
        # moved along y, one finger comes nearer and the other goes away: they slide along y
        c.resetBasePositionAndOrientation(probe, [0.0, 0.01, 0.0], [0, 0, 0, 1])
        moved = [min(q[8] for q in c.getClosestPoints(h, probe, 1.0)) + 1e-3 for h in handles]
    finally:
        scene.close()
    assert gaps == pytest.approx([width / 2 - fy] * 2, abs=2e-4)
    assert sorted(moved) == pytest.approx([width / 2 - fy - 0.01, width / 2 - fy + 0.01], abs=2e-4)


@pytest.mark.parametrize("tool_id", A.TOOL_IDS[::3])
def test_sampled_tool_points_lie_on_the_collision_shape(tool_id: str) -> None:
    tool = A.load_tool(tool_id)
    local, owner = A.tool_samples(tool_id, 60)
    T = np.eye(4)
    T[:3, 3] = [0.3, -0.1, 0.2]
    part_T = tool.part_poses(T, 0.05)
    world = np.stack(
        [part_T[o][:3, :3] @ x + part_T[o][:3, 3] for x, o in zip(local, owner, strict=True)]
    )
    scene, handles = _scene_with(tool, T, 0.05)
    try:
        c, p = scene.client, scene._p
        probe = c.createMultiBody(0.0, c.createCollisionShape(p.GEOM_SPHERE, radius=1e-3))
        dist = []
        for x in world:
            c.resetBasePositionAndOrientation(probe, x.tolist(), [0, 0, 0, 1])
            dist.append(min(min(q[8] for q in c.getClosestPoints(h, probe, 0.1)) for h in handles))
    finally:
        scene.close()
    # every sample touches the shape pybullet collides with (the probe's 1 mm radius,
    # and the 24-sided cylinder the samples come from against pybullet's exact one)
    assert np.abs(np.asarray(dist) + 1e-3).max() < 6e-4, tool_id


def test_the_library_has_thirty_tools_in_four_kinds_and_holds_some_out() -> None:
    kinds = {k: [t for t in A.TOOL_IDS if A.TOOLS[t].kind == k] for k in KINDS}
    assert len(A.TOOL_IDS) >= 30 and all(len(v) >= 5 for v in kinds.values()), kinds
    test, val, train = (set(A.tool_ids(s)) for s in ("test", "val", "train"))
    assert len(test) >= 3 and len(val) >= 3 and not (test & train or val & train or test & val)
    assert test | val | train == set(A.TOOL_IDS)
    assert set(A.BASE_TOOL_IDS) <= train  # the tools of the tasks and of older datasets
    # every action keeps train tools, and the held-out ones are usable at evaluation
    for key in I.TOOLS_BY_ACTION:
        assert I.tools_for(*key, "train") and set(I.tools_for(*key, "all")) >= set(
            I.BASE_TOOLS_BY_ACTION[key]
        )
    assert any(I.tools_for(*key, "test") for key in I.TOOLS_BY_ACTION)


def test_generation_never_draws_a_held_out_tool() -> None:
    from more.sim import generate as G

    held = set(A.tool_ids("test")) | set(A.tool_ids("val"))
    drawn = set()
    for regime in ("rigid_np", "deform_np", "deform_p"):
        spec = G.EpisodeSpec(regime, "pybullet", 0, 20, 16, 8, 20.0, "train")
        for j in range(300):
            drawn.add(G._draw(spec, np.random.default_rng(j)).tool.id)
    assert drawn and not (drawn & held)
    assert len(drawn) > len(A.BASE_TOOL_IDS)  # the new tools are used


def test_a_test_tools_dataset_draws_only_held_out_tools_and_grasps_graspable_shapes() -> None:
    from more.sim import generate as G

    test = set(A.tool_ids("test"))
    for regime in ("rigid_np", "deform_np", "deform_p"):
        spec = G.EpisodeSpec(regime, "pybullet", 0, 20, 16, 8, 20.0, "train", "test")
        draws = [G._draw(spec, np.random.default_rng(j)) for j in range(200)]
        assert {d.tool.id for d in draws} <= test, regime
        assert all(A.split_of(d.object_id) == "train" for d in draws)
        if regime == "deform_p":  # a shape whose library grasp slipped is never grasped
            assert all(A.graspable(d.object_id) for d in draws)


def test_an_unknown_tool_names_the_nearest() -> None:
    with pytest.raises(MoreError, match="nearest: tool/flat_pusher"):
        A.load_tool("tool/flat_pushr")
    with pytest.raises(MoreError, match="unknown tool"):
        A.tool_split_of("tool/hammer")


def test_tool_vertices_bound_its_surface_samples() -> None:
    """``ToolAsset.vertices`` (the safety layer's tool shape) against another path to the
    same surface: the tool model's 100 surface samples (farthest-point, so they reach
    its extremes) placed by ``part_poses``. The samples lie inside the vertices' box on
    every axis and reach within 2 mm of each of its faces (finger openings too), and no
    vertex lies more than 2 cm from a sample."""
    from scipy.spatial import cKDTree

    from more.sim import bodies as B

    for tool in A.TOOLS.values():
        for width in (0.0, 0.08) if any(p.finger for p in tool.parts) else (0.0,):
            v = tool.vertices(width)
            local, owner = A.tool_samples(tool.id, 100)
            pts = B.tool_points_world(tool.part_poses(np.eye(4), width), local, owner)
            assert np.all(pts >= v.min(axis=0) - 1e-9) and np.all(pts <= v.max(axis=0) + 1e-9)
            assert np.abs(pts.min(axis=0) - v.min(axis=0)).max() < 2e-3, tool.id
            assert np.abs(pts.max(axis=0) - v.max(axis=0)).max() < 2e-3, tool.id
            gap, _ = cKDTree(pts).query(v)
            assert gap.max() < 0.02, (tool.id, gap.max())

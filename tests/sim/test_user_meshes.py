"""Your own object and tool meshes: checked as the library's assets are, and simulated alike."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
import pytest
import trimesh

from more.core.errors import MoreError
from more.plan.driver import Trajectory
from more.sim import assets as A
from more.sim.driver import SimDriver, SimDriverConfig
from more.sim.tasks import get_task

# The library's flat pusher is a 12 x 70 x 40 mm box centred on the tool origin.
PUSHER_EXTENTS = (0.012, 0.07, 0.04)


@pytest.fixture(autouse=True)
def _own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MORE_CACHE_DIR", str(tmp_path / "cache"))


def _box(path: Path, extents: tuple[float, float, float], shift: float = 0.0) -> Path:
    m = trimesh.creation.box(extents)
    m.apply_translation([shift, 0.0, 0.0])
    m.export(path)
    return path


def test_an_object_file_keeps_its_size_and_its_points_lie_on_it(tmp_path: Path) -> None:
    path = _box(tmp_path / "crate.obj", (0.08, 0.06, 0.05))
    asset_id = A.object_file_id(path, "rigid")
    asset = A.load_rigid(asset_id)
    assert asset.size == pytest.approx(0.08)
    assert np.allclose(asset.hull_vertices.min(0), [-0.04, -0.03, -0.025], atol=1e-9)
    pts = A.canonical_samples(asset_id, 256).points
    # Every point lies on a face of the 80 x 60 x 50 mm box (centred at its COM).
    on_face = np.isclose(np.abs(pts), [0.04, 0.03, 0.025], atol=1e-9).any(axis=1)
    inside = (np.abs(pts) <= np.array([0.04, 0.03, 0.025]) + 1e-9).all(axis=1)
    assert on_face.all() and inside.all()


def test_a_deformable_file_is_tetrahedralised_within_the_node_budget(tmp_path: Path) -> None:
    path = tmp_path / "ball.stl"
    trimesh.creation.icosphere(subdivisions=2, radius=0.035).export(path)
    d = A.load_deform(A.object_file_id(path, "deform"))
    assert 40 <= len(d.nodes) <= A.DEFORM_MAX_NODES
    assert d.surface.is_watertight and d.surface.volume > 0
    r = np.linalg.norm(d.nodes[np.unique(d.surface_faces)], axis=1)
    assert np.allclose(r, 0.035, atol=0.004)  # the boundary nodes lie on the sphere


def test_bad_object_and_tool_files_are_one_line(tmp_path: Path) -> None:
    cases: list[tuple[Path, Literal["rigid", "deform"], str]] = [
        (_box(tmp_path / "mm.obj", (80.0, 60.0, 50.0)), "rigid", "in millimetres"),
        (_box(tmp_path / "tiny.obj", (0.01, 0.01, 0.01)), "rigid", "5-20 cm across"),
        (tmp_path / "missing.obj", "rigid", "no such"),
        (tmp_path / "board.pdf", "rigid", "one of .obj"),
    ]
    (tmp_path / "board.pdf").write_bytes(b"%PDF-1.4")
    flat = tmp_path / "flat.obj"
    trimesh.Trimesh(np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]]), np.array([[0, 1, 2]])).export(
        flat
    )
    cases.append((flat, "rigid", "no volume"))
    (tmp_path / "junk.stl").write_bytes(b"\x00\x01 not a mesh")
    cases.append((tmp_path / "junk.stl", "rigid", "mesh"))
    for path, family, words in cases:
        with pytest.raises(MoreError, match=words) as err:
            A.object_file_id(path, family)
        assert "\n" not in str(err.value)
    with pytest.raises(MoreError, match="origin lies outside"):
        A.tool_file_id(_box(tmp_path / "away.stl", PUSHER_EXTENTS, shift=0.1))
    with pytest.raises(MoreError, match="ahead of its origin"):
        A.tool_file_id(_box(tmp_path / "behind.stl", PUSHER_EXTENTS, shift=-0.006))


def test_tasks_take_files_and_refuse_what_cannot_work(tmp_path: Path) -> None:
    tool = _box(tmp_path / "pusher.stl", PUSHER_EXTENTS)
    task = get_task("push-box", str(_box(tmp_path / "c.obj", (0.08, 0.06, 0.05))), str(tool))
    assert task.object_id.startswith("rigid/file:") and task.tool_id.startswith("tool/file:")
    assert A.load_tool(task.tool_id).contact_offset == pytest.approx(
        A.load_tool("tool/flat_pusher").contact_offset
    )
    with pytest.raises(MoreError, match="two-finger gripper"):
        get_task("manipulate-toy", None, str(tool))
    with pytest.raises(MoreError, match="not a pushing tool"):
        get_task("push-box", None, "tool/two_finger_gripper")
    with pytest.raises(MoreError, match=r"needs a rigid object; .deform/sphere. is deform"):
        get_task("push-box", "deform/sphere")


def test_a_pusher_from_a_file_pushes_like_the_library_pusher_of_its_shape(
    tmp_path: Path,
) -> None:
    # Same geometry, two implementations: pybullet's box primitive against the hull of
    # a mesh file. The same commanded push must move the object the same way.
    tool_file = str(_box(tmp_path / "pusher.stl", PUSHER_EXTENTS))
    ends = []
    for tool in ("tool/flat_pusher", tool_file):
        with SimDriver(SimDriverConfig(get_task("push-box", None, tool), seed=0)) as d:
            start = d.pose.copy()
            before = d.observe().object_points
            poses = []
            for k in range(1, 31):  # down beside the object, then 16 cm along +x
                T = start.copy()
                T[2, 3] = start[2, 3] + (0.025 - start[2, 3]) * k / 30
                poses.append(T)
            for _ in range(40):
                T = poses[-1].copy()
                T[0, 3] += 0.004
                poses.append(T)
            d.execute(Trajectory(np.stack(poses), np.zeros(len(poses))))
            ends.append(d.observe().object_points)
    moved = np.linalg.norm(ends[0].mean(0) - before.mean(0))
    assert moved > 0.03
    assert np.abs(ends[0] - ends[1]).max() < 0.003, np.abs(ends[0] - ends[1]).max()

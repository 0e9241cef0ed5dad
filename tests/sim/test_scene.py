"""The two backends behind one Scene: the same rigid push in pybullet and SAPIEN."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from more.core.errors import MoreError
from more.sim import assets as A
from more.sim.scene import BACKENDS, SoftParams, make_scene, pose_to_pos_quat

PUSH_SPEED_MPS = 0.1
PUSH_S = 1.0
# Stated tolerance between the engines: PhysX and Bullet solve friction and
# contact differently, so the same push ends within 1 cm and 5 degrees.
AGREE_POSITION_M = 0.01
AGREE_YAW_DEG = 5.0


def _push_box(backend: str) -> np.ndarray:
    """Push prim_cube along +x with the flat pusher for 10 cm; return its final pose."""
    box = A.load_rigid("rigid/prim_cube")
    tool = A.load_tool("tool/flat_pusher")
    dt = 1.0 / 240.0
    scene = make_scene(backend, dt)
    try:
        scene.add_table(0.5)
        T = np.eye(4)
        T[:3, 3] = [0.45, 0.0, box.half_height + 0.001]
        h = scene.add_rigid(box, T, 0.2, 0.5)
        for _ in range(60):
            scene.step()
        x0 = 0.45 - box.size / 2 - tool.contact_offset - 0.01
        z = tool.parts[0].size[2] + 0.004
        part = tool.parts[0]
        Tt = np.eye(4)
        Tt[:3, 3] = [x0, 0.0, z]
        k = scene.add_kinematic(part, Tt, 0.5)
        quat = pose_to_pos_quat(Tt)[1]
        for i in range(round(PUSH_S / dt)):
            x = x0 + PUSH_SPEED_MPS * (i + 1) * dt
            scene.drive_kinematic(k, [x, 0.0, z], quat)
            scene.step()
        for _ in range(60):  # tool stops, box comes to rest
            scene.step()
        return scene.rigid_pose(h)
    finally:
        scene.close()


def test_same_push_in_both_backends_moves_along_push_and_agrees() -> None:
    assert set(BACKENDS) >= {"pybullet", "sapien"}
    final = {b: _push_box(b) for b in ("pybullet", "sapien")}
    for backend, T in final.items():
        moved = T[:3, 3] - np.array([0.45, 0.0, T[2, 3]])
        # 10 cm of tool travel, 1 cm of gap: the box moves ~9 cm along +x, not sideways.
        assert 0.07 < moved[0] < 0.10, (backend, moved)
        assert abs(moved[1]) < 0.01, (backend, moved)
    a, b = final["pybullet"], final["sapien"]
    assert np.linalg.norm(a[:3, 3] - b[:3, 3]) < AGREE_POSITION_M
    rel = Rotation.from_matrix(a[:3, :3].T @ b[:3, :3]).magnitude()
    assert np.degrees(rel) < AGREE_YAW_DEG


def test_sapien_refuses_deformables() -> None:
    scene = make_scene("sapien", 1 / 240)
    try:
        with pytest.raises(MoreError, match="no deformable"):
            scene.add_soft(
                A.load_deform("deform/sphere"), np.eye(4), SoftParams(5e4, 0.3, 0.01, 0.1, 0.5)
            )
    finally:
        scene.close()


def test_unknown_backend_is_refused() -> None:
    with pytest.raises(MoreError, match="unknown backend"):
        make_scene("mujoco", 0.01)


_LOAD_SOFT_THEN_DIE = """
import os, numpy as np
from more.sim import assets as A
from more.sim.scene import SoftParams, make_scene
scene = make_scene("pybullet", 1 / 240)
yaw = np.eye(4)
yaw[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
yaw[2, 3] = 0.05
asset = A.load_deform("deform/sphere")
body = scene.add_soft(asset, yaw, SoftParams(5e4, 0.3, 0.01, 0.1, 0.5))
want = asset.nodes @ yaw[:3, :3].T + yaw[:3, 3]
print(body, np.abs(scene.soft_nodes(body) - want).max(), flush=True)
os._exit(0)  # the way Ray ends a worker: no exit handlers
"""


def test_a_soft_body_leaves_no_scratch_file_even_when_the_process_is_killed(
    tmp_path: Path,
) -> None:
    """The rotated nodes go through a .vtk file; one left per process piled up in /tmp
    under Ray, whose workers never ran the exit handler that removed it."""
    import os
    import subprocess
    import sys

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp)}
    r = subprocess.run([sys.executable, "-c", _LOAD_SOFT_THEN_DIE], env=env,
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    body, off = r.stdout.split()[-2:]
    assert int(body) >= 0 and float(off) < 1e-5  # loaded, with the yawed rest shape
    assert list(tmp.iterdir()) == []

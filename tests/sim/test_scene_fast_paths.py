"""The rigid regime's per-frame shortcuts give the same bits as the library calls they replace."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from more.sim import assets as A
from more.sim import bodies as B
from more.sim import interactions as I
from more.sim.assets import TOOLS
from more.sim.bodies import instability
from more.sim.scene import _hull_vertices, make_scene, pos_quat_to_pose


def test_pose_from_quaternion_is_scipys_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    quats = rng.normal(size=(4000, 4)) * rng.uniform(0.2, 3.0, size=(4000, 1))
    quats[:2000] /= np.linalg.norm(quats[:2000], axis=1, keepdims=True)  # pybullet's are unit
    for q in quats:
        pos = rng.normal(size=3)
        T = pos_quat_to_pose(pos.tolist(), q.tolist())
        assert np.array_equal(T[:3, :3], Rotation.from_quat(q).as_matrix())
        assert np.array_equal(T[:3, 3], pos) and np.array_equal(T[3], [0, 0, 0, 1])


def test_a_rigid_body_skips_only_the_fold_in_check() -> None:
    rng = np.random.default_rng(1)
    first = rng.normal(size=(64, 3)) * 0.03 + [0.5, 0.0, 0.05]
    folded = (first - first.mean(0)) * 0.4 + first.mean(0)  # an FEM body folding in
    extent0 = float(np.ptp(first, axis=0).max())
    assert instability(folded, first, first, extent0, 1.0) == "collapsed"
    assert instability(folded, first, first, extent0, 1.0, rigid=True) == ""
    fast = first + np.array([1.0, 0.0, 0.0])  # the other limits still hold for a rigid body
    assert instability(fast, first, first, extent0, 0.05, rigid=True) == "velocity"


def _instability_plain(
    now: np.ndarray, before: np.ndarray, first: np.ndarray, extent0: float, dt: float
) -> str:
    """The rigid verdicts as first written (norms, ptp), before the (512, 3) shortcuts."""
    if not np.isfinite(now).all():
        return "non_finite"
    if np.linalg.norm(now - before, axis=1).max() / dt > B.MAX_POINT_SPEED_MPS:
        return "velocity"
    if float(np.ptp(now, axis=0).max()) > B.MAX_BBOX_GROWTH * extent0:
        return "bbox_growth"
    if now[:, 2].min() < B.MIN_Z_M:
        return "fell_through"
    if np.linalg.norm(now.mean(0) - first.mean(0)) > B.MAX_DRIFT_M:
        return "escaped"
    return ""


def test_instability_gives_the_plain_forms_verdicts() -> None:
    rng = np.random.default_rng(2)
    verdicts = set()
    for _ in range(3000):
        first = rng.normal(size=(512, 3)) * 0.03 + [0.5, 0.0, 0.1]
        extent0 = float(np.ptp(first, axis=0).max())
        before = first + rng.normal(0.0, 0.05, size=3)
        # Random rigid-ish motions, some stretched, some through the floor or non-finite.
        now = before * rng.uniform(0.8, 1.6) + rng.normal(0.0, 0.1, size=3)
        now += rng.normal(0.0, rng.choice([0.0, 1e-3, 0.1]), size=now.shape)
        if rng.random() < 0.05:
            now[rng.integers(512), rng.integers(3)] = np.nan
        dt = float(rng.choice([0.05, 0.5, 5.0]))
        want = _instability_plain(now, before, first, extent0, dt)
        assert instability(now, before, first, extent0, dt, rigid=True) == want
        verdicts.add(want)
    assert verdicts == {"", "non_finite", "velocity", "bbox_growth", "fell_through", "escaped"}


def test_tool_points_of_all_frames_are_each_frames_bits() -> None:
    """Several frames' part poses at once give each frame's samples, bit for bit."""
    rng = np.random.default_rng(4)
    for tool in TOOLS.values():
        local, owner = A.tool_samples(tool.id, 100)
        poses = []
        for _ in range(5):
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
            T[:3, 3] = rng.normal(size=3)
            poses.append(tool.part_poses(T, float(rng.uniform(0.0, 0.08))))
        whole = B.tool_points_world(poses, local, owner)
        for f, part_T in enumerate(poses):
            one = B.tool_points_world(part_T, local, owner)
            assert np.array_equal(whole[f], one), tool.id
            # Each sample moved by its own part's pose, one point at a time.
            plain = np.array([part_T[o][:3, :3] @ p + part_T[o][:3, 3]
                              for p, o in zip(local, owner, strict=True)])  # fmt: skip
            np.testing.assert_allclose(one, plain, rtol=0, atol=1e-12)


def test_cached_tool_half_heights_match_the_meshes() -> None:
    """The cached half height against the parts' declared shapes placed in the tool
    frame: a box's vertical extent is sum |R_zj| s_j, a cylinder's (radius r, half length
    h, axis R e_z) |R_zz| h + r sqrt(1 - R_zz^2); the meshes' 24-gon cylinders may fall
    short of that by under 1 % of r."""
    for tool in TOOLS.values():
        assert {p.shape for p in tool.parts} <= {"box", "cylinder"}, tool.id
        want, slack = 0.0, 0.0
        for p in tool.parts:
            T = np.asarray(p.T_tool_part)
            rz = T[2, :3]
            if p.shape == "box":
                ext = float(np.abs(rz) @ np.asarray(p.size))
            else:
                r, h = p.size[0], p.size[1]
                ext = abs(rz[2]) * h + r * np.sqrt(max(0.0, 1.0 - rz[2] ** 2))
                slack = max(slack, 0.01 * r)
            want = max(want, abs(T[2, 3]) + ext)
        got = I._part_half_height(tool)
        assert want - slack - 1e-12 <= got <= want + 1e-12, (tool.id, got, want)


def test_cached_hull_vertices_are_the_files(tmp_path: Path) -> None:
    path = tmp_path / "hull.obj"
    trimesh.creation.box([0.02, 0.03, 0.05]).export(path)
    corners = {(x, y, z) for x in (-0.01, 0.01) for y in (-0.015, 0.015) for z in (-0.025, 0.025)}
    got = _hull_vertices(str(path))
    assert len(got) == 8 and {tuple(round(c, 9) for c in v) for v in got} == corners


def test_a_reused_pybullet_client_replays_a_scene_bit_for_bit() -> None:
    """close() parks the client without a reset; the next scene's reset must suffice."""
    asset = A.load_rigid(A.RIGID_IDS[0])
    T = np.eye(4)
    T[:3, 3] = [0.5, 0.0, 0.1]

    def run() -> np.ndarray:
        scene = make_scene("pybullet", B.RIGID_PHYSICS_DT)
        try:
            scene.add_table(0.6)
            h = scene.add_rigid(asset, T, 0.2, 0.5)
            for _ in range(60):
                scene.step()
            return scene.rigid_pose(h)
        finally:
            scene.close()

    first = run()
    other = make_scene("pybullet", B.RIGID_PHYSICS_DT)  # holds the parked client...
    try:
        second = run()  # ...so this scene connects a fresh one and disconnects it
    finally:
        other.close()
    third = run()  # the parked client again, left as other.close() left it
    assert first[2, 3] < 0.1  # it fell onto the table
    assert np.array_equal(first, second) and np.array_equal(first, third)


def test_the_step_timers_parts_are_disjoint_parts_of_the_episode() -> None:
    """bench/datagen.py's floor adds the setup to the physics: both lie within the wall."""
    import time

    from more.sim.generate import EpisodeSpec, StepTimer, simulate_episode

    spec = EpisodeSpec("rigid_np", "pybullet", 0, 24, 512, 100, 20.0, "all")
    simulate_episode(spec, 0)  # the asset cache warm
    timer = StepTimer()
    t0 = time.perf_counter()
    simulate_episode(spec, 0, 0, timer)
    wall = time.perf_counter() - t0
    assert timer.setup_s > 0.0 and timer.physics_s > 0.0 and timer.steps > 0
    assert timer.setup_s + timer.physics_s < wall

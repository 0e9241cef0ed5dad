"""Physical checks on generated episodes (the dataset's promises, checked on real output).

- rigid episodes keep every pairwise distance (rigidity error < 1e-4 m);
- deformable pushes change shape measurably (Laplacian error first -> last frame);
- >= 90% of pushes move the object with a positive component along the push;
- in grasps, the object's centroid follows the tool's lift.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from more.core.episode import Episode, list_shards, read_shard
from more.core.geometry import laplacian_error, rigidity_error
from more.sim import assets as A
from more.sim.generate import GenerateConfig, generate

RIGIDITY_MAX_M = 1e-4
LAPLACIAN_FLOOR_M = 2e-4
"""A deformable push must change the Laplacian coordinates by more than this (metres,
mean over points). A rigidly moved cloud scores about 1e-6 (float32 round-off)."""
PUSH_FORWARD_SHARE = 0.9
LIFT_FOLLOW = 0.5


def _episodes(
    tmp_path_factory: pytest.TempPathFactory, regime: str, n: int, backend: str = "pybullet"
) -> list[Episode]:
    out = tmp_path_factory.mktemp(f"{regime}-{backend}")
    generate(
        GenerateConfig(
            regime=regime,
            episodes=n,
            out=out,
            seed=11,
            backend=backend,
            workers=2,
            shard_size=8,
            progress=False,
        )
    )
    return [e for p in list_shards(out) for e in read_shard(p)]


@pytest.fixture(scope="module", params=["pybullet", "sapien"])
def rigid(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> list[Episode]:
    return _episodes(tmp_path_factory, "rigid_np", 24, request.param)


@pytest.fixture(scope="module")
def deform_np(tmp_path_factory: pytest.TempPathFactory) -> list[Episode]:
    return _episodes(tmp_path_factory, "deform_np", 10)


@pytest.fixture(scope="module")
def deform_p(tmp_path_factory: pytest.TempPathFactory) -> list[Episode]:
    return _episodes(tmp_path_factory, "deform_p", 6)


def _forward_share(episodes: list[Episode]) -> float:
    along = []
    for e in episodes:
        disp = e.object_points[-1].mean(0) - e.object_points[0].mean(0)
        along.append(float(disp @ np.asarray(e.info["direction"])))
    return float(np.mean(np.asarray(along) > 0))


def test_rigid_episodes_keep_pairwise_distances(rigid: list[Episode]) -> None:
    """Point i is one material point in every frame: the stored frames of a rigid body keep
    its pairwise distances (a per-frame order, a frame of another episode, or a float32
    cast of large world coordinates would break them; the points are R p + t of one set)."""
    assert len(rigid) == 24
    for e in rigid:
        pts = torch.from_numpy(e.object_points.astype(np.float64))
        err = rigidity_error(pts[:1].expand_as(pts), pts)
        assert float(err.max()) < RIGIDITY_MAX_M, e.object_id
        # ... and they really moved: the check above is not passed by standing still.
    moved = [
        np.linalg.norm(e.object_points[-1].mean(0) - e.object_points[0].mean(0)) for e in rigid
    ]
    assert np.median(moved) > 0.01


def test_rigid_pushes_move_the_object_forward(rigid: list[Episode]) -> None:
    assert _forward_share(rigid) >= PUSH_FORWARD_SHARE


def test_episode_shapes_and_correspondence(rigid: list[Episode]) -> None:
    e = rigid[0]
    assert e.object_points.shape == (24, 512, 3) and e.tool_points.shape == (24, 100, 3)
    assert e.object_points.dtype == np.float32
    # Tool points ride on the recorded tool poses: a pushing tool's parts (one, or a
    # hook's bar and handle) are fixed in its frame, none of them a sliding finger.
    for ep in rigid:
        assert not any(p.finger for p in A.load_tool(ep.tool_id).parts), ep.tool_id
        rel = _in_tool_frame(ep)
        assert np.allclose(rel, rel[:1], atol=1e-5), ep.tool_id


def _in_tool_frame(ep: Episode) -> np.ndarray:
    """The episode's tool points in the frame of its recorded tool pose, (T, M, 3)."""
    assert ep.tool_poses is not None
    return np.einsum(
        "tij,tnj->tni",
        np.linalg.inv(ep.tool_poses[:, :3, :3]),
        ep.tool_points - ep.tool_poses[:, None, :3, 3],
    )


@pytest.mark.slow
def test_deformable_pushes_change_shape(deform_np: list[Episode]) -> None:
    assert len(deform_np) >= 8
    errs = []
    for e in deform_np:
        pts = torch.from_numpy(e.object_points.astype(np.float64))
        errs.append(float(laplacian_error(pts[-1], pts[0])))
    assert np.median(errs) > LAPLACIAN_FLOOR_M, errs
    assert _forward_share(deform_np) >= PUSH_FORWARD_SHARE


@pytest.mark.slow
def test_grasped_objects_follow_the_lift(deform_p: list[Episode]) -> None:
    assert len(deform_p) >= 5
    for e in deform_p:
        lift = float(e.tool_poses[-1, 2, 3] - e.tool_poses[0, 2, 3])
        rise = float(e.object_points[-1, :, 2].mean() - e.object_points[0, :, 2].mean())
        assert lift > 0.02 and rise > LIFT_FOLLOW * lift, (e.object_id, lift, rise)
        # Relative to the tool, the fingers only close along y, by half the width each.
        rel = _in_tool_frame(e)
        assert np.allclose(rel[..., [0, 2]], rel[:1, :, [0, 2]], atol=1e-5)
        half = np.asarray(e.info["gripper_width"]) / 2
        dy = np.abs(rel[..., 1] - rel[:1, :, 1])
        assert np.allclose(dy, np.abs(half - half[0])[:, None], atol=1e-5)


@pytest.mark.parametrize("tool_id", ["tool/two_finger_gripper", "tool/hook_w60_l100"])
def test_the_driven_parts_follow_the_recorded_tool(tool_id: str) -> None:
    """The physics drives each part through ``_substep_positions`` (positions only, a
    second form of ``ToolAsset.part_poses``); the recorded tool clouds come from
    ``part_poses``. Each frame's last substep lands on ``part_poses`` of that frame's
    pose and width, and the substeps between move linearly, for a gripper whose fingers
    close while it moves and for a two-part hook on a tilted path."""
    from scipy.spatial.transform import Rotation

    from more.sim.generate import _substep_positions
    from more.sim.interactions import Plan

    tool = A.load_tool(tool_id)
    rng = np.random.default_rng(4)
    frames, substeps = 6, 5
    poses = np.repeat(np.eye(4)[None], frames, axis=0)
    poses[:, :3, :3] = Rotation.from_euler("xyz", [0.3, -0.2, 0.9]).as_matrix()
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 0.01, (frames, 3)), axis=0)
    widths = (
        np.linspace(0.08, 0.03, frames) if any(p.finger for p in tool.parts) else np.zeros(frames)
    )
    sub = _substep_positions(tool, Plan(poses, widths), substeps)
    assert sub.shape == (frames - 1, substeps, len(tool.parts), 3)
    for k in range(1, frames):
        want = np.stack([T[:3, 3] for T in tool.part_poses(poses[k], float(widths[k]))])
        np.testing.assert_allclose(sub[k - 1, -1], want, atol=1e-12)
        before = np.stack([T[:3, 3] for T in tool.part_poses(poses[k - 1], float(widths[k - 1]))])
        a = (np.arange(1, substeps + 1) / substeps)[:, None, None]
        np.testing.assert_allclose(sub[k - 1], before + a * (want - before), atol=1e-12)

"""``fusion.track`` against the per-point Open3D implementation it replaced.

The reference below is that implementation, kept verbatim: ICP, then each point's
offset to its nearest new point through a KDTreeFlann query per point, averaged over
its 16 neighbours, again one query per point. The vectorised ``track`` must find the
same neighbours, so both give the same points (1e-6 m). kNN ties (two neighbours at
exactly the same distance) may be ordered differently by the two trees, which can
change which neighbour is "the" nearest; the comparisons therefore run on clouds
without exact ties (random, or a lattice jittered well above float noise), and the
lattice with exact ties is checked on an invariant that does not depend on the order.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from more.calib.fusion import TRACK_GATE_M, TRACK_SMOOTH_K, track
from more.core.geometry import transform_points_np


def reference_track(previous: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(previous.astype(np.float64)))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.astype(np.float64)))
    init = np.eye(4)
    init[:3, 3] = cloud.mean(axis=0) - previous.mean(axis=0)
    reg = o3d.pipelines.registration.registration_icp(
        src, dst, TRACK_GATE_M, init,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50),
    )  # fmt: skip
    T = np.asarray(reg.transformation)
    moved = transform_points_np(T, previous.astype(np.float64))
    tree = o3d.geometry.KDTreeFlann(dst)
    new = np.asarray(cloud, dtype=np.float64)
    offset = np.empty_like(moved)
    for i, p in enumerate(moved):
        _, idx, _ = tree.search_knn_vector_3d(p, 1)
        offset[i] = new[idx[0]] - p
    own = o3d.geometry.KDTreeFlann(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(moved)))
    smooth = np.empty_like(offset)
    for i, p in enumerate(moved):
        _, idx, _ = own.search_knn_vector_3d(p, TRACK_SMOOTH_K)
        smooth[i] = offset[np.asarray(idx)].mean(axis=0)
    return (moved + smooth).astype(np.float32)


def _rotz(deg: float, t: tuple[float, float, float]) -> np.ndarray:
    a = np.radians(deg)
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    T[:3, 3] = t
    return T


def _box_surface(rng: np.random.Generator, n: int, size: tuple[float, float, float]) -> np.ndarray:
    """n points uniformly on the faces of an axis-aligned box centred at the origin."""
    half = np.asarray(size) / 2
    pts = rng.uniform(-half, half, (n, 3))
    axis = rng.integers(0, 3, n)
    pts[np.arange(n), axis] = np.where(rng.random(n) < 0.5, -1, 1) * half[axis]
    return pts


def _same(previous: np.ndarray, cloud: np.ndarray) -> None:
    got, want = track(previous, cloud), reference_track(previous, cloud)
    assert got.dtype == want.dtype == np.float32 and got.shape == previous.shape
    assert np.abs(got.astype(np.float64) - want).max() < 1e-6


@pytest.mark.parametrize("seed", range(4))
def test_track_equals_reference_on_random_clouds(seed: int) -> None:
    rng = np.random.default_rng(seed)
    previous = (rng.normal(size=(512, 3)) * 0.03 + [0.4, 0.0, 0.05]).astype(np.float32)
    # The same surface re-sampled (a fresh random cloud) and moved a few millimetres.
    resampled = rng.normal(size=(512, 3)) * 0.03 + [0.4, 0.0, 0.05]
    moved = transform_points_np(_rotz(4.0, (0.004, -0.002, 0.001)), resampled)
    _same(previous, moved.astype(np.float32))
    # Rigidly moved with sensor noise: point i stays near point i.
    noisy = transform_points_np(_rotz(-3.0, (0.002, 0.003, 0.0)), previous.astype(np.float64))
    _same(previous, (noisy + rng.normal(scale=5e-4, size=noisy.shape)).astype(np.float32))


@pytest.mark.parametrize("seed", range(3))
def test_track_equals_reference_on_deforming_clouds(seed: int) -> None:
    """A box bending step by step (z += k x^2, growing k) and sliding, each frame a new
    sample of its surface, tracked frame to frame the way the driver does."""
    rng = np.random.default_rng(100 + seed)
    tracked = _box_surface(rng, 512, (0.12, 0.06, 0.04)).astype(np.float32)
    for step in range(1, 6):
        surface = _box_surface(rng, 512, (0.12, 0.06, 0.04))
        surface[:, 2] += 3.0 * step * surface[:, 0] ** 2
        frame = transform_points_np(_rotz(2.0 * step, (0.003 * step, 0.0, 0.0)), surface)
        frame = frame.astype(np.float32)
        got, want = track(tracked, frame), reference_track(tracked, frame)
        assert np.abs(got.astype(np.float64) - want).max() < 1e-6, step
        tracked = got


def _lattice(n: int = 8, spacing: float = 0.005) -> np.ndarray:
    g = np.arange(n) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)


def test_track_on_a_lattice_with_and_without_ties() -> None:
    rng = np.random.default_rng(7)
    grid = _lattice()  # 512 points, every neighbour distance an exact tie
    # Exact ties: whichever tied neighbours either tree picks, a cloud tracked onto itself
    # has zero offsets, so both implementations return it unchanged.
    same = grid.astype(np.float32)
    assert np.abs(track(same, same) - same).max() < 1e-6
    assert np.abs(reference_track(same, same) - same).max() < 1e-6
    # Ties broken by a jitter far above float noise (0.5 um on a 5 mm grid), then moved.
    jittered = (grid + rng.uniform(-5e-7, 5e-7, grid.shape)).astype(np.float32)
    target = grid + rng.uniform(-5e-7, 5e-7, grid.shape) + [0.001, 0.0005, 0.0]
    _same(jittered, target.astype(np.float32))


def test_track_with_fewer_points_than_the_smoothing_neighbourhood() -> None:
    rng = np.random.default_rng(3)
    previous = (rng.normal(size=(10, 3)) * 0.02).astype(np.float32)
    _same(previous, (previous + rng.normal(scale=1e-3, size=(10, 3))).astype(np.float32))

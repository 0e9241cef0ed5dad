"""``fusion.Track``: each step against the per-point Open3D implementation it replaced,
and whole tracks against analytic motions.

The reference below is that implementation, kept verbatim: ICP, then each point's
offset to its nearest new point through a KDTreeFlann query per point, averaged over
its 16 neighbours, again one query per point. The vectorised ``register`` must find the
same neighbours, so both give the same points (1e-6 m) from the same start: the
track's shape carried by its pose. kNN ties (two neighbours at
exactly the same distance) may be ordered differently by the two trees, which can
change which neighbour is "the" nearest; the comparisons therefore run on clouds
without exact ties (random, or a lattice jittered well above float noise), and the
lattice with exact ties is checked on an invariant that does not depend on the order.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

from more.calib.fusion import TRACK_GATE_M, TRACK_REANCHOR_M, TRACK_SMOOTH_K, Track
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


def track(previous: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """One step of a track that starts at ``previous``."""
    return Track.start(previous).follow(cloud).points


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
    sample of its surface, tracked the way the drivers do: every step starts from the
    track's shape carried by its pose."""
    rng = np.random.default_rng(100 + seed)
    tracked = Track.start(_box_surface(rng, 512, (0.12, 0.06, 0.04)).astype(np.float32))
    for step in range(1, 6):
        surface = _box_surface(rng, 512, (0.12, 0.06, 0.04))
        surface[:, 2] += 3.0 * step * surface[:, 0] ** 2
        frame = transform_points_np(_rotz(2.0 * step, (0.003 * step, 0.0, 0.0)), surface)
        frame = frame.astype(np.float32)
        start = transform_points_np(tracked.pose, tracked.shape)
        got, want = tracked.follow(frame), reference_track(start, frame)
        assert np.abs(got.points.astype(np.float64) - want).max() < 1e-6, step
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


# ---------------------------------------------------------------- whole tracks, analytic

BOX = (0.08, 0.06, 0.04)
DENT_RADIUS_M = 0.02


def _dented(surface: np.ndarray, depth: float) -> np.ndarray:
    """A round dent ``depth`` deep pressed into the top face's centre, fading to nothing
    at the bottom face (a soft block under a fingertip)."""
    w = np.exp(-(surface[:, :2] ** 2).sum(axis=1) / (2 * DENT_RADIUS_M**2))
    out = surface.copy()
    out[:, 2] -= depth * w * (surface[:, 2] + BOX[2] / 2) / BOX[2]
    return out


def _sequence(
    seed: int, dent_m: float, frames: int = 31, depths: list[float] | None = None
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Fused-like clouds of a box that slides 3 mm and turns 0.6 degrees a frame while a
    dent grows to ``dent_m`` (or is ``depths[t]`` deep in frame t): each frame a fresh
    subset of a dense surface with 0.5 mm of noise, farthest-point sampled to 512 points
    (as ``fuse`` does). Returns the clouds, the dense surface's true positions per
    frame, and which dense point each of the first cloud's points is."""
    rng = np.random.default_rng(seed)
    dense = _box_surface(rng, 20000, BOX)
    if depths is None:
        depths = [dent_m * t / (frames - 1) for t in range(frames)]
    clouds, truths, first = [], [], np.zeros(0, int)
    for t, depth in enumerate(depths):
        T = _rotz(0.6 * t, (0.003 * t, 0.0, 0.0))
        truth = transform_points_np(T, _dented(dense, depth))
        pick = rng.permutation(len(dense))[:4000]
        noisy = truth[pick] + rng.normal(scale=5e-4, size=(len(pick), 3))
        fps = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(noisy))
        cloud = np.asarray(fps.farthest_point_down_sample(512).points)
        if t == 0:
            first = pick[cKDTree(noisy).query(cloud)[1]]
        clouds.append(cloud.astype(np.float32))
        truths.append(truth)
    return clouds, truths, first


def _errors(clouds: list[np.ndarray], truths: list[np.ndarray], first: np.ndarray) -> np.ndarray:
    """Per frame, per point: how far the track is from the material point it started on."""
    track = Track.start(clouds[0])
    errs = [np.zeros(len(first))]
    for cloud, truth in zip(clouds[1:], truths[1:], strict=True):
        track = track.follow(cloud)
        errs.append(np.linalg.norm(track.points - truth[first], axis=1))
    return np.stack(errs)


@pytest.mark.parametrize("seed", range(2))
def test_a_rigid_box_sampled_afresh_every_frame_does_not_drift(seed: int) -> None:
    """30 frames of a rigid box, each a new sample: the track stays within its sampling
    noise of the true points instead of adding each frame's noise to the last."""
    clouds, truths, first = _sequence(seed, dent_m=0.0)
    err = _errors(clouds, truths, first).mean(axis=1) * 1e3
    assert err[-1] < 1.6 and err[10:].max() < 1.8, np.round(err, 2)


@pytest.mark.parametrize("seed", range(2))
def test_a_growing_dent_is_followed(seed: int) -> None:
    """A 15 mm dent grown over 30 frames while the box slides: the dent's own points
    follow it (a rigid track would miss by its depth), and the rest does not drift."""
    clouds, truths, first = _sequence(seed, dent_m=0.015)
    err = _errors(clouds, truths, first)
    assert err.mean(axis=1).max() * 1e3 < 2.0, np.round(err.mean(axis=1) * 1e3, 2)
    start = truths[0][first]
    dent = (start[:, 2] > BOX[2] / 2 - 5e-3) & ((start[:, :2] ** 2).sum(axis=1) < 0.01**2)
    assert dent.sum() >= 5  # the first cloud's points on the dent's floor (13-15 mm deep)
    assert err[-1, dent].mean() < 0.35 * 0.015, err[-1, dent].mean()


def test_the_shape_takes_only_what_outlasts_the_noise() -> None:
    """The shape a track carries is its first cloud until a remainder beats
    ``TRACK_REANCHOR_M``: a rigid box's sampling noise never gets in, a dent does.
    And following returns a new track: the old one is kept unchanged for the caller."""
    rigid, _, _ = _sequence(0, dent_m=0.0, frames=11)
    dented, _, _ = _sequence(0, dent_m=0.015, frames=11)
    for clouds, changes in ((rigid, False), (dented, True)):
        track = Track.start(clouds[0])
        for cloud in clouds[1:]:
            before = track.points.copy()
            nxt = track.follow(cloud)
            assert np.array_equal(track.points, before)
            track = nxt
        moved = np.abs(track.shape - clouds[0]).max()
        assert (moved > TRACK_REANCHOR_M) == changes, moved
        assert changes or np.array_equal(track.shape, clouds[0].astype(np.float64))


def test_a_bump_that_lasts_one_frame_leaves_the_points_where_they_were() -> None:
    """A 6 mm dent in frame 5 only (a finger in front of the object, say): the shape keeps
    at most ``TRACK_REANCHOR_M`` of it, and the next frames' remainders cancel that in
    the points, which end as close to the truth as a rigid box's do."""
    depths = [0.006 if t == 5 else 0.0 for t in range(16)]
    clouds, truths, first = _sequence(0, 0.0, depths=depths)
    err = _errors(clouds, truths, first)
    rigid = _errors(*_sequence(0, 0.0, frames=16))
    start = truths[0][first]
    dent = (start[:, 2] > BOX[2] / 2 - 5e-3) & ((start[:, :2] ** 2).sum(axis=1) < 0.01**2)
    # (measured 1.04 against 1.00 mm; a track that kept the 2 mm it folded in would
    # leave the dent's points about 2 mm further off)
    assert err[10:, dent].mean() < 1.25 * rigid[10:, dent].mean(), err[10:, dent].mean()
    assert err[10:].mean() < rigid[10:].mean() + 2e-4

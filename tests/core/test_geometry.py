"""Tests of more.core.geometry, each against an independent reference.

References: brute-force numpy loops (Chamfer, kNN, Laplacian), scipy's Rotation
(quaternions, matrices, Wahba/Kabsch via ``align_vectors``), numpy QR
(Gram–Schmidt), Open3D (FPS, point-to-point ICP) and synthetic clouds moved by
known transforms.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from more.core import geometry as g

DTYPES = [torch.float32, torch.float64]


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def _cloud(rng: np.random.Generator, n: int, extent=(0.12, 0.08, 0.05)) -> np.ndarray:
    """Random points in an anisotropic box, metres (no symmetries, no ties)."""
    return rng.uniform(-0.5, 0.5, size=(n, 3)) * np.asarray(extent)


def _random_rt(rng: np.random.Generator, angle: float | None = None, t_scale: float = 0.05):
    """A random rotation (optionally of a fixed angle, radians) and translation, metres."""
    if angle is None:
        rot = Rotation.random(random_state=rng)
    else:
        axis = rng.normal(size=3)
        rot = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle)
    return rot.as_matrix(), rng.normal(size=3) * t_scale


def _t(x: np.ndarray, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x)).to(dtype)


# ----------------------------------------------------------------------------
# Brute-force references
# ----------------------------------------------------------------------------


def _chamfer_brute(a: np.ndarray, b: np.ndarray, variant: str) -> float:
    def one_way(x: np.ndarray, y: np.ndarray) -> float:
        total = 0.0
        for p in x:
            best = np.inf
            for q in y:
                d2 = float(((p - q) ** 2).sum())
                best = min(best, d2)
            total += best if variant == "squared" else np.sqrt(best)
        return total / len(x)

    return one_way(a, b) + one_way(b, a)


def _knn_brute(p: np.ndarray, k: int) -> np.ndarray:
    d = ((p[:, None, :] - p[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    return np.argsort(d, axis=1, kind="stable")[:, :k]


def _laplacian_brute(p: np.ndarray, nbrs: np.ndarray) -> np.ndarray:
    return p - p[nbrs].mean(axis=1)


def _strip(rng: np.random.Generator, nx: int = 24, ny: int = 6, h: float = 0.005) -> np.ndarray:
    """A flat jittered grid strip in the xy plane (jitter breaks kNN ties)."""
    xs, ys = np.meshgrid(np.arange(nx) * h, np.arange(ny) * h, indexing="ij")
    pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(nx * ny)], axis=1)
    pts[:, :2] += rng.uniform(-0.1, 0.1, size=(nx * ny, 2)) * h
    pts[:, 0] -= pts[:, 0].mean()
    return pts


def _bend(p: np.ndarray, radius: float) -> np.ndarray:
    """Wrap the strip onto a cylinder of the given radius (an isometric bend)."""
    x, y = p[:, 0], p[:, 1]
    return np.stack([radius * np.sin(x / radius), y, radius * (1 - np.cos(x / radius))], axis=1)


# ----------------------------------------------------------------------------
# Farthest point sampling
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("np_dtype", [np.float32, np.float64])
@pytest.mark.parametrize("start", [0, 17])
def test_fps_selects_same_set_as_open3d(np_dtype, start):
    import open3d as o3d

    pts = _cloud(_rng(1), 3000).astype(np_dtype)
    k = 96
    ours = g.fps_np(pts, k, start=start)
    assert ours.shape == (k,) and ours.dtype == np.int64
    assert ours[0] == start and len(set(ours.tolist())) == k

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(pts.astype(np.float64))
    down = np.asarray(pcd.farthest_point_down_sample(k, start_index=start).points)
    lookup = {tuple(p): i for i, p in enumerate(pts.astype(np.float64))}
    theirs = {lookup[tuple(p)] for p in down}
    assert set(ours.tolist()) == theirs


def test_fps_batched_equals_per_element_and_is_deterministic():
    pts = _t(_cloud(_rng(2), 2 * 3 * 500).reshape(2, 3, 500, 3), torch.float32)
    idx = g.farthest_point_sample(pts, 20, start_index=5)
    assert idx.shape == (2, 3, 20) and idx.dtype == torch.long
    for i in range(2):
        for j in range(3):
            assert torch.equal(idx[i, j], g.farthest_point_sample(pts[i, j], 20, start_index=5))
    assert torch.equal(idx, g.farthest_point_sample(pts, 20, start_index=5))


def _fps_brute(pts: np.ndarray, k: int, start: int) -> np.ndarray:
    """Greedy FPS from scratch: each step the distance to every chosen point, in float64."""
    p = pts.astype(np.float64)
    chosen = [start]
    for _ in range(1, k):
        d2 = ((p[:, None, :] - p[chosen][None]) ** 2).sum(-1).min(axis=1)
        chosen.append(int(np.argmax(d2)))  # first maximum on ties
    return np.array(chosen)


@pytest.mark.parametrize("np_dtype", [np.float32, np.float64])
def test_fps_picks_the_greedy_choice_in_batches_and_ties(np_dtype):
    # Random clouds in a batch, and a grid whose distances tie exactly (ties go to the
    # lowest index), against greedy FPS recomputed from the chosen set at every step;
    # the tensor entry point gives the same indices on the tensor's device.
    rng = _rng(4)
    batch = _cloud(rng, 2 * 3 * 700).reshape(2, 3, 700, 3).astype(np_dtype)
    grid = np.stack(np.meshgrid(*[np.arange(6.0) * 0.01] * 3), axis=-1).reshape(-1, 3)
    for pts, k, start in ((batch, 64, 9), (grid.astype(np_dtype), 40, 0), (grid, 216, 5)):
        ours = g.fps_np(pts, k, start=start)
        flat = pts.reshape(-1, *pts.shape[-2:])
        want = np.stack([_fps_brute(c, k, start) for c in flat]).reshape(*pts.shape[:-2], k)
        assert ours.dtype == np.int64
        np.testing.assert_array_equal(ours, want)
        tensor = g.farthest_point_sample(torch.from_numpy(pts), k, start_index=start)
        assert tensor.dtype == torch.long
        np.testing.assert_array_equal(tensor.numpy(), want)


def test_fps_spreads_points_farther_than_any_other_greedy_choice():
    # Independent property: each chosen point maximises the distance to the points
    # chosen before it (checked by brute force in numpy).
    pts = _cloud(_rng(3), 400)
    idx = g.fps_np(pts, 12)
    for i in range(1, len(idx)):
        chosen = pts[idx[:i]]
        d = ((pts[:, None, :] - chosen[None]) ** 2).sum(-1).min(axis=1)
        assert d[idx[i]] == pytest.approx(d.max(), rel=0, abs=1e-15)


def test_fps_rejects_bad_input():
    pts = torch.zeros(10, 3)
    with pytest.raises(ValueError):
        g.farthest_point_sample(pts, 11)
    with pytest.raises(ValueError):
        g.farthest_point_sample(pts, 3, start_index=10)
    with pytest.raises(ValueError):
        g.farthest_point_sample(torch.zeros(10, 2), 3)
    for bad in (dict(k=11), dict(k=3, start=10)):
        with pytest.raises(ValueError):
            g.fps_np(np.zeros((10, 3)), **bad)
    with pytest.raises(ValueError):
        g.fps_np(np.zeros((10, 2)), 3)


def test_a_simulation_worker_runs_without_torch(tmp_path):
    # The generator's worker processes simulate, they do not run the model: importing
    # torch would cost each of them 1.5-2 s (core/geometry_np.py). One rigid episode,
    # generated and written in a fresh interpreter, must not load it.
    import subprocess
    import sys

    code = (
        "import sys; from pathlib import Path; from more.sim.generate import GenerateConfig, "
        "generate; generate(GenerateConfig(regime='rigid_np', episodes=1, out=Path(sys.argv[1]), "
        "progress=False)); print('torch' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "data")], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "False"
    assert (tmp_path / "data" / "manifest.json").is_file()


# ----------------------------------------------------------------------------
# Chamfer distance
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("variant", ["squared", "l2"])
def test_chamfer_matches_brute_force(dtype, variant):
    rng = _rng(4)
    a, b = _cloud(rng, 13), _cloud(rng, 9)
    ref = _chamfer_brute(a, b, variant)
    got = g.chamfer_distance(_t(a, dtype), _t(b, dtype), variant=variant)
    assert got.dtype == dtype and got.ndim == 0
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    assert float(got) == pytest.approx(ref, rel=tol)
    assert g.chamfer_np(a, b, variant) == pytest.approx(ref, rel=1e-12)


def test_chamfer_default_is_squared():
    rng = _rng(5)
    a, b = _cloud(rng, 10), _cloud(rng, 11)
    assert float(g.chamfer_distance(_t(a), _t(b))) == pytest.approx(
        _chamfer_brute(a, b, "squared"), rel=1e-12
    )


@pytest.mark.parametrize("variant", ["squared", "l2"])
def test_chamfer_batched_broadcast_and_chunked(monkeypatch, variant):
    rng = _rng(6)
    cands = np.stack([_cloud(rng, 12) for _ in range(4)])
    goal = _cloud(rng, 7)
    ref = np.array([_chamfer_brute(c, goal, variant) for c in cands])
    per = g.chamfer_distance(_t(cands), _t(goal), variant=variant, reduction="none")
    assert per.shape == (4,)
    np.testing.assert_allclose(per.numpy(), ref, rtol=1e-12)
    mean = g.chamfer_distance(_t(cands), _t(goal), variant=variant)
    assert float(mean) == pytest.approx(ref.mean(), rel=1e-12)
    # Chunks of one row, of row bands (4 rows) and of two whole clouds (the nearest
    # point of the goal's side is then combined across bands): the result must not change.
    # The gradient path (nearest indices, combined across bands) gives the same values
    # and the gradient of the one-chunk search.
    tracked = _t(cands).requires_grad_(True)
    whole = g.chamfer_distance(tracked, _t(goal), variant=variant)
    (grad,) = torch.autograd.grad(whole, tracked)
    for elems in (5, 30, 200):
        monkeypatch.setattr(g, "_PAIRWISE_CHUNK_ELEMS", elems)
        per_chunked = g.chamfer_distance(_t(cands), _t(goal), variant=variant, reduction="none")
        np.testing.assert_allclose(per_chunked.numpy(), ref, rtol=1e-12)
        tracked = _t(cands).requires_grad_(True)
        per_tracked = g.chamfer_distance(tracked, _t(goal), variant=variant, reduction="none")
        np.testing.assert_allclose(per_tracked.detach().numpy(), ref, rtol=1e-12)
        (again,) = torch.autograd.grad(per_tracked.mean(), tracked)
        torch.testing.assert_close(again, grad, rtol=0, atol=0)


@pytest.mark.parametrize("variant", ["squared", "l2"])
def test_chamfer_without_gradient_is_within_its_float32_bound(variant):
    # The no-gradient path (minima of |x|^2 + |y|^2 - 2 x.y, no indices) on float32
    # candidate clouds a few mm off a 5 cm goal, against the float64 brute force and
    # against the gradient path (nearest index, then the exact distance).
    F32 = torch.float32
    rng = _rng(16)
    goal = (_cloud(rng, 60, (0.05, 0.05, 0.05)) + np.array([0.45, 0.0, 0.03])).astype(np.float32)
    cands = (goal + rng.normal(size=(5, 60, 3)) * 0.002).astype(np.float32)
    ref = np.array([_chamfer_brute(c.astype(np.float64), goal, variant) for c in cands])
    fast = g.chamfer_distance(_t(cands, F32), _t(goal, F32), variant=variant, reduction="none")
    np.testing.assert_allclose(fast.numpy(), ref, rtol=1e-5)
    tracked = _t(cands, F32).requires_grad_(True)
    exact = g.chamfer_distance(tracked, _t(goal, F32), variant=variant, reduction="none")
    np.testing.assert_allclose(exact.detach().numpy(), ref, rtol=1e-6)
    # The cancellation floor: identical clouds read (nearly) zero, within the bound.
    floor = float(g.chamfer_distance(_t(goal, F32), _t(goal, F32), variant=variant))
    assert 0.0 <= floor < (1e-5 if variant == "l2" else 1e-9)  # under 0.01 mm


def test_squared_distance_factors_multiply_to_squared_distances():
    rng = _rng(17)
    x, y = _t(_cloud(rng, 11)[None]), _t(_cloud(rng, 7)[None])
    xa, ya = g.squared_distance_factors(x, y)
    assert xa.shape == (1, 11, 5) and ya.shape == (1, 7, 5)
    brute = ((x[0, :, None] - y[0, None]) ** 2).sum(-1)
    torch.testing.assert_close((xa @ ya.mT)[0], brute, rtol=0, atol=1e-15)


@pytest.mark.parametrize("dtype", DTYPES)
def test_argmin_last_is_torchs_argmin_with_ties_and_nans(dtype):
    """NumPy's argmin against torch's: the same first index of equal minima, of the first
    NaN, on a strided view, and torch's own where NumPy cannot serve."""
    rng = _rng(23)
    d = torch.from_numpy(rng.integers(0, 6, size=(4, 33, 100))).to(dtype)  # many ties
    d[1, 5, 40] = d[1, 5, 7] = float("nan")
    for view in (d, d.mT, d[:, ::2, 3:]):
        assert torch.equal(g.argmin_last(view), view.argmin(dim=-1))
    grad = d.clone().requires_grad_(True)
    for other in (grad, d.to(torch.bfloat16)):
        assert torch.equal(g.argmin_last(other), other.argmin(dim=-1))


@pytest.mark.parametrize("dtype", DTYPES)
def test_smallest_k_is_topks_indices_nearest_first(dtype):
    """NumPy's partition against torch's topk: the same indices in the same order where
    the values are distinct; with ties, the same values and, among equal ones, the lower
    index first; a strided view; torch's own where NumPy cannot serve."""
    rng = _rng(29)
    d = torch.from_numpy(rng.random((3, 40, 64))).to(dtype)
    for view in (d, d.mT, d[:, ::2, 5:]):
        for k in (1, 3, 16, view.shape[-1] - 1):
            assert torch.equal(g.smallest_k(view, k), view.topk(k, largest=False).indices)
    ties = torch.from_numpy(rng.integers(0, 5, size=(4, 30, 50))).to(dtype)
    for k in (3, 16):
        mine = g.smallest_k(ties, k)
        ref = ties.topk(k, largest=False)
        assert torch.equal(ties.gather(-1, mine), ref.values)
        vals = ties.gather(-1, mine)
        same = vals[..., 1:] == vals[..., :-1]
        assert bool((mine[..., 1:] > mine[..., :-1])[same].all())
    for other in (d.to(torch.bfloat16), d[..., :3]):  # no NumPy dtype; k = n
        assert torch.equal(g.smallest_k(other, 3), other.topk(3, largest=False).indices)
    nans = d.clone()
    nans[0, 3, [2, 9]] = float("nan")  # NaN is the largest, for NumPy and topk alike
    assert torch.equal(g.smallest_k(nans, 62), nans.topk(62, largest=False).indices)
    for edge, k in ((d, 0), (d[:0], 3)):  # nothing asked for; an empty batch
        assert torch.equal(g.smallest_k(edge, k), edge.topk(k, largest=False).indices)
    with pytest.raises(ValueError, match="k must be >= 0"):
        g.smallest_k(d, -1)


@pytest.mark.parametrize("dtype", DTYPES)
def test_smallest_k_unordered_is_the_same_set_with_the_kth_in_place(dtype):
    """``ordered=False``: the ordered indices as a set, on distinct values and on ties,
    with the k-th smallest in the last place (the interpolation's weight sum relies on
    it); on a tensor NumPy cannot serve, topk's indices in order."""
    rng = _rng(30)
    distinct = torch.from_numpy(rng.random((3, 40, 64))).to(dtype)
    ties = torch.from_numpy(rng.integers(0, 5, size=(4, 30, 50))).to(dtype)
    for d in (distinct, distinct.mT, ties):
        for k in (1, 3, 16):
            mine, ordered = g.smallest_k(d, k, ordered=False), g.smallest_k(d, k)
            assert mine.is_contiguous()
            assert torch.equal(mine.sort(dim=-1).values, ordered.sort(dim=-1).values)
            assert torch.equal(d.gather(-1, mine[..., -1:]), d.gather(-1, ordered[..., -1:]))
    for other in (distinct.to(torch.bfloat16), distinct[..., :3]):  # topk: sorted anyway
        assert torch.equal(g.smallest_k(other, 3, ordered=False), g.smallest_k(other, 3))


def test_the_numpy_kernels_are_whole_registered_ops():
    """torch's own check of a custom op: its schema, its fake (shape-only) kernel, which
    torch.compile and torch.export need, and its dispatch under autograd tracing."""
    d = torch.from_numpy(_rng(31).random((4, 30, 50)))
    for op, args in ((g._smallest_k_np, (d, 3, True)), (g._smallest_k_np, (d, 3, False)),
                     (g._argmin_last_np, (d,))):  # fmt: skip
        result = torch.library.opcheck(op, args)
        assert set(result.values()) == {"SUCCESS"}, result


def test_chamfer_gradients_finite_on_identical_clouds():
    a = _t(_cloud(_rng(7), 30)).requires_grad_(True)
    for variant in ("squared", "l2"):
        cd = g.chamfer_distance(a, a.detach().clone(), variant=variant)
        (grad,) = torch.autograd.grad(cd, a)
        assert cd.item() == 0.0 and torch.isfinite(grad).all()


# ----------------------------------------------------------------------------
# Best rigid fit and rigidity errors
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_best_rigid_fit_recovers_known_transform(dtype):
    rng = _rng(9)
    src = _cloud(rng, 200)
    rot, t = _random_rt(rng)
    dst = src @ rot.T + t
    r_hat, t_hat = g.best_rigid_fit(_t(src, dtype), _t(dst, dtype))
    assert r_hat.dtype == dtype and r_hat.shape == (3, 3) and t_hat.shape == (3,)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    np.testing.assert_allclose(r_hat.double().numpy(), rot, atol=tol)
    np.testing.assert_allclose(t_hat.double().numpy(), t, atol=tol)
    assert float(g.rigidity_error(_t(src, dtype), _t(dst, dtype))) < tol


def test_best_rigid_fit_with_scale_recovers_similarity():
    rng = _rng(10)
    src = _cloud(rng, 100)
    rot, t = _random_rt(rng)
    s = 1.7
    dst = s * src @ rot.T + t
    r_hat, t_hat, s_hat = g.best_rigid_fit(_t(src), _t(dst), with_scale=True)
    np.testing.assert_allclose(r_hat.numpy(), rot, atol=1e-10)
    np.testing.assert_allclose(t_hat.numpy(), t, atol=1e-10)
    assert float(s_hat) == pytest.approx(s, rel=1e-10)


def _scipy_fit(src: np.ndarray, dst: np.ndarray, w: np.ndarray | None = None):
    """Independent reference: weighted Wahba problem solved by scipy's align_vectors."""
    w = np.ones(len(src)) if w is None else w
    mu_s = (w[:, None] * src).sum(0) / w.sum()
    mu_d = (w[:, None] * dst).sum(0) / w.sum()
    rot, _ = Rotation.align_vectors(dst - mu_d, src - mu_s, weights=w)
    r = rot.as_matrix()
    return r, mu_d - r @ mu_s


def test_best_rigid_fit_weighted_noisy_matches_scipy():
    rng = _rng(11)
    src = _cloud(rng, 150)
    rot, t = _random_rt(rng)
    dst = src @ rot.T + t + rng.normal(scale=0.004, size=src.shape)
    w = rng.uniform(0.0, 2.0, size=len(src))
    r_ref, t_ref = _scipy_fit(src, dst, w)
    r_hat, t_hat = g.best_rigid_fit(_t(src), _t(dst), weights=_t(w))
    np.testing.assert_allclose(r_hat.numpy(), r_ref, atol=1e-9)
    np.testing.assert_allclose(t_hat.numpy(), t_ref, atol=1e-9)


def test_best_rigid_fit_corrects_reflection():
    rng = _rng(12)
    src = _cloud(rng, 80)
    dst = src * np.array([-1.0, 1.0, 1.0])  # a mirror image: no rotation maps it exactly
    r_hat, t_hat = g.best_rigid_fit(_t(src), _t(dst))
    assert float(torch.linalg.det(r_hat)) == pytest.approx(1.0, abs=1e-12)
    r_ref, t_ref = _scipy_fit(src, dst)
    np.testing.assert_allclose(r_hat.numpy(), r_ref, atol=1e-8)
    np.testing.assert_allclose(t_hat.numpy(), t_ref, atol=1e-8)


@pytest.mark.parametrize("dtype", DTYPES)
def test_best_rigid_fit_degenerate_inputs_stay_finite(dtype):
    rng = _rng(13)
    rot, t = _random_rt(rng)
    # Coincident points.
    src = np.tile([[0.01, 0.02, 0.03]], (10, 1))
    dst = src @ rot.T + t
    r_hat, t_hat, s_hat = g.best_rigid_fit(_t(src, dtype), _t(dst, dtype), with_scale=True)
    assert torch.isfinite(r_hat).all() and torch.isfinite(t_hat).all() and float(s_hat) == 1.0
    assert float(torch.linalg.det(r_hat)) == pytest.approx(1.0, abs=1e-5)
    moved = src @ r_hat.double().numpy().T + t_hat.double().numpy()
    np.testing.assert_allclose(moved, dst, atol=1e-6)
    # Collinear points: the line must still land on its image.
    line = np.linspace(0, 1, 12)[:, None] * np.array([0.1, 0.05, -0.02])
    dst = line @ rot.T + t
    r_hat, t_hat = g.best_rigid_fit(_t(line, dtype), _t(dst, dtype))
    assert torch.isfinite(r_hat).all()
    assert float(torch.linalg.det(r_hat)) == pytest.approx(1.0, abs=1e-5)
    assert float(g.rigidity_error(_t(line, dtype), _t(dst, dtype))) < 1e-6
    # All-zero weights count as uniform weights.
    src = _cloud(rng, 20)
    dst = src @ rot.T + t
    r0, t0 = g.best_rigid_fit(_t(src), _t(dst), weights=torch.zeros(20, dtype=torch.float64))
    np.testing.assert_allclose(r0.numpy(), rot, atol=1e-10)
    np.testing.assert_allclose(t0.numpy(), t, atol=1e-10)
    with pytest.raises(ValueError):
        g.best_rigid_fit(_t(src), _t(dst), weights=-torch.ones(20, dtype=torch.float64))


def test_rigidity_error_equals_nonrigid_noise_rms():
    rng = _rng(14)
    src = _cloud(rng, 3000)
    rot, t = _random_rt(rng)
    noise = rng.normal(scale=0.001, size=src.shape)
    dst = src @ rot.T + t + noise
    noise_rms = np.sqrt((noise**2).sum(1).mean())
    err = float(g.rigidity_error(_t(src), _t(dst)))
    assert err == pytest.approx(noise_rms, rel=0.01)
    # Exactly the residual of scipy's optimal fit.
    r_ref, t_ref = _scipy_fit(src, dst)
    ref = np.sqrt((((src @ r_ref.T + t_ref) - dst) ** 2).sum(1).mean())
    assert err == pytest.approx(ref, rel=1e-9)
    err32 = g.rigidity_error(_t(src, torch.float32), _t(dst, torch.float32))
    assert err32.dtype == torch.float32 and float(err32) == pytest.approx(ref, rel=1e-4)


# ----------------------------------------------------------------------------
# kNN and Laplacian coordinates
# ----------------------------------------------------------------------------


def test_knn_matches_brute_force(monkeypatch):
    p = _cloud(_rng(17), 120)
    ref = _knn_brute(p, 8)
    got = g._knn_indices(_t(p), 8)
    assert got.shape == (120, 8) and got.dtype == torch.long
    np.testing.assert_array_equal(got.numpy(), ref)
    assert not (got.numpy() == np.arange(120)[:, None]).any()
    monkeypatch.setattr(g, "_PAIRWISE_CHUNK_ELEMS", 300)  # several row chunks
    np.testing.assert_array_equal(g._knn_indices(_t(p), 8).numpy(), ref)
    # float32: neighbour distances agree with the brute-force sorted distances.
    got32 = g._knn_indices(_t(p, torch.float32), 8).numpy()
    d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))
    np.testing.assert_allclose(
        np.take_along_axis(d, got32, 1), np.take_along_axis(d, ref, 1), atol=1e-6
    )
    with pytest.raises(ValueError):
        g._knn_indices(_t(p), 120)


def test_laplacian_coordinates_match_brute_force_and_are_rigidly_equivariant():
    rng = _rng(18)
    p = _cloud(rng, 150)
    lap = g._laplacian_coordinates(_t(p), k=8)
    np.testing.assert_allclose(lap.numpy(), _laplacian_brute(p, _knn_brute(p, 8)), atol=1e-15)
    rot, t = _random_rt(rng)
    moved = p @ rot.T + t
    lap_moved = g._laplacian_coordinates(_t(moved), k=8)
    # L(R p + t) = R L(p): same local shape, expressed in the moved frame.
    np.testing.assert_allclose(lap_moved.numpy(), lap.numpy() @ rot.T, atol=1e-12)


def test_laplacian_error_rigid_invariance_and_bending():
    rng = _rng(19)
    flat = _strip(rng)
    rot, t = _random_rt(rng)
    # Same rigid motion applied to both clouds, or a translated prediction: error 0.
    assert float(g.laplacian_error(_t(flat @ rot.T + t), _t(flat @ rot.T + t))) < 1e-12
    assert float(g.laplacian_error(_t(flat + t), _t(flat))) < 1e-12
    bent_err = float(g.laplacian_error(_t(_bend(flat, 0.02)), _t(flat)))
    assert bent_err > 1e-5
    moved_err = float(g.laplacian_error(_t(_bend(flat, 0.02) @ rot.T + t), _t(flat @ rot.T + t)))
    assert moved_err == pytest.approx(bent_err, rel=1e-9)
    # Brute-force reference, the kNN graph taken on the target.
    nb = _knn_brute(flat, 8)
    diff = _laplacian_brute(_bend(flat, 0.02), nb) - _laplacian_brute(flat, nb)
    assert bent_err == pytest.approx(np.linalg.norm(diff, axis=1).mean(), rel=1e-9)
    # Stronger bending, larger error.
    assert float(g.laplacian_error(_t(_bend(flat, 0.01)), _t(flat))) > bent_err


def test_laplacian_error_uses_target_graph():
    rng = _rng(20)
    target = _cloud(rng, 60)
    pred = target + rng.normal(scale=0.01, size=target.shape)
    nb_t = _knn_brute(target, 6)
    ref = np.linalg.norm(
        _laplacian_brute(pred, nb_t) - _laplacian_brute(target, nb_t), axis=1
    ).mean()
    assert float(g.laplacian_error(_t(pred), _t(target), k=6)) == pytest.approx(ref, rel=1e-9)


# ----------------------------------------------------------------------------
# Rotations and transforms
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotation_6d_round_trip_with_scipy_matrices(dtype):
    mats = Rotation.random(200, random_state=21).as_matrix()
    d6 = _t(np.concatenate([mats[:, :, 0], mats[:, :, 1]], axis=1), dtype)  # first two columns
    back = g.rotation_6d_to_matrix(d6)
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    np.testing.assert_allclose(back.double().numpy(), mats, atol=tol)


def test_rotation_6d_of_random_vectors_is_gram_schmidt_rotation():
    d6 = _rng(22).normal(size=(100, 6))
    rot = g.rotation_6d_to_matrix(_t(d6)).numpy()
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        rot.transpose(0, 2, 1) @ rot, np.tile(np.eye(3), (100, 1, 1)), atol=1e-12
    )
    for i in range(100):
        a = np.stack([d6[i, :3], d6[i, 3:]], axis=1)  # (3, 2): the two given columns
        q, r = np.linalg.qr(a)
        q = q * np.sign(np.diag(r))  # QR with a positive diagonal = Gram–Schmidt
        np.testing.assert_allclose(rot[i, :, :2], q, atol=1e-12)
        np.testing.assert_allclose(rot[i, :, 2], np.cross(q[:, 0], q[:, 1]), atol=1e-12)
    # Leading batch dims and float32.
    r32 = g.rotation_6d_to_matrix(_t(d6.reshape(10, 10, 6), torch.float32))
    assert r32.shape == (10, 10, 3, 3) and r32.dtype == torch.float32


def test_quaternions_match_scipy():
    rots = Rotation.random(300, random_state=23)
    q = rots.as_quat()  # (x, y, z, w)
    np.testing.assert_allclose(g._quat_xyzw_to_matrix(_t(q)).numpy(), rots.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(
        g._quat_xyzw_to_matrix(_t(3.7 * q)).numpy(), rots.as_matrix(), atol=1e-12
    )
    got = g._matrix_to_quat_xyzw(_t(rots.as_matrix())).numpy()
    np.testing.assert_allclose(got, rots.as_quat(canonical=True), atol=1e-12)
    got32 = g._matrix_to_quat_xyzw(_t(rots.as_matrix(), torch.float32))
    assert got32.dtype == torch.float32
    np.testing.assert_allclose(got32.numpy(), rots.as_quat(canonical=True), atol=1e-6)


def test_matrix_to_quat_special_rotations():
    axes = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -2, 3]]
    rotvecs = [[0, 0, 0]]
    for ax in axes:
        u = np.asarray(ax, float) / np.linalg.norm(ax)
        rotvecs += [u * np.pi, u * (np.pi - 1e-7), u * 1e-9]
    rots = Rotation.from_rotvec(rotvecs)
    mats = rots.as_matrix()
    q = g._matrix_to_quat_xyzw(_t(mats)).numpy()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-14)
    assert (q[:, 3] >= 0).all()
    # Same rotation as scipy's quaternion (q and -q are the same rotation).
    ref = rots.as_quat()
    sign = np.sign((q * ref).sum(1))[:, None]
    np.testing.assert_allclose(q, sign * ref, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), mats, atol=1e-12)


def test_scale_rotation_matches_scipy_rotation_vectors():
    # Random rotations, tiny ones and ones just short of a half turn, each with its own
    # factor; scipy scales the rotation vector (the angle in [0, pi]) independently.
    rots = Rotation.concatenate(
        [
            Rotation.random(20, random_state=5),
            Rotation.from_rotvec([[1e-9, 0, 0], [0, 2e-8, -1e-8], [0, 0, np.pi - 1e-6]]),
        ]
    )
    a = np.linspace(-0.5, 3.0, len(rots))
    want = Rotation.from_rotvec(rots.as_rotvec() * a[:, None]).as_matrix()
    got = g.scale_rotation(_t(rots.as_matrix()), _t(a))
    np.testing.assert_allclose(got.numpy(), want, atol=1e-9)
    mats = _t(rots.as_matrix())
    np.testing.assert_allclose(g.scale_rotation(mats, 1.0).numpy(), rots.as_matrix(), atol=1e-12)
    eye = np.broadcast_to(np.eye(3), (len(rots), 3, 3))
    np.testing.assert_allclose(g.scale_rotation(mats, 0.0).numpy(), eye, atol=1e-15)
    half = g.scale_rotation(mats, 0.5)
    np.testing.assert_allclose((half @ half).numpy(), rots.as_matrix(), atol=1e-12)


def test_transform_points_np_and_rotation_z_match_scipy():
    rng = _rng(24)
    rots = Rotation.random(5, random_state=24)
    t = rng.normal(size=(5, 3))
    p = _cloud(rng, 30)
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = rots.as_matrix(), t
    out = g.transform_points_np(T, p)  # a batch of transforms on one cloud
    assert out.shape == (5, 30, 3)
    for i in range(5):
        np.testing.assert_allclose(out[i], rots[i].apply(p) + t[i], atol=1e-14)
    clouds = np.stack([p, 2 * p])  # one transform on a batch of clouds
    np.testing.assert_allclose(g.transform_points_np(T[0], clouds)[1], rots[0].apply(2 * p) + t[0],
                               atol=1e-14)  # fmt: skip
    with pytest.raises(ValueError, match="4, 4"):
        g.transform_points_np(T[0, :3], p)
    for yaw in (-2.5, 0.0, 0.3, np.pi):
        np.testing.assert_allclose(
            g.rotation_z(yaw), Rotation.from_euler("z", yaw).as_matrix(), atol=1e-15
        )


# ----------------------------------------------------------------------------
# Batched = per element
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_batched_results_equal_per_element(dtype):
    rng = _rng(25)
    bsz, n = 3, 120
    a = np.stack([_cloud(rng, n) for _ in range(bsz)])
    moves = [_random_rt(rng, np.deg2rad(4), 0.01) for _ in range(bsz)]
    b = np.stack(
        [
            (a[i] @ r.T + t + rng.normal(scale=0.001, size=(n, 3)))[rng.permutation(n)]
            for i, (r, t) in enumerate(moves)
        ]
    )
    at, bt = _t(a, dtype), _t(b, dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-10

    def close(x: torch.Tensor, y: torch.Tensor) -> None:
        torch.testing.assert_close(x, y, atol=tol, rtol=tol)

    cd = g.chamfer_distance(at, bt, reduction="none")
    rig = g.rigidity_error(at, at + 0.01 * bt)
    knn = g._knn_indices(at, 8)
    lap = g.laplacian_error(bt, at)
    r_b, t_b = g.best_rigid_fit(at, bt)
    assert cd.shape == rig.shape == lap.shape == (bsz,)
    for i in range(bsz):
        close(cd[i], g.chamfer_distance(at[i], bt[i]))
        close(rig[i], g.rigidity_error(at[i], at[i] + 0.01 * bt[i]))
        assert torch.equal(knn[i], g._knn_indices(at[i], 8))
        close(lap[i], g.laplacian_error(bt[i], at[i]))
        r_i, t_i = g.best_rigid_fit(at[i], bt[i])
        close(r_b[i], r_i)
        close(t_b[i], t_i)
    # Two leading dims behave like one.
    a4 = at.reshape(1, bsz, n, 3)
    close(g.chamfer_distance(a4, bt.reshape(1, bsz, n, 3), reduction="none")[0], cd)
    close(g.rigidity_error(a4, a4 + 0.01 * bt.reshape(1, bsz, n, 3))[0], rig)

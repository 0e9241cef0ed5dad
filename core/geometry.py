"""The geometry kernel: sampling, distances, rigid fits, rotations and Laplacians.

Conventions (docs/conventions.md): SI units (metres, radians); a point cloud is
``(N, 3)``, a batch ``(B, N, 3)``. Every torch function here accepts any number
of leading batch dimensions, ``(..., N, 3)``, works on float32 and float64 and
returns results in the input's dtype and device. There are no Python loops over
points; the only loop runs over farthest-point-sampling iterations (in numpy).

Functions ending in ``_np`` work on numpy arrays for the stages that work in numpy
(simulation, capture fusion, calibration, planning); those that need no torch live in
:mod:`more.core.geometry_np`, which a simulation worker imports without torch.
Rotation algebra outside the differentiable model path uses scipy's ``Rotation``, and
registration Open3D's ICP; this module keeps only what the model, the metrics and the
planner need.

Rotation conventions:

- A rotation matrix acts on column vectors, ``p' = R @ p``; a batch of clouds is
  transformed as ``points @ R.mT + t``.
- The 6D rotation representation (Zhou et al. 2019) is the first two COLUMNS of
  ``R`` concatenated: ``d6 = [R[:, 0], R[:, 1]]``.
- Quaternions are scalar-last ``(x, y, z, w)``, as scipy and ROS write them.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Literal, overload

import numpy as np
import torch
from torch import Tensor

from more.core.geometry_np import fps_np, rotation_z, transform_points_np

__all__ = [
    "best_rigid_fit",
    "chamfer_distance",
    "chamfer_np",
    "farthest_point_sample",
    "fps_np",
    "laplacian_error",
    "rigidity_error",
    "rotation_6d_to_matrix",
    "rotation_z",
    "scale_rotation",
    "transform_points_np",
]

ChamferVariant = Literal["squared", "l2"]
Reduction = Literal["mean", "none"]

# Largest number of pairwise-distance entries held at once by the chunked
# nearest-neighbour searches on a CPU (2**20 float32 entries = 4 MiB, which stays in the
# cache a core gets of a shared L3: on a 2-core EPYC slice with 2 MiB of L2 and 32 MiB
# of L3, the MPC's Chamfer cost of 480 clouds took 48 ms at 2**20, 61 ms at 2**18 and
# 143 ms at 2**22, measured in one run; 2**24 had been 2.2x slower than 2**22 on
# another). On a GPU, where a larger piece only means fewer launches, the size it had
# before that measurement.
_PAIRWISE_CHUNK_ELEMS = 1 << 20
_PAIRWISE_CHUNK_ELEMS_GPU = 1 << 22


def _chunk_elems(device: torch.device) -> int:
    return _PAIRWISE_CHUNK_ELEMS if device.type == "cpu" else _PAIRWISE_CHUNK_ELEMS_GPU


# ----------------------------------------------------------------------------
# Internal helpers
# ----------------------------------------------------------------------------


def _check_cloud(x: Tensor, name: str) -> None:
    """Raise ValueError unless ``x`` is a floating tensor of shape (..., N, 3), N >= 1."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim < 2 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., N, 3), got {tuple(x.shape)}")
    if x.shape[-2] == 0:
        raise ValueError(f"{name} is an empty point cloud (N = 0)")
    if not x.dtype.is_floating_point:
        raise ValueError(f"{name} must be a floating tensor, got {x.dtype}")


def _check_corresponding(a: Tensor, b: Tensor, name_a: str, name_b: str) -> None:
    """Both clouds valid, with point i of ``a`` corresponding to point i of ``b``."""
    _check_cloud(a, name_a)
    _check_cloud(b, name_b)
    if a.shape[-2] != b.shape[-2]:
        raise ValueError(
            f"{name_a} and {name_b} must have the same number of points, got {a.shape[-2]} "
            f"and {b.shape[-2]}"
        )


def _common_dtype(*xs: Tensor) -> torch.dtype:
    dtype = xs[0].dtype
    for x in xs[1:]:
        dtype = torch.promote_types(dtype, x.dtype)
    return dtype


def _flatten_pair(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor, torch.Size]:
    """Broadcast the leading dims of two clouds and flatten them to one batch dim.

    Returns ``a (B, N, 3)``, ``b (B, M, 3)`` in a common dtype, and the broadcast
    batch shape (``()`` for two unbatched clouds).
    """
    dtype = _common_dtype(a, b)
    batch = torch.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    a = a.to(dtype).expand(*batch, *a.shape[-2:]).reshape(-1, *a.shape[-2:])
    b = b.to(dtype).expand(*batch, *b.shape[-2:]).reshape(-1, *b.shape[-2:])
    return a, b, batch


def _gather_points(points: Tensor, idx: Tensor) -> Tensor:
    """``points (B, N, C)``, ``idx (B, ...)`` long -> ``(B, ..., C)``.

    ``out[b, i] = points[b, idx[b, i]]``.
    """
    b, c = points.shape[0], points.shape[-1]
    flat = idx.reshape(b, -1)
    out = torch.gather(points, 1, flat.unsqueeze(-1).expand(-1, -1, c))
    return out.reshape(*idx.shape, c)


def _safe_sqrt(x: Tensor) -> Tensor:
    """sqrt with a finite (zero) gradient at 0 instead of inf/NaN; NaN stays NaN (a cloud
    with a NaN point is no distance from anything, not a perfect match)."""
    positive = x > 0
    rest = torch.where(torch.isnan(x), x, torch.zeros_like(x))
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), rest)


def _chunks(bsz: int, n: int, m: int, device: torch.device) -> Iterator[tuple[slice, slice]]:
    """(clouds, rows) slices covering a ``(B, N, M)`` distance tensor in pieces of at most
    :func:`_chunk_elems` entries: whole clouds where a pair fits, else row bands.
    A piece that stays in cache is several times faster than a row band over the batch."""
    elems = _chunk_elems(device)
    clouds = max(1, elems // max(1, n * m))
    rows = n if clouds > 1 else max(1, elems // max(1, m))
    for b0 in range(0, bsz, clouds):
        for r0 in range(0, n, rows):
            yield slice(b0, b0 + clouds), slice(r0, r0 + rows)


def _nearest_both(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """Nearest neighbours both ways from one distance matrix per chunk: for ``x (B, N, 3)``
    and ``y (B, M, 3)``, the index into y of each x's nearest point ``(B, N)`` and the
    index into x of each y's nearest point ``(B, M)``.

    ``torch.cdist`` (matrix-multiply form, fast) on clouds shifted by a common offset;
    ties go to the lowest index both ways. Callers recompute the distances exactly from
    the indices, so they carry no cancellation error and have clean gradients.
    """
    bsz, n, _ = x.shape
    m = y.shape[1]
    with torch.no_grad():
        offset = x.mean(dim=1, keepdim=True)
        xs, ys = x - offset, y - offset
        idx_xy = torch.empty(bsz, n, dtype=torch.long, device=x.device)
        idx_yx = torch.zeros(bsz, m, dtype=torch.long, device=x.device)
        best = torch.full((bsz, m), float("inf"), dtype=x.dtype, device=x.device)
        for cl, rw in _chunks(bsz, n, m, x.device):
            d = torch.cdist(xs[cl, rw], ys[cl])  # (b, r, M)
            idx_xy[cl, rw] = argmin_last(d)
            val, at = d.min(dim=1)  # the first row band with a strictly smaller one wins
            better = val < best[cl]
            best[cl] = torch.where(better, val, best[cl])
            idx_yx[cl] = torch.where(better, at + rw.start, idx_yx[cl])
    return idx_xy, idx_yx


def squared_distance_factors(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """``x (..., N, 3)``, ``y (..., M, 3)`` -> ``(x, |x|^2, 1) (..., N, 5)`` and
    ``(-2 y, 1, |y|^2) (..., M, 5)``, whose products ``xa @ ya.mT`` are the squared
    distances ``|x|^2 + |y|^2 - 2 x.y`` of every pair.

    The matrix form of ``torch.cdist`` (with its cancellation error: shift both clouds
    near the origin first), as a single product: the ``(N, M)`` result is written once,
    where adding the two norms to a product took two more passes over it, and a CPU adds
    a ``(1, M)`` row to every row slowly (the MPC's Chamfer cost of 480 clouds: 48 -> 36
    ms; the model's contact features: 3.5 -> 1.5 ms a tool frame, batch 48).
    """
    one_x = torch.ones_like(x[..., :1])
    one_y = torch.ones_like(y[..., :1])
    xa = torch.cat([x, x.square().sum(dim=-1, keepdim=True), one_x], dim=-1)
    ya = torch.cat([-2.0 * y, one_y, y.square().sum(dim=-1, keepdim=True)], dim=-1)
    return xa, ya


def argmin_last(d: Tensor) -> Tensor:
    """The index of the first minimum along the last axis, as ``d.argmin(dim=-1)``.

    NumPy's argmin on a CPU float tensor that needs no gradient (a view, no copy):
    it is SIMD-vectorised over the last axis and releases the GIL, where torch's
    reduces a short last axis an element at a time. For the contact features'
    ``(24, 512, 100)`` distances, 1.6 -> 0.65 ms on one core. Both take the first
    of equal minima (and the first NaN), so the indices are the same.
    """
    if d.device.type != "cpu" or d.requires_grad or d.dtype not in (torch.float32, torch.float64):
        return d.argmin(dim=-1)
    return _argmin_last_np(d)


# NumPy's kernels behind registered ops, not plain calls: a TorchScript trace
# (more.model.traced) records an op and replays it on its inputs, where it would keep
# the result of a NumPy call as a constant.


@torch.library.custom_op("more::argmin_last", mutates_args=())
def _argmin_last_np(d: Tensor) -> Tensor:
    return torch.from_numpy(d.numpy().argmin(axis=-1))


@_argmin_last_np.register_fake
def _argmin_last_shape(d: Tensor) -> Tensor:  # for torch.compile and torch.export
    return d.new_empty(d.shape[:-1], dtype=torch.long)


@torch.library.custom_op("more::smallest_k", mutates_args=())
def _smallest_k_np(d: Tensor, k: int, ordered: bool) -> Tensor:
    a = d.numpy()
    idx = np.argpartition(a, k - 1, axis=-1)[..., :k]
    if not ordered:
        return torch.from_numpy(np.ascontiguousarray(idx))
    idx = np.sort(idx, axis=-1)
    order = np.argsort(np.take_along_axis(a, idx, axis=-1), axis=-1, kind="stable")
    return torch.from_numpy(np.take_along_axis(idx, order, axis=-1))


@_smallest_k_np.register_fake
def _smallest_k_shape(d: Tensor, k: int, ordered: bool) -> Tensor:
    return d.new_empty((*d.shape[:-1], k), dtype=torch.long)


def smallest_k(d: Tensor, k: int, ordered: bool = True) -> Tensor:
    """Indices of the ``k`` smallest values along the last axis: nearest first, the
    indices of ``d.topk(k, largest=False)``. Where not ``ordered``, the same set with the
    k-th smallest last and the others before it in no particular order (NumPy's
    partition promises that much), for callers whose result does not depend on more:
    a maximum over a group, or a sum that adds the k-th last.

    On a CPU float tensor, NumPy's partition (which releases the GIL) picks the ``k``
    and a stable sort of those orders them, ties by index. torch's ``topk`` on a
    short last axis costs 2-3x more here: the kNN groups of 32 centres in 512 points at
    batch 24, 3.7 against 1.6 ms on one core, and the 3 nearest of 32 centres for each
    of the 512 points, 4.2 against 2.1 ms. Without the sort, on another day: 2.2 ->
    1.6 ms for those groups and 3.3 -> 1.7 ms for the 3 nearest. The same indices
    except where equal values straddle the k-th place (``topk`` does not say which it
    keeps). Elsewhere (a GPU, other dtypes, k = 0 or the whole axis) it is ``topk``,
    sorted either way.
    """
    if k < 0:
        raise ValueError(f"k must be >= 0, got {k}")
    if (
        d.device.type != "cpu"
        or d.dtype not in (torch.float32, torch.float64)
        or d.ndim == 0
        or not 0 < k < d.shape[-1]
    ):
        return d.topk(k, dim=-1, largest=False).indices
    return _smallest_k_np(d.detach(), k, ordered)


def _nearest_sq_dists(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """Squared distance from each x to its nearest y ``(B, N)`` and from each y to its
    nearest x ``(B, M)``, in the clouds' dtype, without gradients.

    ``|x|^2 + |y|^2 - 2 x.y`` on clouds shifted by a common offset, and minima without
    indices: finding indices is what makes a search slow on a CPU (an argmin costs 10x
    a min here). The cancellation error is about the dtype's epsilon times the squared
    extent: in float32, 1e-10 m^2 for a 5 cm object, so a nearest distance of 1 mm is
    off by about 1e-4 of itself, and one of 0 reads about 0.005 mm (under 0.01 mm): an
    MPC cost or a float32 metric moves by a few 1e-6 of itself. For callers that need
    no gradient: the MPC cost and the metrics (:func:`chamfer_np` works in float64).
    """
    bsz, n, _ = x.shape
    m = y.shape[1]
    offset = x.mean(dim=1, keepdim=True)
    xa, ya = squared_distance_factors(x - offset, y - offset)
    d_xy = torch.empty(bsz, n, dtype=x.dtype, device=x.device)
    d_yx = torch.full((bsz, m), float("inf"), dtype=x.dtype, device=x.device)
    for cl, rw in _chunks(bsz, n, m, x.device):
        with torch.autocast(x.device.type, enabled=False):  # the clouds' dtype, always
            d = torch.bmm(xa[cl, rw], ya[cl].mT)
        d_xy[cl, rw] = d.amin(dim=-1)
        d_yx[cl] = torch.minimum(d_yx[cl], d.amin(dim=1))
    return d_xy.clamp_min_(0.0), d_yx.clamp_min_(0.0)


def _fit_flat(
    src: Tensor, dst: Tensor, weights: Tensor | None, with_scale: bool
) -> tuple[Tensor, Tensor, Tensor]:
    """Weighted Umeyama fit on flat batches ``(B, N, 3)``: returns R (B,3,3), t (B,3), s (B,)."""
    dtype = src.dtype
    bsz, n, _ = src.shape
    if weights is None:
        w = torch.full((bsz, n), 1.0 / n, dtype=dtype, device=src.device)
    else:
        wsum = weights.sum(dim=-1, keepdim=True)
        uniform = torch.full_like(weights, 1.0 / n)
        # All-zero weights fall back to uniform weights rather than dividing by zero.
        w = torch.where(wsum > 0, weights / torch.where(wsum > 0, wsum, 1.0), uniform)
    mu_s = (w.unsqueeze(-1) * src).sum(dim=1)
    mu_d = (w.unsqueeze(-1) * dst).sum(dim=1)
    # The 3x3 algebra runs in float64: cheap, and it keeps float32 fits accurate.
    xs = (src - mu_s.unsqueeze(1)).double()
    ys = (dst - mu_d.unsqueeze(1)).double()
    w64 = w.double()
    cov = torch.einsum("bn,bni,bnj->bij", w64, ys, xs)  # sum_n w y x^T, (B, 3, 3)
    u, sv, vh = torch.linalg.svd(cov)
    d = torch.sign(torch.linalg.det(u) * torch.linalg.det(vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    diag = torch.ones_like(sv)
    diag = torch.cat([diag[:, :2], d.unsqueeze(-1)], dim=-1)
    rot = (u * diag.unsqueeze(-2)) @ vh  # U diag(1, 1, d) V^T
    if with_scale:
        var_s = (w64 * xs.square().sum(dim=-1)).sum(dim=-1)
        # src counts as a single point (scale undetermined, set to 1) when its spread
        # is at rounding level relative to its coordinates.
        second = (w64 * src.double().square().sum(dim=-1)).sum(dim=-1)
        eps = torch.finfo(dtype).eps
        degenerate = var_s <= (64 * eps) ** 2 * second + torch.finfo(torch.float64).tiny
        scale = torch.where(
            degenerate, 1.0, (sv * diag).sum(dim=-1) / torch.where(degenerate, 1.0, var_s)
        )
    else:
        scale = torch.ones(bsz, dtype=torch.float64, device=src.device)
    rot_out = rot.to(dtype)
    scale_out = scale.to(dtype)
    t = mu_d - scale_out.unsqueeze(-1) * (rot_out @ mu_s.unsqueeze(-1)).squeeze(-1)
    return rot_out, t, scale_out


def _as_tensor(x: np.ndarray | Tensor) -> Tensor:
    """numpy array -> torch tensor without copying where possible (ints become float64)."""
    if isinstance(x, Tensor):
        return x
    arr = np.asarray(x)
    if not np.issubdtype(arr.dtype, np.floating):
        arr = arr.astype(np.float64)
    if not arr.flags.writeable:
        arr = arr.copy()
    return torch.from_numpy(np.ascontiguousarray(arr))


# ----------------------------------------------------------------------------
# Sampling and neighbours
# ----------------------------------------------------------------------------


def farthest_point_sample(points: Tensor, k: int, start_index: int = 0) -> Tensor:
    """Farthest point sampling (FPS): indices of ``k`` well-spread points.

    The first index is ``start_index``; each next one is the point whose squared
    distance to the already chosen set is largest, ties going to the lowest index.
    This is the algorithm of Open3D's ``PointCloud.farthest_point_down_sample(k)``
    (which starts at index 0) and it picks the same points. Distances are
    accumulated in float64, as Open3D does, so float32 input selects the same set.
    The loop is :func:`~more.core.geometry_np.fps_np`'s (one implementation, on the
    CPU; the model's own FPS is ``more.model.encoders.farthest_points``).

    Args:
        points: ``(..., N, 3)`` points, metres.
        k: number of samples, ``1 <= k <= N``.
        start_index: index of the first sample, the same for every batch element.

    Returns:
        ``(..., k)`` long indices into the N axis, in selection order, on the points'
        device. Deterministic.
    """
    _check_cloud(points, "points")
    n = points.shape[-2]
    if not 0 <= start_index < n:
        raise ValueError(f"start_index must be in [0, N={n}), got {start_index}")
    idx = fps_np(points.detach().cpu().numpy(), k, start=start_index)
    return torch.from_numpy(idx).to(points.device)


def _knn_indices(points: Tensor, k: int) -> Tensor:
    """Indices of the ``k`` nearest neighbours of every point, excluding the point itself.

    Args:
        points: ``(..., N, 3)`` metres.
        k: neighbours per point, ``1 <= k <= N - 1``.

    Returns:
        ``(..., N, k)`` long, sorted by increasing distance. A point's own index never
        appears in its row (duplicate points can still be each other's neighbours).
    """
    _check_cloud(points, "points")
    n = points.shape[-2]
    if not 1 <= k <= n - 1:
        raise ValueError(f"k must be in [1, N-1={n - 1}], got {k}")
    batch = points.shape[:-2]
    with torch.no_grad():
        pts = points.reshape(-1, n, 3)
        pts = pts - pts.mean(dim=1, keepdim=True)
        bsz = pts.shape[0]
        rows = max(1, _chunk_elems(pts.device) // max(1, bsz * n))
        chunks = []
        for s in range(0, n, rows):
            d = torch.cdist(pts[:, s : s + rows], pts)  # (B, r, N)
            r = d.shape[1]
            ar = torch.arange(r, device=points.device)
            d[:, ar, s + ar] = float("inf")  # exclude self
            chunks.append(d.topk(k, dim=-1, largest=False, sorted=True).indices)
        idx = torch.cat(chunks, dim=1)
    return idx.reshape(*batch, n, k)


# ----------------------------------------------------------------------------
# Distances and metrics
# ----------------------------------------------------------------------------


def chamfer_distance(
    a: Tensor,
    b: Tensor,
    variant: ChamferVariant = "squared",
    reduction: Reduction = "mean",
) -> Tensor:
    """Bidirectional Chamfer distance between two clouds (no correspondence needed).

    ``"squared"`` (the default, and the value the metrics report):
    mean over a of the squared distance to the nearest point of b, plus mean over
    b of the squared distance to the nearest point of a; unit m^2.
    ``"l2"``: the same with unsquared Euclidean distances; unit m (the MPC cost and the
    success threshold use it).

    Args:
        a: ``(..., N, 3)`` metres.
        b: ``(..., M, 3)`` metres; leading dims broadcast with ``a`` (e.g. many
            candidate clouds ``(C, N, 3)`` against one goal ``(M, 3)``).
        variant: ``"squared"`` or ``"l2"``.
        reduction: ``"none"`` gives one value per batch element ``(...)``;
            ``"mean"`` averages them to a scalar.

    Memory is bounded: pairwise distances are computed in chunks. Differentiable
    in both clouds: with a gradient to track, each nearest point is found first and
    its distance recomputed exactly; without one (planning, metrics) the minima are
    taken from the matrix form, several times faster on a CPU (the MPC cost of 480
    clouds: 0.78 -> 0.06-0.21 s) and within about 1e-10 m^2 in float32 (see
    ``_nearest_sq_dists``).
    """
    _check_cloud(a, "a")
    _check_cloud(b, "b")
    if variant not in ("squared", "l2"):
        raise ValueError(f"variant must be 'squared' or 'l2', got {variant!r}")
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    af, bf, batch = _flatten_pair(a, b)
    if torch.is_grad_enabled() and (af.requires_grad or bf.requires_grad):
        i_ab, i_ba = _nearest_both(af, bf)
        d2_ab = (af - _gather_points(bf, i_ab)).square().sum(dim=-1)
        d2_ba = (bf - _gather_points(af, i_ba)).square().sum(dim=-1)
    else:  # no gradient wanted: the minima alone
        d2_ab, d2_ba = _nearest_sq_dists(af, bf)
    if variant == "l2":
        d2_ab, d2_ba = _safe_sqrt(d2_ab), _safe_sqrt(d2_ba)
    per = (d2_ab.mean(dim=-1) + d2_ba.mean(dim=-1)).reshape(batch)
    return per.mean() if reduction == "mean" else per


def chamfer_np(a: np.ndarray, b: np.ndarray, variant: ChamferVariant = "squared") -> float:
    """numpy wrapper of :func:`chamfer_distance` (``"squared"`` by default, m^2).

    ``a (..., N, 3)``, ``b (..., M, 3)``; a batch is averaged to one float. It works in
    float64, so a trial's success (its final distance against the threshold) carries
    no float32 cancellation error.
    """
    a64, b64 = _as_tensor(a).double(), _as_tensor(b).double()
    return float(chamfer_distance(a64, b64, variant=variant, reduction="mean"))


@overload
def best_rigid_fit(
    src: Tensor,
    dst: Tensor,
    weights: Tensor | None = ...,
    with_scale: Literal[False] = ...,
) -> tuple[Tensor, Tensor]: ...
@overload
def best_rigid_fit(
    src: Tensor, dst: Tensor, weights: Tensor | None = ..., *, with_scale: Literal[True]
) -> tuple[Tensor, Tensor, Tensor]: ...
@overload
def best_rigid_fit(
    src: Tensor, dst: Tensor, weights: Tensor | None, with_scale: Literal[True]
) -> tuple[Tensor, Tensor, Tensor]: ...
def best_rigid_fit(
    src: Tensor,
    dst: Tensor,
    weights: Tensor | None = None,
    with_scale: bool = False,
) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
    """Least-squares rigid (or similarity) transform with known correspondences.

    Kabsch / Umeyama: minimises ``sum_i w_i |s R src_i + t - dst_i|^2`` over proper
    rotations (det R = +1; the reflection a plain SVD could return is corrected),
    so ``dst ≈ s * src @ R.mT + t``.

    Degenerate inputs give finite results: collinear or coincident points yield
    one of the optimal rotations; all-zero weights count as uniform weights; a
    zero-spread ``src`` gets scale 1. Gradients through the SVD are unreliable
    for such degenerate configurations.

    Args:
        src: ``(..., N, 3)`` metres.
        dst: ``(..., N, 3)`` metres, point i corresponding to ``src`` point i;
            leading dims broadcast.
        weights: optional non-negative ``(..., N)`` per-point weights.
        with_scale: also estimate a uniform scale ``s`` (Umeyama).

    Returns:
        ``R (..., 3, 3)``, ``t (..., 3)`` metres, and with ``with_scale`` also ``s (...)``.
    """
    _check_corresponding(src, dst, "src", "dst")
    n = src.shape[-2]
    dtype = _common_dtype(src, dst)
    batch = torch.broadcast_shapes(src.shape[:-2], dst.shape[:-2])
    w_flat: Tensor | None = None
    if weights is not None:
        if weights.shape[-1:] != (n,):
            raise ValueError(f"weights must have shape (..., {n}), got {tuple(weights.shape)}")
        if bool((weights < 0).any()):
            raise ValueError("weights must be non-negative")
        batch = torch.broadcast_shapes(batch, weights.shape[:-1])
        w_flat = weights.to(dtype).expand(*batch, n).reshape(-1, n)
    s_flat = src.to(dtype).expand(*batch, n, 3).reshape(-1, n, 3)
    d_flat = dst.to(dtype).expand(*batch, n, 3).reshape(-1, n, 3)
    rot, t, s = _fit_flat(s_flat, d_flat, w_flat, with_scale)
    rot, t, s = rot.reshape(*batch, 3, 3), t.reshape(*batch, 3), s.reshape(batch)
    if with_scale:
        return rot, t, s
    return rot, t


def rigidity_error(a: Tensor, b: Tensor) -> Tensor:
    """RMS residual (metres) of ``a`` after its best rigid fit onto ``b``, with correspondence.

    ``sqrt(mean_i |R a_i + t - b_i|^2)`` for the (R, t) of :func:`best_rigid_fit`;
    zero when b is a rigid motion of a.

    Args:
        a: ``(..., N, 3)`` metres.
        b: ``(..., N, 3)`` metres, point i corresponding to point i of ``a``.

    Returns:
        ``(...)`` one RMS per batch element, metres.
    """
    rot, t = best_rigid_fit(a, b)
    moved = a.to(rot.dtype) @ rot.mT + t.unsqueeze(-2)
    return _safe_sqrt((moved - b.to(rot.dtype)).square().sum(dim=-1).mean(dim=-1))


def _laplacian_coordinates(points: Tensor, k: int = 8, neighbours: Tensor | None = None) -> Tensor:
    """Uniform-weight Laplacian (differential) coordinates.

    ``L_i = p_i - mean_{j in kNN(i)} p_j``. Translation-invariant and rotation-
    equivariant: ``L(R p + t) = R L(p)``.

    Args:
        points: ``(..., N, 3)`` metres.
        k: neighbours per point when ``neighbours`` is not given.
        neighbours: optional ``(..., N, k)`` long neighbour indices (e.g. from
            :func:`_knn_indices` on another cloud with the same point order).

    Returns:
        ``(..., N, 3)`` metres.
    """
    _check_cloud(points, "points")
    if neighbours is None:
        neighbours = _knn_indices(points, k)
    n = points.shape[-2]
    if neighbours.ndim < 2 or neighbours.shape[-2] != n:
        raise ValueError(f"neighbours must have shape (..., {n}, k), got {tuple(neighbours.shape)}")
    batch = torch.broadcast_shapes(points.shape[:-2], neighbours.shape[:-2])
    kk = neighbours.shape[-1]
    pts = points.expand(*batch, n, 3).reshape(-1, n, 3)
    nb = neighbours.expand(*batch, n, kk).reshape(-1, n, kk)
    lap = pts - _gather_points(pts, nb).mean(dim=-2)
    return lap.reshape(*batch, n, 3)


def laplacian_error(pred: Tensor, target: Tensor, k: int = 8) -> Tensor:
    """Laplacian-coordinate error: how well ``pred`` keeps the local shape of ``target``.

    ``mean_i |L_i(pred) - L_i(target)|`` where the kNN graph (k neighbours, self
    excluded) is computed ON THE TARGET and used for both clouds, so the two
    Laplacians compare the same neighbourhoods; pred and target must share point
    order (point i is the same material point). It is invariant to translating
    pred, and to moving both clouds by the same rigid transform; it is not
    invariant to rotating pred alone, since a rotated prediction is wrong in the
    shared frame.

    Args:
        pred: ``(..., N, 3)`` metres.
        target: ``(..., N, 3)`` metres.
        k: neighbours per point.

    Returns:
        ``(...)`` one mean error per batch element, metres.
    """
    _check_corresponding(pred, target, "pred", "target")
    dtype = _common_dtype(pred, target)
    pred, target = pred.to(dtype), target.to(dtype)
    nb = _knn_indices(target, k)
    lap = _laplacian_coordinates
    diff = lap(pred, neighbours=nb) - lap(target, neighbours=nb)
    return _safe_sqrt(diff.square().sum(dim=-1)).mean(dim=-1)


# ----------------------------------------------------------------------------
# Rotations and transforms
# ----------------------------------------------------------------------------


def rotation_6d_to_matrix(d6: Tensor) -> Tensor:
    """6D rotation representation (Zhou et al. 2019) -> rotation matrix, by Gram–Schmidt.

    Convention: ``d6 = [a1, a2]`` holds the first two COLUMNS of R (not rows).
    ``b1 = a1 / |a1|``, ``b2 = normalise(a2 - (b1 . a2) b1)``, ``b3 = b1 x b2``,
    ``R = [b1 b2 b3]`` (columns). Any d6 with a1, a2 linearly independent gives a
    proper rotation (det +1); a degenerate d6 gives a finite, non-rotation matrix.

    Args:
        d6: ``(..., 6)``.

    Returns:
        ``(..., 3, 3)``.
    """
    if d6.shape[-1:] != (6,):
        raise ValueError(f"d6 must have shape (..., 6), got {tuple(d6.shape)}")
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def _quat_xyzw_to_matrix(q: Tensor) -> Tensor:
    """Quaternion ``(..., 4)`` scalar-last ``(x, y, z, w)`` -> rotation matrix ``(..., 3, 3)``.

    The quaternion is normalised first, so any non-zero quaternion is accepted.
    """
    if q.shape[-1:] != (4,):
        raise ValueError(f"q must have shape (..., 4), got {tuple(q.shape)}")
    qn = torch.nn.functional.normalize(q, dim=-1)
    x, y, z, w = qn.unbind(dim=-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        torch.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], dim=-1),
        torch.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], dim=-1),
        torch.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def _matrix_to_quat_xyzw(rot: Tensor) -> Tensor:
    """Rotation matrix ``(..., 3, 3)`` -> unit quaternion ``(..., 4)`` as ``(x, y, z, w)``, w >= 0.

    Shepperd's method, branch-free: of the four ways to recover the quaternion,
    the one dividing by the largest component is used, which is stable everywhere
    (including 180-degree rotations).
    """
    if rot.shape[-2:] != (3, 3):
        raise ValueError(f"rot must have shape (..., 3, 3), got {tuple(rot.shape)}")
    r = rot
    r00, r01, r02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    r10, r11, r12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    r20, r21, r22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    # 4 * (component)^2 for w, x, y, z.
    s = torch.stack(
        [
            1 + r00 + r11 + r22,
            1 + r00 - r11 - r22,
            1 - r00 + r11 - r22,
            1 - r00 - r11 + r22,
        ],
        dim=-1,
    )
    big = 0.5 * torch.sqrt(s.clamp(min=0.0))  # |w|, |x|, |y|, |z| candidates
    den = 4 * big.clamp(min=torch.finfo(rot.dtype).tiny)
    # Each candidate row is (x, y, z, w) computed from one large component.
    cand = torch.stack(
        [
            torch.stack([r21 - r12, r02 - r20, r10 - r01, 4 * big[..., 0] ** 2], dim=-1)
            / den[..., 0:1],
            torch.stack([4 * big[..., 1] ** 2, r01 + r10, r02 + r20, r21 - r12], dim=-1)
            / den[..., 1:2],
            torch.stack([r01 + r10, 4 * big[..., 2] ** 2, r12 + r21, r02 - r20], dim=-1)
            / den[..., 2:3],
            torch.stack([r02 + r20, r12 + r21, 4 * big[..., 3] ** 2, r10 - r01], dim=-1)
            / den[..., 3:4],
        ],
        dim=-2,
    )  # (..., 4, 4)
    pick = s.argmax(dim=-1)
    q = torch.gather(cand, -2, pick[..., None, None].expand(*pick.shape, 1, 4)).squeeze(-2)
    q = torch.nn.functional.normalize(q, dim=-1)
    return torch.where(q[..., 3:4] < 0, -q, q)


def scale_rotation(rot: Tensor, a: Tensor | float) -> Tensor:
    """``R^a``: the rotation about the same axis as ``rot (..., 3, 3)`` by ``a`` times its angle.

    ``a (...)`` broadcasts against the batch; 0 gives the identity, 1 gives ``rot``, 0.5 its
    square root. The angle is taken in [0, pi] (the shorter way round). Computed through
    the unit quaternion, whose half-angle is ``atan2(|v|, w)``; near the identity
    ``sin(a theta / 2) / sin(theta / 2)`` tends to ``a``, which is used below 1e-7.
    """
    q = _matrix_to_quat_xyzw(rot)  # w >= 0, so the half angle lies in [0, pi / 2]
    v, w = q[..., :3], q[..., 3:]
    s = v.norm(dim=-1, keepdim=True)  # sin(theta / 2)
    a_t = torch.as_tensor(a, dtype=rot.dtype, device=rot.device)
    a_t = a_t.expand(rot.shape[:-2]).unsqueeze(-1)
    half = a_t * torch.atan2(s, w)
    k = torch.where(s > 1e-7, torch.sin(half) / s.clamp(min=1e-12), a_t)
    return _quat_xyzw_to_matrix(torch.cat([v * k, torch.cos(half)], dim=-1))


@overload
def object_centre(points: Tensor) -> Tensor: ...
@overload
def object_centre(points: np.ndarray) -> np.ndarray: ...
def object_centre(points: np.ndarray | Tensor) -> np.ndarray | Tensor:
    """The object's centre as MoRE centres a cloud: the mean of its points, ``(..., 1, 3)``.

    The one place this is defined: the world model centres its input on it, and real
    perception gates jumps with it, so a cloud is centred once, in the model.
    """
    if isinstance(points, Tensor):
        return points.mean(dim=-2, keepdim=True)
    return np.asarray(points).mean(axis=-2, keepdims=True)

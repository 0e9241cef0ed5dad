"""The numpy half of the geometry kernel, importable without torch.

Simulation workers, capture fusion and calibration work in numpy. Importing torch
costs each worker process about 1.5-2 s, which data generation on many short-lived
workers pays again and again. The functions here have no torch behind them;
:mod:`more.core.geometry` re-exports them beside its torch kernel, and its
conventions (docs/conventions.md) hold here too.
"""

from __future__ import annotations

import numpy as np

__all__ = ["fps_np", "rotation_z", "transform_points_np"]


def fps_np(points: np.ndarray, k: int, start: int = 0) -> np.ndarray:
    """Farthest point sampling in numpy: ``(..., N, 3)`` -> ``(..., k)`` int64 indices.

    Each next index is the point whose squared distance (accumulated in float64) to the
    chosen set is largest, ties to the lowest index, the first one ``start``;
    :func:`more.core.geometry.farthest_point_sample` is this loop for tensors.
    tests/core check it against a brute-force greedy choice and Open3D's
    ``farthest_point_down_sample`` set. Open3D is not used here because it takes no
    batch and importing it costs a worker more than this loop.
    """
    pts = np.asarray(points)
    if pts.ndim < 2 or pts.shape[-1] != 3:
        raise ValueError(f"points must have shape (..., N, 3), got {pts.shape}")
    n = pts.shape[-2]
    if not 1 <= k <= n:
        raise ValueError(f"k must be in [1, N={n}], got {k}")
    if not 0 <= start < n:
        raise ValueError(f"start must be in [0, N={n}), got {start}")
    batch = pts.shape[:-2]
    flat = pts.reshape(-1, n, 3).astype(np.float64)
    rows = np.arange(flat.shape[0])
    idx = np.empty((flat.shape[0], k), dtype=np.int64)
    idx[:, 0] = start
    min_d2 = np.full(flat.shape[:2], np.inf)
    for i in range(1, k):
        last = flat[rows, idx[:, i - 1]]  # (B, 3)
        d2 = np.square(flat - last[:, None, :]).sum(axis=-1)
        np.minimum(min_d2, d2, out=min_d2)
        idx[:, i] = min_d2.argmax(axis=-1)  # first maximum on ties
    return idx.reshape(*batch, k)


def transform_points_np(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply ``T (..., 4, 4)`` to points ``p (..., N, 3)``: ``p @ R.T + t`` (T's last row unused).

    With the ``T_a_b`` naming (docs/conventions.md), ``transform_points_np(T_a_b, p_b)``
    gives ``p_a``; leading dims broadcast. Plain numpy (float64 for float64 input), so
    every stage that works in numpy moves points with the same arithmetic.
    """
    T = np.asarray(T)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"T must have shape (..., 4, 4), got {T.shape}")
    return np.asarray(p) @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]


def rotation_z(angle: float) -> np.ndarray:
    """The ``(3, 3)`` float64 rotation by ``angle`` radians about +z (a yaw)."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

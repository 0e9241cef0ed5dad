"""Camera models: pinhole intrinsics with Brown-Conrady or inverse Brown-Conrady distortion.

Both models share one polynomial on normalised image coordinates (x, y) with
coefficients ``dist = [k1, k2, p1, p2, k3]``::

    r2 = x^2 + y^2,  f = 1 + k1 r2 + k2 r2^2 + k3 r2^3
    P(x, y) = (x f + 2 p1 x y + p2 (r2 + 2 x^2),  y f + 2 p2 x y + p1 (r2 + 2 y^2))

- ``brown_conrady`` (OpenCV's model): distorted = P(undistorted);
- ``inverse_brown_conrady`` (RealSense colour streams): undistorted = P(distorted).

The other direction of each is P's inverse, solved by Gauss-Newton to ~1e-12.
Pixel coordinates put pixel centres at integers (OpenCV's convention).
"""

from __future__ import annotations

import numpy as np

from more.core.capture import CameraInfo
from more.core.errors import MoreError


def _poly(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    k1, k2, p1, p2, k3 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    f = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return np.stack(
        [
            x * f + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * f + 2 * p2 * x * y + p1 * (r2 + 2 * y * y),
        ],
        axis=-1,
    )


def _poly_jacobian(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    k1, k2, p1, p2, k3 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    f = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    df = k1 + 2 * k2 * r2 + 3 * k3 * r2 * r2  # d f / d r2
    j = np.empty((*xy.shape[:-1], 2, 2))
    j[..., 0, 0] = f + x * df * 2 * x + 2 * p1 * y + p2 * 6 * x
    j[..., 0, 1] = x * df * 2 * y + 2 * p1 * x + p2 * 2 * y
    j[..., 1, 0] = y * df * 2 * x + 2 * p2 * y + p1 * 2 * x
    j[..., 1, 1] = f + y * df * 2 * y + 2 * p2 * x + p1 * 6 * y
    return j


def _poly_inverse(target: np.ndarray, dist: np.ndarray, iters: int = 20) -> np.ndarray:
    xy = target.copy()
    for _ in range(iters):
        r = _poly(xy, dist) - target
        if np.abs(r).max(initial=0.0) < 1e-14:
            break
        step = np.linalg.solve(_poly_jacobian(xy, dist), r[..., None])[..., 0]
        xy = xy - step
    return xy


def distort_normalised(cam: CameraInfo, xy: np.ndarray) -> np.ndarray:
    """Ideal (undistorted) normalised coordinates -> distorted normalised coordinates."""
    xy = np.asarray(xy, dtype=np.float64)
    if cam.dist_model == "none" or not cam.dist.any():
        return xy
    if cam.dist_model == "brown_conrady":
        return _poly(xy, cam.dist)
    if cam.dist_model == "inverse_brown_conrady":
        return _poly_inverse(xy, cam.dist)
    raise MoreError(f"unknown distortion model {cam.dist_model!r}")


def undistort_normalised(cam: CameraInfo, xy: np.ndarray) -> np.ndarray:
    """Distorted normalised coordinates -> ideal normalised coordinates."""
    xy = np.asarray(xy, dtype=np.float64)
    if cam.dist_model == "none" or not cam.dist.any():
        return xy
    if cam.dist_model == "brown_conrady":
        return _poly_inverse(xy, cam.dist)
    if cam.dist_model == "inverse_brown_conrady":
        return _poly(xy, cam.dist)
    raise MoreError(f"unknown distortion model {cam.dist_model!r}")


def project(cam: CameraInfo, points_cam: np.ndarray) -> np.ndarray:
    """``(..., 3)`` points in the OpenCV camera frame -> ``(..., 2)`` distorted pixels."""
    p = np.asarray(points_cam, dtype=np.float64)
    xy = p[..., :2] / p[..., 2:3]
    d = distort_normalised(cam, xy)
    K = cam.K
    u = K[0, 0] * d[..., 0] + K[0, 1] * d[..., 1] + K[0, 2]
    v = K[1, 1] * d[..., 1] + K[1, 2]
    return np.stack([u, v], axis=-1)


def pixel_rays(cam: CameraInfo, uv: np.ndarray) -> np.ndarray:
    """``(..., 2)`` pixels -> ``(..., 3)`` ray directions with z = 1 (distortion removed)."""
    uv = np.asarray(uv, dtype=np.float64)
    K = cam.K
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    xy = undistort_normalised(cam, np.stack([x, y], axis=-1))
    return np.concatenate([xy, np.ones_like(xy[..., :1])], axis=-1)

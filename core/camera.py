"""Camera models: pinhole intrinsics with Brown-Conrady or inverse Brown-Conrady distortion.

Both models distort normalised image coordinates (x, y) with one polynomial in
``dist = [k1, k2, p1, p2, k3]``::

    r2 = x^2 + y^2,  f = 1 + k1 r2 + k2 r2^2 + k3 r2^3,  (a, b) = (x, y) or (x f, y f)
    P(x, y) = (x f + 2 p1 a b + p2 (r2 + 2 a^2),  y f + 2 p2 a b + p1 (r2 + 2 b^2))

- ``brown_conrady`` (OpenCV's model): distorted = P(undistorted), its tangential terms
  on the undistorted point, ``(a, b) = (x, y)``;
- ``inverse_brown_conrady`` (RealSense colour streams): distorted = P(undistorted) too,
  its tangential terms on the radially distorted point, ``(a, b) = (x f, y f)``, as the
  RealSense SDK projects (``rs2_project_point_to_pixel``, which its ``align`` uses to put
  depth into the colour image) and deprojects (``rs2_deproject_pixel_to_point``, that
  projection's inverse). The SDK's enum says this model "undistorts the image instead
  of distorting it"; its functions have not done so for years (the pinned SDK's are
  checked in ``tests/core/test_camera.py``), and depth aligned by the SDK lies where
  they put it, so this module follows the functions.

Undistortion is P's inverse, solved by Newton's method to a residual under 1e-14.
Pixel coordinates put pixel centres at integers (OpenCV's convention).
"""

from __future__ import annotations

import numpy as np

from more.core.capture import CameraInfo
from more.core.errors import MoreError


def _poly(xy: np.ndarray, dist: np.ndarray, modified: bool = False) -> np.ndarray:
    """P above; ``modified``: the tangential terms on the radially distorted point."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    f = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    a, b = (x * f, y * f) if modified else (x, y)
    return np.stack(
        [
            x * f + 2 * p1 * a * b + p2 * (r2 + 2 * a * a),
            y * f + 2 * p2 * a * b + p1 * (r2 + 2 * b * b),
        ],
        axis=-1,
    )


def _poly_jacobian(
    xy: np.ndarray, dist: np.ndarray, modified: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """P's Jacobian at ``xy``: its four entries ``(dPx/dx, dPx/dy, dPy/dx, dPy/dy)``,
    each of ``xy``'s shape less the last axis."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    f = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    df = k1 + 2 * k2 * r2 + 3 * k3 * r2 * r2  # d f / d r2
    # The radial part R = (x f, y f) and its Jacobian.
    rxx, rxy = f + 2 * x * x * df, 2 * x * y * df
    ryx, ryy = 2 * x * y * df, f + 2 * y * y * df
    if modified:  # (a, b) = R: its derivatives are R's
        a, b, axx, axy, byx, byy = x * f, y * f, rxx, rxy, ryx, ryy
    else:
        a, b, axx, axy, byx, byy = x, y, 1.0, 0.0, 0.0, 1.0
    # d/dx and d/dy of 2 p1 a b + p2 (r2 + 2 a^2) and of 2 p2 a b + p1 (r2 + 2 b^2)
    return (
        rxx + 2 * p1 * (axx * b + a * byx) + p2 * (2 * x + 4 * a * axx),
        rxy + 2 * p1 * (axy * b + a * byy) + p2 * (2 * y + 4 * a * axy),
        ryx + 2 * p2 * (axx * b + a * byx) + p1 * (2 * x + 4 * b * byx),
        ryy + 2 * p2 * (axy * b + a * byy) + p1 * (2 * y + 4 * b * byy),
    )


def _poly_inverse(
    target: np.ndarray, dist: np.ndarray, modified: bool = False, iters: int = 20
) -> np.ndarray:
    """Newton's method on P(xy) = target, each 2 x 2 step solved in closed form: a
    batched ``np.linalg.solve`` of 2 x 2 systems took 5x as long over a supersampled
    848 x 480 image's pixels."""
    xy = target.copy()
    for _ in range(iters):
        r = _poly(xy, dist, modified) - target
        if np.abs(r).max(initial=0.0) < 1e-14:
            break
        jxx, jxy, jyx, jyy = _poly_jacobian(xy, dist, modified)
        det = jxx * jyy - jxy * jyx
        rx, ry = r[..., 0], r[..., 1]
        xy = xy - np.stack([(jyy * rx - jxy * ry) / det, (jxx * ry - jyx * rx) / det], axis=-1)
    return xy


def distort_normalised(cam: CameraInfo, xy: np.ndarray) -> np.ndarray:
    """Ideal (undistorted) normalised coordinates -> distorted normalised coordinates."""
    xy = np.asarray(xy, dtype=np.float64)
    if cam.dist_model == "none" or not cam.dist.any():
        return xy
    if cam.dist_model == "brown_conrady":
        return _poly(xy, cam.dist)
    if cam.dist_model == "inverse_brown_conrady":
        return _poly(xy, cam.dist, modified=True)
    raise MoreError(f"unknown distortion model {cam.dist_model!r}")


def undistort_normalised(cam: CameraInfo, xy: np.ndarray) -> np.ndarray:
    """Distorted normalised coordinates -> ideal normalised coordinates."""
    xy = np.asarray(xy, dtype=np.float64)
    if cam.dist_model == "none" or not cam.dist.any():
        return xy
    if cam.dist_model == "brown_conrady":
        return _poly_inverse(xy, cam.dist)
    if cam.dist_model == "inverse_brown_conrady":
        return _poly_inverse(xy, cam.dist, modified=True)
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

"""Camera models against OpenCV's projection and against each other."""

from __future__ import annotations

import cv2
import numpy as np

from more.core.camera import pixel_rays, project
from more.core.capture import CameraInfo

K = np.array([[645.0, 0.0, 641.0], [0.0, 644.0, 362.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.055, 0.066, -0.0005, 0.0007, -0.021])


def _points(n: int = 200) -> np.ndarray:
    rng = np.random.default_rng(0)
    p = rng.uniform([-0.5, -0.3, 0.6], [0.5, 0.3, 1.5], size=(n, 3))
    return p


def test_brown_conrady_matches_opencv() -> None:
    cam = CameraInfo(1280, 720, K, "brown_conrady", DIST)
    p = _points()
    ref, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K, DIST)
    assert np.abs(project(cam, p) - ref.reshape(-1, 2)).max() < 1e-9
    rays = pixel_rays(cam, project(cam, p))
    assert np.abs(rays - p / p[:, 2:3]).max() < 1e-10
    ref_undist = cv2.undistortPoints(ref, K, DIST, criteria=(3, 100, 1e-14)).reshape(-1, 2)
    assert np.abs(rays[:, :2] - ref_undist).max() < 1e-8


def _sdk_intrinsics(cam: CameraInfo, model: str) -> object:
    import pyrealsense2 as rs

    i = rs.intrinsics()
    i.width, i.height = cam.width, cam.height
    i.fx, i.fy, i.ppx, i.ppy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    i.model = getattr(rs.distortion, model)
    i.coeffs = [float(c) for c in cam.dist]
    return i


def test_inverse_brown_conrady_is_the_realsense_sdks() -> None:
    """Projection and deprojection as the RealSense SDK's own functions compute them (its
    align puts depth into the colour image with them), over the whole image: float32
    in the SDK, ten fixed-point rounds in its deprojection."""
    import pyrealsense2 as rs

    cam = CameraInfo(1280, 720, K, "inverse_brown_conrady", DIST)
    intr = _sdk_intrinsics(cam, "inverse_brown_conrady")
    p = _points()
    sdk_uv = np.array([rs.rs2_project_point_to_pixel(intr, q.tolist()) for q in p])
    assert np.abs(project(cam, p) - sdk_uv).max() < 5e-4
    u, v = np.meshgrid(np.linspace(0, 1279, 17), np.linspace(0, 719, 11))
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    sdk_rays = np.array([rs.rs2_deproject_pixel_to_point(intr, q.tolist(), 1.0) for q in uv])
    ours = pixel_rays(cam, uv)
    # As pixels: the rays projected back with the (exact) model agree to float32.
    assert np.abs(project(cam, sdk_rays) - project(cam, ours)).max() < 5e-4
    assert np.abs(project(cam, ours) - uv).max() < 1e-8  # and ours undo it exactly
    # The SDK's coefficients distort like OpenCV's (tangential terms aside): not the
    # other way round, which would put corner pixels many pixels away.
    fwd = CameraInfo(1280, 720, K, "brown_conrady", DIST)
    assert np.abs(project(cam, p) - project(fwd, p)).max() < 0.05
    none = CameraInfo(1280, 720, K)
    assert np.abs(project(cam, p) - project(none, p)).max() > 2.0


def test_distortion_jacobians_match_finite_differences() -> None:
    """The Gauss-Newton inverse's Jacobian, both tangential forms, against central
    differences (a wrong one converges slowly or not at all)."""
    from more.core.camera import _poly, _poly_jacobian

    xy = np.random.default_rng(1).uniform(-0.9, 0.9, (50, 2))
    h = 1e-6
    for modified in (False, True):
        num = np.stack(
            [(_poly(xy + h * e, DIST, modified) - _poly(xy - h * e, DIST, modified)) / (2 * h)
             for e in np.eye(2)], axis=-1)  # fmt: skip
        jxx, jxy, jyx, jyy = _poly_jacobian(xy, DIST, modified)
        ours = np.stack([np.stack([jxx, jxy], -1), np.stack([jyx, jyy], -1)], -2)
        assert np.abs(ours - num).max() < 1e-8

"""Camera models against OpenCV's projection and against each other."""

from __future__ import annotations

import cv2
import numpy as np

from more.core.camera import distort_normalised, pixel_rays, project, undistort_normalised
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


def test_inverse_brown_conrady_is_the_inverse_direction() -> None:
    cam = CameraInfo(1280, 720, K, "inverse_brown_conrady", DIST)
    p = _points()
    uv = project(cam, p)
    # Deprojection applies the polynomial directly (RealSense's model): it must undo project.
    assert np.abs(pixel_rays(cam, uv) - p / p[:, 2:3]).max() < 1e-10
    fwd = CameraInfo(1280, 720, K, "brown_conrady", DIST)
    xy = p[:, :2] / p[:, 2:3]
    # The two models swap the roles of distort and undistort.
    assert np.allclose(undistort_normalised(cam, xy), distort_normalised(fwd, xy), atol=1e-14)
    assert np.allclose(distort_normalised(cam, xy), undistort_normalised(fwd, xy), atol=1e-12)
    # D455-sized coefficients move image corners by pixels, not by nothing.
    none = CameraInfo(1280, 720, K)
    assert np.abs(project(cam, p) - project(none, p)).max() > 2.0

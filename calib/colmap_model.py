"""CameraInfo and 4x4 poses as COLMAP sees them: cameras, ``Rigid3d`` and per-view PnP.

``brown_conrady`` is COLMAP's ``FULL_OPENCV`` with k4-k6 zero; ``inverse_brown_conrady``
(a D455's colour stream) has no COLMAP model, so its detections are undistorted through
``core.camera`` and solved on a ``PINHOLE`` camera of the same K; ``none`` is
``PINHOLE``. ``Rigid3d`` is target_from_source (``cam_from_world``), as
``T_target_source`` here.
"""

from __future__ import annotations

import numpy as np
import pycolmap

from more.core.camera import pixel_rays
from more.core.capture import CameraInfo
from more.core.errors import MoreError


def rigid(T: np.ndarray) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(np.ascontiguousarray(T[:3, :4], dtype=np.float64))


def matrix(r: pycolmap.Rigid3d | None) -> np.ndarray:
    if r is None:
        raise MoreError("the bundle adjustment left a pose unset")
    T = np.eye(4)
    T[:3, :4] = r.matrix()
    return T


def has_skew(cam: CameraInfo) -> bool:
    """Whether ``cam``'s K has a skew term, which COLMAP's camera models lack."""
    return bool(abs(cam.K[0, 1]) > 1e-9 * abs(cam.K[0, 0]))


def colmap_camera(cam: CameraInfo, camera_id: int) -> pycolmap.Camera:
    """The COLMAP camera that solves ``cam``'s detections (see :func:`solver_pixels`).
    COLMAP's camera models have no skew: a K with one is refused (solved as if it had
    none, its poses would be biased against the residuals reported with it)."""
    if has_skew(cam):
        raise MoreError(
            f"camera {camera_id}: its K has a skew term ({cam.K[0, 1]:g} px), which COLMAP's "
            "camera models have none of; use --solver scipy, or intrinsics without skew"
        )
    fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
    if cam.dist_model == "brown_conrady":
        k1, k2, p1, p2, k3 = np.asarray(cam.dist, float)[:5]
        params = [fx, fy, cx, cy, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]
        model = "FULL_OPENCV"
    else:
        params, model = [fx, fy, cx, cy], "PINHOLE"
    return pycolmap.Camera(model=model, width=cam.width, height=cam.height, params=params,
                           camera_id=camera_id)  # fmt: skip


def solver_pixels(cam: CameraInfo, uv: np.ndarray) -> np.ndarray:
    """The detections as the COLMAP camera of :func:`colmap_camera` sees them: as detected
    for brown_conrady and none, undistorted (K times the ray) for inverse_brown_conrady."""
    if cam.dist_model != "inverse_brown_conrady":
        return np.asarray(uv, np.float64)
    rays = pixel_rays(cam, uv)[:, :2]
    return rays * cam.K[[0, 1], [0, 1]] + cam.K[:2, 2]


def pnp_colmap(cam: CameraInfo, obj: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """``T_cam_board`` from one view by ``pycolmap.estimate_and_refine_absolute_pose``
    (LO-RANSAC, P3P, then refinement), on the camera of :func:`colmap_camera`; None if
    it fails. The bench compares it with :func:`more.calib.poses.pnp_points`."""
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = 4.0
    opts.ransac.random_seed = 0
    out = pycolmap.estimate_and_refine_absolute_pose(
        solver_pixels(cam, uv), np.asarray(obj, np.float64), colmap_camera(cam, 1), opts
    )
    return None if out is None else matrix(out["cam_from_world"])


FULL_OPENCV_HELD = [9, 10, 11]
"""k4, k5, k6 in ``FULL_OPENCV``'s params (fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6):
zero in the Brown-Conrady model, held there while the others are refined."""


def camera_info(c: pycolmap.Camera, depth_scale: float) -> CameraInfo:
    """The ``brown_conrady`` camera of a ``FULL_OPENCV`` COLMAP camera whose k4-k6 are zero,
    its depth in ``depth_scale`` metres per unit (COLMAP knows nothing of depth)."""
    fx, fy, cx, cy, k1, k2, p1, p2, k3, *rest = np.asarray(c.params, float)
    if c.model.name != "FULL_OPENCV" or any(rest):
        raise MoreError(f"camera {c.camera_id}: not a FULL_OPENCV camera with k4-k6 zero")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return CameraInfo(
        int(c.width), int(c.height), K, "brown_conrady", [k1, k2, p1, p2, k3], depth_scale
    )

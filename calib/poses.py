"""Rigid poses as the calibration handles them, and per-view PnP (the initial guess's first step).

Poses are 4x4 ``T_a_b`` matrices (docs/conventions.md); the solvers' parameters are
``(rvec, t)`` 6-vectors (Rodrigues, as OpenCV).
"""

from __future__ import annotations

import cv2
import numpy as np

from more.calib.board import BoardSpec, Detection
from more.core.camera import pixel_rays
from more.core.capture import CameraInfo
from more.core.errors import MoreError


def rt_to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, float).reshape(3)
    return T


def T_to_rt(T: np.ndarray) -> np.ndarray:
    rvec = cv2.Rodrigues(np.ascontiguousarray(T[:3, :3]))[0].reshape(3)
    return np.concatenate([rvec, T[:3, 3]])


def invert(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def pose_errors(
    est: dict[str, np.ndarray], truth: dict[str, np.ndarray], ref: str
) -> dict[str, dict[str, float]]:
    """Per camera: position (m) and rotation (deg) error of its pose relative to ``ref``."""
    out = {}
    for s in est:
        if s == ref:
            continue
        e = invert(est[ref]) @ est[s]
        t = invert(truth[ref]) @ truth[s]
        out[s] = {
            "position_m": float(np.linalg.norm(e[:3, 3] - t[:3, 3])),
            "rotation_deg": rotation_angle_deg(e[:3, :3].T @ t[:3, :3]),
        }
    return out


def try_pnp(cam: CameraInfo, spec: BoardSpec, d: Detection) -> np.ndarray | None:
    """``T_cam_board`` from one view (PnP on the undistorted corners), or None if it fails."""
    return pnp_points(cam, spec.corner_points()[d.ids], d.corners)


def pnp_points(cam: CameraInfo, obj: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
    """``T_cam_board`` from board points ``obj (n, 3)`` seen at pixels ``uv (n, 2)``.

    The pixels are undistorted through the camera model first, so every distortion
    model of ``core.camera`` works with OpenCV's pinhole PnP.
    """
    obj = np.ascontiguousarray(obj, dtype=np.float64)
    norm = np.ascontiguousarray(pixel_rays(cam, uv)[:, :2]).reshape(-1, 1, 2)
    for flag in (cv2.SOLVEPNP_IPPE, cv2.SOLVEPNP_SQPNP):
        ok, rvec, tvec = cv2.solvePnP(obj, norm, np.eye(3), None, flags=flag)
        if ok:
            rvec, tvec = cv2.solvePnPRefineLM(obj, norm, np.eye(3), None, rvec, tvec)
            T = rt_to_T(rvec, tvec)
            if np.isfinite(T).all() and T[2, 3] > 0:
                return T
    return None


def pnp(cam: CameraInfo, spec: BoardSpec, d: Detection) -> np.ndarray:
    T = try_pnp(cam, spec, d)
    if T is None:
        raise MoreError("PnP failed on a view")
    return T

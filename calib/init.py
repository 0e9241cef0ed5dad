"""The initial guess of the bundle adjustments: per-view PnP, then the chain over shared views.

- per-view PnP: ``pycolmap.estimate_and_refine_absolute_pose`` (LO-RANSAC, then
  refinement; OpenCV's IPPE + LM where it fails): bench/calib.py measured it a little
  closer to the rendered board poses than OpenCV's alone (median 0.11 against 0.12 mm,
  90th percentile 0.059 against 0.070 deg) at 2.8 against 1.3 ms a view, and its RANSAC
  keeps displaced corners out of the initial guess;
- board world: starting at the camera with the most views, board poses and cameras
  that share a view are placed breadth-first through the per-view PnP poses; a camera
  that shares no view with the others is named in an error;
- robot world: per camera, ``cv2.calibrateRobotWorldHandEye`` (the board plays the
  gripper-mounted "camera" and the static camera plays the "world" target of OpenCV's
  eye-in-hand formulation).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import cv2
import numpy as np

from more.calib.board import BoardSpec, Detection
from more.calib.colmap_model import pnp_colmap
from more.calib.poses import invert, pnp
from more.calib.views import MIN_VIEWS, Observations
from more.core.capture import CameraInfo
from more.core.errors import MoreError


def view_pose(cam: CameraInfo, spec: BoardSpec, d: Detection) -> np.ndarray:
    """One view's ``T_cam_board`` for the initial guess (the module's doc says which PnP)."""
    T = pnp_colmap(cam, spec.corner_points()[d.ids], d.corners)
    return T if T is not None else pnp(cam, spec, d)


def chain(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    obs: Observations,
    frames: list[int],
) -> tuple[dict[str, np.ndarray], dict[int, np.ndarray]]:
    """Initial ``T_ref_cam`` and ``T_ref_board`` by breadth-first search over shared views."""
    views = {k: v for k, v in obs.detections.items() if k[0] in frames}
    T_cam_board = {k: view_pose(cams[k[1]], spec, d) for k, d in views.items()}
    counts = {s: sum(1 for (_, ss) in views if ss == s) for s in cams}
    ref = max(cams, key=lambda s: counts[s])
    T_cam: dict[str, np.ndarray] = {ref: np.eye(4)}
    T_board: dict[int, np.ndarray] = {}
    queue: deque[tuple[str, Any]] = deque([("cam", ref)])
    while queue:
        kind, key = queue.popleft()
        if kind == "cam":
            for (f, s), T in T_cam_board.items():
                if s == key and f not in T_board:
                    T_board[f] = T_cam[key] @ T
                    queue.append(("board", f))
        else:
            for (f, s), T in T_cam_board.items():
                if f == key and s not in T_cam:
                    T_cam[s] = T_board[key] @ invert(T)
                    queue.append(("cam", s))
    lost = [s for s in cams if s not in T_cam]
    if lost:
        raise MoreError(
            f"camera {lost[0]} shares no board view with camera {ref} (directly or through "
            "other cameras); record views that it sees together with another camera"
        )
    return T_cam, T_board


def board_world_guess(
    cams: dict[str, CameraInfo], spec: BoardSpec, obs: Observations, frames: list[int]
) -> tuple[dict[str, np.ndarray], dict[int, np.ndarray], int]:
    """``T_world_cam``, ``T_world_board`` and the world frame (the first chained board)."""
    T_cam, T_board = chain(cams, spec, obs, frames)
    world_frame = min(T_board)
    to_world = invert(T_board[world_frame])
    T_cam = {s: to_world @ T for s, T in T_cam.items()}
    T_board = {f: to_world @ T for f, T in T_board.items()}
    return T_cam, T_board, world_frame


def robot_world_guess(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    views: dict[tuple[int, str], Any],
    flange: dict[int, np.ndarray],
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Per camera ``T_cam_base``, and ``T_flange_board`` from the best-covered camera."""
    T_cam_board = {k: view_pose(cams[k[1]], spec, d) for k, d in views.items()}
    T_cam_base: dict[str, np.ndarray] = {}
    T_board_flange: dict[str, np.ndarray] = {}
    for s in cams:
        mine = sorted(f for f, ss in views if ss == s)
        if len(mine) < MIN_VIEWS:
            raise MoreError(f"camera {s} sees the robot's board in {len(mine)} fitted frame(s)")
        A = [invert(T_cam_board[(f, s)]) for f in mine]  # board <- camera
        B = [invert(flange[f]) for f in mine]  # flange <- base
        r_cb, t_cb, r_bf, t_bf = cv2.calibrateRobotWorldHandEye(
            [a[:3, :3] for a in A],
            [a[:3, 3].reshape(3, 1) for a in A],
            [b[:3, :3] for b in B],
            [b[:3, 3].reshape(3, 1) for b in B],
        )
        T_cam_base[s] = np.eye(4)
        T_cam_base[s][:3, :3], T_cam_base[s][:3, 3] = r_cb, np.ravel(t_cb)
        T_board_flange[s] = np.eye(4)
        T_board_flange[s][:3, :3], T_board_flange[s][:3, 3] = r_bf, np.ravel(t_bf)
    best = max(cams, key=lambda s: sum(1 for (_, ss) in views if ss == s))
    return T_cam_base, invert(T_board_flange[best])

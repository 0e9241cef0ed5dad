"""The rig's bundle adjustment on pycolmap (Ceres): the problem as COLMAP sees it.

- cameras: one COLMAP camera per sensor, intrinsics held (they are the factory values,
  or ``cv2.calibrateCamera``'s from ``--intrinsics calibrate``: the bundle adjustment
  refines poses only). ``brown_conrady`` is COLMAP's ``FULL_OPENCV`` with k4-k6 zero
  (held with the rest of the intrinsics, so no subset manifold is needed);
  ``inverse_brown_conrady`` (a D455's colour stream) has no COLMAP model, so its
  detections are undistorted through ``core.camera`` and solved on a ``PINHOLE``
  camera of the same K; ``none`` is ``PINHOLE``;
- the rig: one sensor per camera, the first camera the reference sensor;
- frames: one per board pose, ``rig_from_world`` = ``T_ref_board`` (COLMAP's world is
  the board's frame, so every pose shares the board's corners);
- points: the board's corners, constant, one ``Point3D`` per corner id seen more than
  once (a track needs two observations);
- loss: Cauchy, Huber or soft-L1, its scale in pixels.

The config is built here: ``pycolmap.bundle_adjustment`` would also hold one frame's
pose, over-constraining a problem whose gauge the constant board points already fix.
``Rigid3d`` is target_from_source (``cam_from_world``), as ``T_target_source`` here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from more.calib.board import BoardSpec, Detection
from more.calib.poses import invert
from more.calib.solve import Row, outlier_limit
from more.core.camera import pixel_rays, project
from more.core.capture import CameraInfo
from more.core.errors import MoreError
from more.core.geometry import transform_points_np

LOSSES = {
    "cauchy": pycolmap.LossFunctionType.CAUCHY,
    "huber": pycolmap.LossFunctionType.HUBER,
    "soft_l1": pycolmap.LossFunctionType.SOFT_L1,
}


def rigid(T: np.ndarray) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(np.ascontiguousarray(T[:3, :4], dtype=np.float64))


def matrix(r: pycolmap.Rigid3d | None) -> np.ndarray:
    if r is None:
        raise MoreError("the bundle adjustment left a pose unset")
    T = np.eye(4)
    T[:3, :4] = r.matrix()
    return T


def colmap_camera(cam: CameraInfo, camera_id: int) -> pycolmap.Camera:
    """The COLMAP camera that solves ``cam``'s detections (see :func:`solver_pixels`)."""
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


@dataclass
class View:
    """One (frame, camera) view in the problem: its image's camera (sensor) and frame."""

    sensor: int
    frame: int
    detection: Detection
    uv: np.ndarray
    """The detection's corners in the solver's pixels."""


def solve_rig(
    cams: list[pycolmap.Camera],
    T_sensor_rig: list[np.ndarray],
    T_rig_board: list[np.ndarray],
    views: list[View],
    spec: BoardSpec,
    loss: str,
    scale: float,
    constant: tuple[bool, bool] = (False, False),
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """One Ceres solve: ``T_sensor_rig`` (the first is the reference, identity) and the
    frames' ``T_rig_board``; ``constant`` holds (sensors, frames)."""
    rec = pycolmap.Reconstruction()
    for c in cams:
        rec.add_camera(c)
    rig = pycolmap.Rig(rig_id=1)
    sensors = [pycolmap.sensor_t(pycolmap.SensorType.CAMERA, c.camera_id) for c in cams]
    rig.add_ref_sensor(sensors[0])
    for s, T in zip(sensors[1:], T_sensor_rig[1:], strict=True):
        rig.add_sensor(s, rigid(T))
    rec.add_rig(rig)
    tracks: dict[int, list[pycolmap.TrackElement]] = {}
    by_frame: dict[int, list[int]] = {}
    for i, v in enumerate(views):
        by_frame.setdefault(v.frame, []).append(i)
    for k, T in enumerate(T_rig_board):
        frame = pycolmap.Frame(frame_id=k + 1, rig_id=1, rig_from_world=rigid(T))
        images = []
        for i in by_frame.get(k, []):
            v = views[i]
            im = pycolmap.Image(name=str(i), keypoints=v.uv, camera_id=cams[v.sensor].camera_id,
                                image_id=i + 1)  # fmt: skip
            im.frame_id = k + 1
            frame.add_data_id(im.data_id)
            images.append(im)
            for idx, j in enumerate(v.detection.ids):
                tracks.setdefault(int(j), []).append(pycolmap.TrackElement(i + 1, idx))
        if images:
            rec.add_frame(frame)
            for im in images:
                rec.add_image(im)
    corners = spec.corner_points()
    config = pycolmap.BundleAdjustmentConfig()
    for j, els in tracks.items():
        if len(els) > 1:
            config.add_constant_point(rec.add_point3D(corners[j], pycolmap.Track(els)))
    for image_id in rec.images:
        config.add_image(image_id)
    for c in cams:
        config.set_constant_cam_intrinsics(c.camera_id)
    if constant[0]:
        for s in sensors[1:]:
            config.set_constant_sensor_from_rig_pose(s)
    if constant[1]:
        for frame_id in rec.frames:
            config.set_constant_rig_from_world_pose(frame_id)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    opts.refine_focal_length = opts.refine_principal_point = opts.refine_extra_params = False
    opts.ceres.loss_function_type = LOSSES[loss]
    opts.ceres.loss_function_scale = scale
    opts.ceres.solver_options.function_tolerance = 1e-12
    opts.ceres.solver_options.max_num_iterations = 200
    summary = pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()
    if summary.termination_type == pycolmap.BundleAdjustmentTerminationType.FAILURE:
        raise MoreError("the bundle adjustment failed (Ceres reports FAILURE)")
    rig = rec.rigs[1]
    T_sensor = [np.eye(4)] + [matrix(rig.sensor_from_rig(s)) for s in sensors[1:]]
    T_frames = [
        matrix(rec.frames[k + 1].rig_from_world) if k + 1 in rec.frames else T
        for k, T in enumerate(T_rig_board)
    ]
    return T_sensor, T_frames


def pixel_residuals(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    views: list[tuple[tuple[int, str], Detection]],
    T_cam_board: dict[tuple[int, str], np.ndarray],
) -> tuple[list[Row], np.ndarray]:
    """Every corner's reprojection residual in distorted pixels, through the camera's model."""
    corners = spec.corner_points()
    rows: list[Row] = []
    res = []
    for (f, s), d in views:
        pc = transform_points_np(T_cam_board[(f, s)], corners[d.ids])
        res.append(project(cams[s], pc) - d.corners)
        rows += [(f, s, int(j)) for j in d.ids]
    return rows, np.concatenate(res) if res else np.zeros((0, 2))


def solve_board_world_colmap(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    views: list[tuple[tuple[int, str], Detection]],
    T_cam: dict[str, np.ndarray],
    T_board: dict[int, np.ndarray],
    fixed_board: int,
    loss: str = "cauchy",
    scale: float = 1.0,
    rounds: int = 2,
) -> tuple[dict[str, np.ndarray], dict[int, np.ndarray], np.ndarray, list[Row]]:
    """As :func:`more.calib.solve.solve_board_world`, on pycolmap: a robust solve, then the
    outliers (over ``max(3 RMS, 1.5 px)``) left out and solved again, up to ``rounds``."""
    serials = list(T_cam)
    frames = sorted(T_board)
    ref = serials[0]
    colmap_cams = [colmap_camera(cams[s], i + 1) for i, s in enumerate(serials)]
    T_sensor = [invert(T_cam[s]) @ T_cam[ref] for s in serials]
    T_frames = [invert(T_cam[ref]) @ T_board[f] for f in frames]
    solver_uv = {k: solver_pixels(cams[k[1]], d.corners) for k, d in views}
    keep = {k: np.ones(len(d.ids), bool) for k, d in views}
    rows: list[Row] = []
    res = np.zeros((0, 2))
    for _ in range(rounds):
        problem = [
            View(serials.index(k[1]), frames.index(k[0]),
                 Detection(d.ids[keep[k]], d.corners[keep[k]]), solver_uv[k][keep[k]])
            for k, d in views
            if keep[k].any()
        ]  # fmt: skip
        T_sensor, T_frames = solve_rig(colmap_cams, T_sensor, T_frames, problem, spec, loss, scale)
        T_cam_board = {
            (f, s): T_sensor[serials.index(s)] @ T_frames[frames.index(f)] for (f, s), _ in views
        }
        rows, res = pixel_residuals(cams, spec, views, T_cam_board)
        err = np.linalg.norm(res, axis=1)
        was = np.concatenate([keep[k] for k, _ in views])
        now = err < outlier_limit(float(np.sqrt((err[was] ** 2).mean())))
        if np.array_equal(now, was):
            break
        split = np.cumsum([len(d.ids) for _, d in views])[:-1]
        keep = {k: m for (k, _), m in zip(views, np.split(now, split), strict=True)}
    final = np.concatenate([keep[k] for k, _ in views])
    T_world_ref = invert(T_frames[frames.index(fixed_board)])
    T_world_cam = {s: T_world_ref @ invert(T_sensor[i]) for i, s in enumerate(serials)}
    T_world_board = {f: T_world_ref @ T_frames[k] for k, f in enumerate(frames)}
    return T_world_cam, T_world_board, np.where(final[:, None], res, np.nan), rows

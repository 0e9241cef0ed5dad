"""The rig's bundle adjustment on pycolmap (Ceres): the problem as COLMAP sees it.

- cameras: one COLMAP camera per sensor. ``brown_conrady`` is COLMAP's ``FULL_OPENCV``
  with k4-k6 zero; ``inverse_brown_conrady`` (a D455's colour stream) has no COLMAP
  model, so its detections are undistorted through ``core.camera`` and solved on a
  ``PINHOLE`` camera of the same K; ``none`` is ``PINHOLE``. The intrinsics are held
  (the factory values, or ``cv2.calibrateCamera``'s), or refined with the poses
  (``--intrinsics refine``: fx, fy, cx, cy, k1, k2, p1, p2 and k3 of a ``FULL_OPENCV``
  camera, k4-k6 held at zero by a ``pyceres.SubsetManifold`` on its parameter block;
  an undistorted ``PINHOLE`` camera cannot be refined, its distortion is outside it);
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

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pycolmap

from more.calib.board import BoardSpec, Detection
from more.calib.colmap_model import (
    FULL_OPENCV_HELD,
    camera_info,
    colmap_camera,
    matrix,
    rigid,
    solver_pixels,
)
from more.calib.poses import invert
from more.calib.solve import Row, outlier_limit
from more.core.camera import project
from more.core.capture import CameraInfo
from more.core.errors import MoreError
from more.core.geometry import transform_points_np

LOSSES = {
    "cauchy": pycolmap.LossFunctionType.CAUCHY,
    "huber": pycolmap.LossFunctionType.HUBER,
    "soft_l1": pycolmap.LossFunctionType.SOFT_L1,
}

ANCHOR = np.array([0.0, 0.0, 0.0])
"""The robot world's one constant point (the flange's origin), seen exactly by the virtual
reference sensor in every frame: it gives that sensor an image, so that COLMAP refines the
other sensors' poses, and its residuals are zero and constant."""


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``T`` minimising ``|T src - dst|²`` (Kabsch). Not ``pycolmap.estimate_rigid3d``: it
    returns None for coplanar points, as a board's are; not ``core.geometry``'s
    ``best_rigid_fit``, which would import torch into the calibration for one SVD."""
    a, b = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - a).T @ (dst - b))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    T = np.eye(4)
    T[:3, :3] = Vt.T @ D @ U.T
    T[:3, 3] = b - T[:3, :3] @ a
    return T


@dataclass
class View:
    """One (frame, camera) view in the problem: its image's camera (sensor) and frame."""

    sensor: int
    frame: int
    detection: Detection
    uv: np.ndarray
    """The detection's corners in the solver's pixels."""


@dataclass
class RigProblem:
    """What :func:`solve_rig` solves: the cameras (``cams[0]`` the reference sensor),
    ``T_sensor_rig`` (the first the identity), the frames' ``T_rig_world``, the views and
    the board corners in COLMAP's world (``points[j]``: corner id j)."""

    cams: list[pycolmap.Camera]
    T_sensor_rig: list[np.ndarray]
    T_rig_world: list[np.ndarray]
    views: list[View]
    points: np.ndarray
    robot: bool = False
    """The robot world: the frames held (the robot measured them), the points free, and
    ``cams[0]`` a virtual reference sensor without detections (module doc)."""
    refine_intrinsics: bool = False
    """Refine every (real) camera's intrinsics with the poses; ``FULL_OPENCV`` cameras only."""


def _add_frames(
    rec: pycolmap.Reconstruction, p: RigProblem
) -> dict[int, list[pycolmap.TrackElement]]:
    """The frames and their images; returns each corner id's track. In the robot world,
    each frame also gets an image of the virtual reference sensor that sees one constant
    point, exactly (track id -1): COLMAP holds every sensor pose of a rig whose reference
    sensor has no image in the problem."""
    tracks: dict[int, list[pycolmap.TrackElement]] = {}
    by_frame: dict[int, list[int]] = {}
    for i, v in enumerate(p.views):
        by_frame.setdefault(v.frame, []).append(i)
    next_id = len(p.views) + 1
    for k, T in enumerate(p.T_rig_world):
        frame = pycolmap.Frame(frame_id=k + 1, rig_id=1, rig_from_world=rigid(T))
        images = []
        for i in by_frame.get(k, []):
            v = p.views[i]
            im = pycolmap.Image(name=str(i), keypoints=v.uv, camera_id=p.cams[v.sensor].camera_id,
                                image_id=i + 1)  # fmt: skip
            images.append(im)
            for idx, j in enumerate(v.detection.ids):
                tracks.setdefault(int(j), []).append(pycolmap.TrackElement(i + 1, idx))
        if not images:
            continue
        if p.robot:
            seen = transform_points_np(T, ANCHOR[None])
            im = pycolmap.Image(name=f"ref{k}", keypoints=seen[:, :2] / seen[:, 2:],
                                camera_id=p.cams[0].camera_id, image_id=next_id)  # fmt: skip
            tracks.setdefault(-1, []).append(pycolmap.TrackElement(next_id, 0))
            next_id += 1
            images.append(im)
        for im in images:
            im.frame_id = k + 1
            frame.add_data_id(im.data_id)
        rec.add_frame(frame)
        for im in images:
            rec.add_image(im)
    return tracks


def solve_rig(
    p: RigProblem, loss: str, scale: float
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """One Ceres solve; returns ``T_sensor_rig``, the frames' ``T_rig_world`` and the
    points (the board world: sensors and frames free, points held; the robot world:
    sensors and points free, frames held). With ``p.refine_intrinsics`` the refined
    parameters are written back into ``p.cams``."""
    rec = pycolmap.Reconstruction()
    for c in p.cams:
        rec.add_camera(c)
    rig = pycolmap.Rig(rig_id=1)
    sensors = [pycolmap.sensor_t(pycolmap.SensorType.CAMERA, c.camera_id) for c in p.cams]
    rig.add_ref_sensor(sensors[0])
    for s, T in zip(sensors[1:], p.T_sensor_rig[1:], strict=True):
        rig.add_sensor(s, rigid(T))
    rec.add_rig(rig)
    tracks = _add_frames(rec, p)
    config = pycolmap.BundleAdjustmentConfig()
    point_ids = {}
    for j, els in tracks.items():
        if len(els) > 1:
            xyz = ANCHOR if j < 0 else p.points[j]
            point_ids[j] = rec.add_point3D(xyz, pycolmap.Track(els))
            if p.robot and j >= 0:
                config.add_variable_point(point_ids[j])
            else:
                config.add_constant_point(point_ids[j])
    for image_id in rec.images:
        config.add_image(image_id)
    refined = [c for k, c in enumerate(p.cams) if p.refine_intrinsics and not (p.robot and k == 0)]
    held = {c.camera_id for c in p.cams} - {c.camera_id for c in refined}
    for camera_id in sorted(held):
        config.set_constant_cam_intrinsics(camera_id)
    if p.robot:
        for frame_id in rec.frames:
            config.set_constant_rig_from_world_pose(frame_id)
    opts = pycolmap.BundleAdjustmentOptions()
    opts.print_summary = False
    opts.refine_focal_length = opts.refine_principal_point = opts.refine_extra_params = bool(
        refined
    )
    opts.ceres.loss_function_type = LOSSES[loss]
    opts.ceres.loss_function_scale = scale
    opts.ceres.solver_options.function_tolerance = 1e-12
    opts.ceres.solver_options.max_num_iterations = 200
    if refined:
        summary = _solve_refining(opts, config, rec, refined)
    else:
        summary = pycolmap.create_default_bundle_adjuster(opts, config, rec).solve()
    if summary.termination_type == pycolmap.BundleAdjustmentTerminationType.FAILURE:
        raise MoreError("the bundle adjustment failed (Ceres reports FAILURE)")
    for c in refined:
        c.params = rec.cameras[c.camera_id].params.tolist()
    rig = rec.rigs[1]
    T_sensor = [np.eye(4)] + [matrix(rig.sensor_from_rig(s)) for s in sensors[1:]]
    T_frames = [
        matrix(rec.frames[k + 1].rig_from_world) if k + 1 in rec.frames else T
        for k, T in enumerate(p.T_rig_world)
    ]
    points = p.points.copy()
    for j, pid in point_ids.items():
        if j >= 0:
            points[j] = rec.points3D[pid].xyz
    return T_sensor, T_frames, points


def _solve_refining(
    opts: pycolmap.BundleAdjustmentOptions,
    config: pycolmap.BundleAdjustmentConfig,
    rec: pycolmap.Reconstruction,
    refined: list[pycolmap.Camera],
) -> pycolmap.BundleAdjustmentSummary:
    """The Ceres bundle adjuster with k4-k6 of each refined camera held at zero: COLMAP's
    own manifold on the camera block would refine every extra parameter of FULL_OPENCV."""
    import pyceres

    adjuster = pycolmap.create_default_ceres_bundle_adjuster(opts, config, rec)
    manifolds = []  # Ceres holds raw pointers: they must outlive the solve
    for c in refined:
        if c.model.name != "FULL_OPENCV":
            raise MoreError(
                f"camera {c.camera_id}: --intrinsics refine needs a brown_conrady camera "
                f"(FULL_OPENCV), not {c.model.name}"
            )
        manifolds.append(pyceres.SubsetManifold(len(c.params), FULL_OPENCV_HELD))
        adjuster.problem.set_manifold(rec.cameras[c.camera_id].params, manifolds[-1])
    summary = adjuster.solve()
    del manifolds
    return summary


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


def _rounds(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    views: list[tuple[tuple[int, str], Detection]],
    solve: Callable[[list[tuple[tuple[int, str], Detection]]], dict[tuple[int, str], np.ndarray]],
    rounds: int,
) -> tuple[np.ndarray, list[Row]]:
    """A robust solve (``solve``: the kept corners -> every view's ``T_cam_board``), then the
    outliers (over ``max(3 RMS, 1.5 px)``, the RMS from the median residual) left out and
    solved again, up to ``rounds``; returns the residuals in distorted pixels (NaN: an
    outlier left out) and their rows."""
    keep = {k: np.ones(len(d.ids), bool) for k, d in views}
    rows: list[Row] = []
    res = np.zeros((0, 2))
    for r in range(rounds):
        kept = [(k, Detection(d.ids[keep[k]], d.corners[keep[k]])) for k, d in views]
        rows, res = pixel_residuals(cams, spec, views, solve([v for v in kept if len(v[1].ids)]))
        err = np.linalg.norm(res, axis=1)
        was = np.concatenate([keep[k] for k, _ in views])
        now = err < outlier_limit(err[was])
        if np.array_equal(now, was) or r == rounds - 1:
            break  # the residuals are marked with the mask their poses were solved with
        split = np.cumsum([len(d.ids) for _, d in views])[:-1]
        keep = {k: m for (k, _), m in zip(views, np.split(now, split), strict=True)}
    final = np.concatenate([keep[k] for k, _ in views])
    return np.where(final[:, None], res, np.nan), rows


def _check_refinable(cams: dict[str, CameraInfo], refine: bool) -> None:
    odd = [s for s, c in cams.items() if refine and c.dist_model != "brown_conrady"]
    if odd:
        raise MoreError(
            f"--intrinsics refine refines brown_conrady cameras; {odd[0]} is "
            f"{cams[odd[0]].dist_model} (COLMAP has no model for inverse_brown_conrady): "
            "start from --intrinsics calibrate's, which rig.py does"
        )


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
    refine_intrinsics: bool = False,
) -> tuple[dict[str, np.ndarray], dict[int, np.ndarray], np.ndarray, list[Row]]:
    """As :func:`more.calib.solve.solve_board_world`, on pycolmap: one rig whose reference
    sensor is the first camera, one frame per board pose, the corners constant. With
    ``refine_intrinsics``, ``cams`` (brown_conrady) is updated in place with the refined
    intrinsics."""
    _check_refinable(cams, refine_intrinsics)
    serials = list(T_cam)
    frames = sorted(T_board)
    ref = serials[0]
    state = {
        "sensor": [invert(T_cam[s]) @ T_cam[ref] for s in serials],
        "frames": [invert(T_cam[ref]) @ T_board[f] for f in frames],
    }
    colmap_cams = [colmap_camera(cams[s], i + 1) for i, s in enumerate(serials)]

    def solve(kept: list[tuple[tuple[int, str], Detection]]) -> dict[tuple[int, str], np.ndarray]:
        problem = RigProblem(colmap_cams, state["sensor"], state["frames"], [
            View(serials.index(s), frames.index(f), d, solver_pixels(cams[s], d.corners))
            for (f, s), d in kept
        ], spec.corner_points(), refine_intrinsics=refine_intrinsics)  # fmt: skip
        state["sensor"], state["frames"], _ = solve_rig(problem, loss, scale)
        if refine_intrinsics:
            cams.update({s: camera_info(colmap_cams[i], cams[s].depth_scale)
                         for i, s in enumerate(serials)})  # fmt: skip
        return {(f, s): state["sensor"][serials.index(s)] @ state["frames"][frames.index(f)]
                for (f, s), _ in views}  # fmt: skip

    res, rows = _rounds(cams, spec, views, solve, rounds)
    T_world_ref = invert(state["frames"][frames.index(fixed_board)])
    T_world_cam = {s: T_world_ref @ invert(state["sensor"][i]) for i, s in enumerate(serials)}
    T_world_board = {f: T_world_ref @ T for f, T in zip(frames, state["frames"], strict=True)}
    return T_world_cam, T_world_board, res, rows


def solve_robot_world_colmap(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    views: dict[tuple[int, str], Detection],
    flange: dict[int, np.ndarray],
    T_cam_base: dict[str, np.ndarray],
    T_flange_board: np.ndarray,
    loss: str = "cauchy",
    scale: float = 1.0,
    rounds: int = 3,
    refine_intrinsics: bool = False,
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, list[Row]]:
    """As :func:`more.calib.solve.solve_robot_world`, on pycolmap: COLMAP's world is the
    flange, the rig is the base (its reference sensor virtual), one frame per flange pose
    held at the measured ``T_base_flange``, every camera a sensor (``sensor_from_rig`` =
    ``T_cam_base``) and the corners free points in the flange's frame; ``T_flange_board``
    is then the rigid fit of the board's corners to them. ``refine_intrinsics`` as in
    :func:`solve_board_world_colmap`."""
    _check_refinable(cams, refine_intrinsics)
    serials = list(cams)
    frames = sorted({f for f, _ in views})
    items = sorted(views.items())
    corners = spec.corner_points()
    virtual = pycolmap.Camera(model="PINHOLE", width=2, height=2, params=[1.0, 1.0, 0.0, 0.0],
                              camera_id=1)  # fmt: skip
    colmap_cams = [virtual] + [colmap_camera(cams[s], i + 2) for i, s in enumerate(serials)]
    T_frames = [flange[f] for f in frames]
    state = {
        "sensor": [np.eye(4)] + [T_cam_base[s] for s in serials],
        "points": transform_points_np(T_flange_board, corners),
        "board": T_flange_board,
    }

    def solve(kept: list[tuple[tuple[int, str], Detection]]) -> dict[tuple[int, str], np.ndarray]:
        problem = RigProblem(colmap_cams, state["sensor"], T_frames, [
            View(serials.index(s) + 1, frames.index(f), d, solver_pixels(cams[s], d.corners))
            for (f, s), d in kept
        ], state["points"], robot=True, refine_intrinsics=refine_intrinsics)  # fmt: skip
        state["sensor"], _, state["points"] = solve_rig(problem, loss, scale)
        if refine_intrinsics:
            cams.update({s: camera_info(colmap_cams[i + 1], cams[s].depth_scale)
                         for i, s in enumerate(serials)})  # fmt: skip
        seen = sorted({int(j) for _, d in kept for j in d.ids})
        state["board"] = rigid_fit(corners[seen], state["points"][seen])
        return {(f, s): state["sensor"][serials.index(s) + 1] @ flange[f] @ state["board"]
                for (f, s), _ in items}  # fmt: skip

    res, rows = _rounds(cams, spec, items, solve, rounds)
    T_base_cam = {s: invert(state["sensor"][i + 1]) for i, s in enumerate(serials)}
    return T_base_cam, state["board"], res, rows

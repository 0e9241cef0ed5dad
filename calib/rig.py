"""Joint multi-camera extrinsic calibration from ChArUco views: ``more calib rig``.

Pipeline:

1. detect the board's chessboard corners in every (frame, camera) image;
2. intrinsics: the factory values of ``cameras.json`` (distortion kept), or
   ``--intrinsics calibrate`` (``cv2.calibrateCamera`` per camera, Brown-Conrady);
3. per-view PnP on the undistorted corners (``cv2.solvePnP``, IPPE for planes);
4. chain: starting at one camera, board poses and cameras that share a view are
   placed breadth-first through the PnP poses; a camera that shares no view with
   the others is named in an error;
5. one joint bundle adjustment of all camera poses and board poses, the board
   corners fixed in the board frame (they are known), with a robust (soft-L1)
   loss, then outlier rejection (residuals over ``max(3 RMS, 1.5 px)``) and a
   second solve. Residuals are reprojection errors in distorted pixels, through
   the camera's own model.

Why scipy's least squares and not pycolmap's bundle adjuster: RealSense colour
streams use the inverse Brown-Conrady model, which is not among COLMAP's camera
models (its OPENCV model is the forward one), so pycolmap could only refine an
approximation of the factory distortion. The problem is small (6 parameters per
camera and per board pose) and has a known sparsity, which least_squares uses.

World frame: ``--world board``: the board's frame in the first fitted frame
that sees it. Frames ``k`` with ``k % holdout_every == holdout_every - 1`` are
left out of the fit, so that ``more calib check`` can report held-out errors.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import tyro
from scipy.optimize import least_squares
from scipy.sparse import lil_matrix

from more.calib.board import BOARD_NAME, BoardSpec, Detection, Detector, load_spec
from more.core.camera import pixel_rays, project
from more.core.capture import CameraInfo, Capture, open_capture, read_frames
from more.core.errors import MoreError
from more.core.folders import check_folder, claim_folder
from more.core.geometry import transform_points_np
from more.core.io import read_json, write_json_atomic

CaptureArg = Annotated[
    Path, tyro.conf.Positional, tyro.conf.arg(metavar="CAPTURE", help="capture folder")
]
MIN_VIEWS = 3
"""A camera needs board detections in at least this many fitted frames."""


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


@dataclass
class Observations:
    """Board detections: ``(frame, serial) -> Detection``."""

    detections: dict[tuple[int, str], Detection] = field(default_factory=dict)

    def frames_of(self, serial: str) -> list[int]:
        return sorted(f for f, s in self.detections if s == serial)


def detect_all(cap: Capture, spec: BoardSpec, min_corners: int = 6) -> Observations:
    det = Detector(spec, min_corners)
    obs = Observations()
    for f in cap.frames:
        for serial in f.cameras:
            d = det.detect(cap.color(serial, f.index))
            if d is not None:
                obs.detections[(f.index, serial)] = d
    return obs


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


def view_angle_deg(T_cam_board: np.ndarray, spec: BoardSpec) -> float:
    """Angle between the board's normal and the ray from the camera to the board's centre."""
    w, h = spec.size_m
    centre = T_cam_board[:3, :3] @ np.array([w / 2, h / 2, 0.0]) + T_cam_board[:3, 3]
    n = T_cam_board[:3, 2]
    return float(np.degrees(np.arccos(abs(n @ centre) / np.linalg.norm(centre))))


def drop_grazing_views(
    cams: dict[str, CameraInfo], spec: BoardSpec, obs: Observations, max_angle: float
) -> Observations:
    """Keep views whose board faces the camera within ``max_angle`` degrees (corners of a
    board seen nearly edge-on are detected with biases of pixels) and whose PnP solves."""
    kept = {}
    for k, d in obs.detections.items():
        T = try_pnp(cams[k[1]], spec, d)
        if T is not None and view_angle_deg(T, spec) <= max_angle:
            kept[k] = d
    return Observations(kept)


def calibrate_intrinsics(
    cap: Capture, spec: BoardSpec, obs: Observations, serial: str
) -> CameraInfo:
    cam = cap.cameras[serial]
    frames = obs.frames_of(serial)
    objs = [
        spec.corner_points()[obs.detections[(f, serial)].ids].astype(np.float32) for f in frames
    ]
    imgs = [obs.detections[(f, serial)].corners.astype(np.float32) for f in frames]
    _, K, dist, _, _ = cv2.calibrateCamera(
        objs, imgs, (cam.width, cam.height), cam.K.copy(), np.zeros(5),
        flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3,
    )  # fmt: skip
    return CameraInfo(cam.width, cam.height, K, "brown_conrady", dist.reshape(-1)[:5])


@dataclass
class RigConfig:
    """``more calib rig``: calibrate every camera's pose from ChArUco views."""

    capture: CaptureArg
    board: Path
    """Board spec (YAML), as printed."""
    out: Path
    """rig.json to write; the report goes to a folder beside it (``<out stem>_report/``)."""
    intrinsics: str = "factory"
    """factory (cameras.json, distortion kept) or calibrate (from the board views)."""
    world: str = "board"
    """board (the board frame in the first fitted frame that sees it) or robot (the robot's
    base; the board is on the flange and frames.jsonl holds T_base_flange per frame)."""
    holdout_every: int = 5
    """Leave every N-th frame out of the fit for held-out validation (0: use all)."""
    min_corners: int = 6
    max_view_angle: float = 70.0
    """Drop views whose board is seen more obliquely than this (degrees)."""
    report: bool = True

    def __post_init__(self) -> None:
        self.capture, self.board, self.out = Path(self.capture), Path(self.board), Path(self.out)
        if self.intrinsics not in ("factory", "calibrate"):
            raise MoreError("--intrinsics must be factory or calibrate")
        if self.world not in ("board", "robot"):
            raise MoreError("--world must be board or robot")
        if self.holdout_every < 0 or self.holdout_every == 1:
            raise MoreError("--holdout-every must be 0 or >= 2")


def is_held_out(frame: int, every: int) -> bool:
    return every > 0 and frame % every == every - 1


@dataclass
class RigResult:
    cameras: dict[str, CameraInfo]
    T_world_cam: dict[str, np.ndarray]
    T_world_board: dict[int, np.ndarray]
    residuals: dict[str, Any]
    fit_frames: list[int]
    seconds: float
    corners: dict[str, np.ndarray] = field(default_factory=dict)
    """Per camera, the corner pixels that the fit used (for the coverage plot)."""


def _chain(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    obs: Observations,
    frames: list[int],
) -> tuple[dict[str, np.ndarray], dict[int, np.ndarray]]:
    """Initial ``T_ref_cam`` and ``T_ref_board`` by breadth-first search over shared views."""
    views = {k: v for k, v in obs.detections.items() if k[0] in frames}
    T_cam_board = {k: pnp(cams[k[1]], spec, d) for k, d in views.items()}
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


def _bundle_adjust(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    obs: Observations,
    T_cam: dict[str, np.ndarray],
    T_board: dict[int, np.ndarray],
    fixed_board: int,
) -> tuple[dict[str, np.ndarray], dict[int, np.ndarray], np.ndarray, list[tuple[int, str, int]]]:
    serials = list(T_cam)
    boards = [f for f in sorted(T_board) if f != fixed_board]
    corners = spec.corner_points()
    rows: list[tuple[int, str, int]] = []  # (frame, serial, corner id)
    uv_obs = []
    for (f, s), d in sorted(obs.detections.items()):
        if f in T_board and s in T_cam:
            for j, uv in zip(d.ids, d.corners, strict=True):
                rows.append((f, s, int(j)))
                uv_obs.append(uv)
    uv = np.asarray(uv_obs)
    cam_idx = np.array([serials.index(s) for _, s, _ in rows])
    board_idx = np.array([boards.index(f) if f != fixed_board else -1 for f, _, _ in rows])
    X = corners[[j for _, _, j in rows]]
    T_fixed = T_board[fixed_board]

    # Parameters: T_cam_world (as rvec, t) per camera, then T_world_board per free board.
    x0 = np.concatenate(
        [*(T_to_rt(invert(T_cam[s])) for s in serials), *(T_to_rt(T_board[f]) for f in boards)]
    )
    nc = len(serials)

    def unpack(x: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
        cw = [rt_to_T(x[6 * i : 6 * i + 3], x[6 * i + 3 : 6 * i + 6]) for i in range(nc)]
        off = 6 * nc
        wb = [rt_to_T(x[off + 6 * i : off + 6 * i + 3], x[off + 6 * i + 3 : off + 6 * i + 6])
              for i in range(len(boards))]  # fmt: skip
        return cw, wb

    # The intrinsics are fixed, so the observations are undistorted once and the solver
    # works on the ideal image plane, in pixels (focal lengths times normalised
    # coordinates): no distortion model inside the loop. Distortion changes the local
    # pixel scale by a few per cent at most, so the weighting barely moves; the
    # reported residuals are recomputed in distorted pixels through the full model.
    focal = np.stack([np.array([cams[s].K[0, 0], cams[s].K[1, 1]]) for s in serials])[cam_idx]
    ideal = np.empty_like(uv)
    for i, s in enumerate(serials):
        sel = cam_idx == i
        ideal[sel] = pixel_rays(cams[s], uv[sel])[:, :2]

    def camera_points(x: np.ndarray) -> np.ndarray:
        cw, wb = unpack(x)
        pw = np.empty_like(X)
        for i in range(-1, len(boards)):
            sel = board_idx == i
            T = T_fixed if i < 0 else wb[i]
            pw[sel] = transform_points_np(T, X[sel])
        pc = np.empty_like(X)
        for i in range(nc):
            sel = cam_idx == i
            pc[sel] = transform_points_np(cw[i], pw[sel])
        return pc

    def residuals(x: np.ndarray, keep: np.ndarray) -> np.ndarray:
        pc = camera_points(x)
        out = (pc[:, :2] / pc[:, 2:3] - ideal) * focal
        return (out[keep]).reshape(-1)

    def pixel_residuals(x: np.ndarray) -> np.ndarray:
        pc = camera_points(x)
        out = np.empty_like(uv)
        for i, s in enumerate(serials):
            sel = cam_idx == i
            out[sel] = project(cams[s], pc[sel]) - uv[sel]
        return out

    def sparsity(keep: np.ndarray) -> lil_matrix:
        idx = np.nonzero(keep)[0]
        A = lil_matrix((2 * len(idx), len(x0)), dtype=int)
        for r, k in enumerate(idx):
            c = 6 * cam_idx[k]
            A[2 * r : 2 * r + 2, c : c + 6] = 1
            if board_idx[k] >= 0:
                b = 6 * nc + 6 * board_idx[k]
                A[2 * r : 2 * r + 2, b : b + 6] = 1
        return A

    x, keep = _robust_solve(residuals, sparsity, x0, len(X), rounds=2)
    cw, wb = unpack(x)
    T_world_cam = {s: invert(cw[i]) for i, s in enumerate(serials)}
    T_world_board = {fixed_board: T_fixed, **{f: wb[i] for i, f in enumerate(boards)}}
    full = pixel_residuals(x)
    return T_world_cam, T_world_board, np.where(keep[:, None], full, np.nan), rows


def outlier_limit(rms: float) -> float:
    """Corners whose residual (px) reaches this are outliers: max(3 RMS, 1.5 px)."""
    return max(3.0 * rms, 1.5)


def _robust_solve(
    residuals: Callable[[np.ndarray, np.ndarray], np.ndarray],
    sparsity: Callable[[np.ndarray], lil_matrix],
    x0: np.ndarray,
    n: int,
    rounds: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Soft-L1 least squares over the kept corners, then outlier rejection, up to ``rounds``
    solves or until the kept set stops changing. ``residuals(x, keep)`` gives the kept
    corners' (u, v) residuals; returns the solution and the boolean kept mask of n corners."""
    keep = np.ones(n, bool)
    x = x0
    for _ in range(rounds):
        sol = least_squares(
            residuals, x, jac_sparsity=sparsity(keep), loss="soft_l1", f_scale=1.0,
            x_scale="jac", args=(keep,), method="trf", xtol=1e-10, ftol=1e-10, gtol=1e-10,
        )  # fmt: skip
        x = sol.x
        err = np.linalg.norm(residuals(x, np.ones(n, bool)).reshape(-1, 2), axis=1)
        new_keep = err < outlier_limit(float(np.sqrt((err[keep] ** 2).mean())))
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    return x, keep


def calibrate_rig(cfg: RigConfig) -> RigResult:
    t0 = time.perf_counter()
    cap = open_capture(cfg.capture)
    spec = load_spec(cfg.board)
    obs = detect_all(cap, spec, cfg.min_corners)
    if not obs.detections:
        raise MoreError(f"{cfg.capture}: the board ({spec.describe()}) is never detected")
    frames = sorted({f.index for f in cap.frames if not is_held_out(f.index, cfg.holdout_every)})
    cams = dict(cap.cameras)
    if cfg.intrinsics == "calibrate":
        cams = {s: calibrate_intrinsics(cap, spec, obs, s) for s in cams}
    obs = drop_grazing_views(cams, spec, obs, cfg.max_view_angle)
    for s in cap.serials:
        n = sum(1 for f in obs.frames_of(s) if f in frames)
        if n < MIN_VIEWS:
            raise MoreError(
                f"camera {s} sees the board in {n} fitted frame(s) (views within "
                f"{cfg.max_view_angle:.0f} deg of face-on); it needs at least {MIN_VIEWS}"
            )
    if cfg.world == "robot":
        return _calibrate_robot(cfg, cap, cams, spec, obs, frames, t0)
    T_cam, T_board = _chain(cams, spec, obs, frames)
    world_frame = min(T_board)
    # Re-express the initial guess in the world frame (the board of world_frame).
    to_world = invert(T_board[world_frame])
    T_cam = {s: to_world @ T for s, T in T_cam.items()}
    T_board = {f: to_world @ T for f, T in T_board.items()}
    T_world_cam, T_world_board, res, rows = _bundle_adjust(
        cams, spec, obs, T_cam, T_board, world_frame
    )
    residuals = _summarise(res, rows, list(cams))
    residuals["world_frame"] = world_frame
    used = [(s, d) for (f, s), d in obs.detections.items() if f in T_world_board]
    return RigResult(cams, T_world_cam, T_world_board, residuals, frames,
                     time.perf_counter() - t0, _corners_by_camera(cams, used))  # fmt: skip


def _corners_by_camera(
    cams: dict[str, CameraInfo], views: list[tuple[str, Detection]]
) -> dict[str, np.ndarray]:
    """Every corner pixel each camera contributed to the fit, ``(P, 2)`` (the report's)."""
    corners: dict[str, list[np.ndarray]] = {s: [] for s in cams}
    for s, d in views:
        corners[s].append(d.corners)
    return {s: np.concatenate(v) if v else np.zeros((0, 2)) for s, v in corners.items()}


def _calibrate_robot(
    cfg: RigConfig,
    cap: Capture,
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    obs: Observations,
    frames: list[int],
    t0: float,
) -> RigResult:
    """Robot-world/hand-eye: every camera's ``T_base_cam`` and the board's ``T_flange_board``.

    Initialised per camera by ``cv2.calibrateRobotWorldHandEye`` (the board plays the
    gripper-mounted "camera" and the static camera plays the "world" target of
    OpenCV's eye-in-hand formulation), then refined jointly over every camera and view
    with the same robust, outlier-rejecting least squares as the board-world solve.
    """
    flange = {f.index: f.T_base_flange for f in cap.frames if f.T_base_flange is not None}
    frames = [f for f in frames if f in flange]
    if len(frames) < MIN_VIEWS:
        raise MoreError(
            f"{cfg.capture}: --world robot needs T_base_flange in frames.jsonl; "
            f"{len(frames)} fitted frame(s) have it"
        )
    views = {k: d for k, d in obs.detections.items() if k[0] in frames}
    T_cam_board = {k: pnp(cams[k[1]], spec, d) for k, d in views.items()}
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
    T_fb0 = invert(T_board_flange[best])

    serials = list(cams)
    corners = spec.corner_points()
    rows = [(f, s, int(j)) for (f, s), d in sorted(views.items()) for j in d.ids]
    uv = np.concatenate([d.corners for _, d in sorted(views.items())])
    cam_idx = np.array([serials.index(s) for _, s, _ in rows])
    X = corners[[j for _, _, j in rows]]
    base_flange = np.stack([flange[f] for f, _, _ in rows])
    focal = np.stack([np.array([cams[s].K[0, 0], cams[s].K[1, 1]]) for s in serials])[cam_idx]
    ideal = np.empty_like(uv)
    for i, s in enumerate(serials):
        ideal[cam_idx == i] = pixel_rays(cams[s], uv[cam_idx == i])[:, :2]
    nc = len(serials)
    x0 = np.concatenate([*(T_to_rt(T_cam_base[s]) for s in serials), T_to_rt(T_fb0)])

    def camera_points(x: np.ndarray) -> np.ndarray:
        T_fb = rt_to_T(x[6 * nc : 6 * nc + 3], x[6 * nc + 3 :])
        pf = transform_points_np(T_fb, X)
        pb = np.einsum("nij,nj->ni", base_flange[:, :3, :3], pf) + base_flange[:, :3, 3]
        pc = np.empty_like(pb)
        for i in range(nc):
            T = rt_to_T(x[6 * i : 6 * i + 3], x[6 * i + 3 : 6 * i + 6])
            sel = cam_idx == i
            pc[sel] = transform_points_np(T, pb[sel])
        return pc

    def residuals(x: np.ndarray, keep: np.ndarray) -> np.ndarray:
        pc = camera_points(x)
        return ((pc[:, :2] / pc[:, 2:3] - ideal) * focal)[keep].reshape(-1)

    def sparsity(keep: np.ndarray) -> lil_matrix:
        idx = np.nonzero(keep)[0]
        A = lil_matrix((2 * len(idx), len(x0)), dtype=int)
        for r, k in enumerate(idx):
            A[2 * r : 2 * r + 2, 6 * cam_idx[k] : 6 * cam_idx[k] + 6] = 1
            A[2 * r : 2 * r + 2, 6 * nc :] = 1
        return A

    x, keep = _robust_solve(residuals, sparsity, x0, len(X), rounds=3)
    pc = camera_points(x)
    res = np.empty_like(uv)
    for i, s in enumerate(serials):
        sel = cam_idx == i
        res[sel] = project(cams[s], pc[sel]) - uv[sel]
    res = np.where(keep[:, None], res, np.nan)
    T_world_cam = {s: invert(rt_to_T(x[6 * i : 6 * i + 3], x[6 * i + 3 : 6 * i + 6]))
                   for i, s in enumerate(serials)}  # fmt: skip
    T_fb = rt_to_T(x[6 * nc : 6 * nc + 3], x[6 * nc + 3 :])
    residuals_out = _summarise(res, rows, serials)
    residuals_out["world_frame"] = None
    residuals_out["T_flange_board"] = T_fb.tolist()
    boards = {f: flange[f] @ T_fb for f in frames}
    used = [(s, d) for (_, s), d in views.items()]
    return RigResult(cams, T_world_cam, boards, residuals_out, frames,
                     time.perf_counter() - t0, _corners_by_camera(cams, used))  # fmt: skip


def _summarise(
    res: np.ndarray, rows: list[tuple[int, str, int]], serials: list[str]
) -> dict[str, Any]:
    err = np.linalg.norm(res, axis=1)
    used = np.isfinite(err)
    per_cam = {}
    for s in serials:
        sel = np.array([r[1] == s for r in rows]) & used
        per_cam[s] = {
            "rms_px": float(np.sqrt((err[sel] ** 2).mean())) if sel.any() else None,
            "observations": int(sel.sum()),
        }
    per_view: dict[str, float] = {}
    for f, s in sorted({(r[0], r[1]) for r in rows}):
        sel = np.array([(r[0], r[1]) == (f, s) for r in rows]) & used
        if sel.any():
            per_view[f"{f}:{s}"] = float(np.sqrt((err[sel] ** 2).mean()))
    return {
        "rms_px": float(np.sqrt((err[used] ** 2).mean())),
        "observations": int(used.sum()),
        "outliers": int((~used).sum()),
        "per_camera": per_cam,
        "per_view_rms_px": per_view,
    }


def rig_json(cfg: RigConfig, result: RigResult, spec: BoardSpec) -> dict[str, Any]:
    return {
        "world": cfg.world,
        "cameras": {
            s: {**cam.to_json(), "T_world_cam": result.T_world_cam[s].tolist()}
            for s, cam in result.cameras.items()
        },
        "residuals": result.residuals,
        "board": spec.to_json(),
        "intrinsics": cfg.intrinsics,
        "fit_frames": result.fit_frames,
        "holdout_every": cfg.holdout_every,
        "capture": str(cfg.capture),
        "solve_seconds": round(result.seconds, 2),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def board_mismatch(capture: Path, spec: BoardSpec, flag: str = "--board") -> str | None:
    """A warning when ``capture`` carries its own ``board.yaml`` that differs from ``spec``.

    The fit cannot tell a wrong board from a right one by its reprojection error (a wrong
    ``square_length`` scales the rig and still reprojects well), so the capture's own
    record of its board is compared with the one given.
    """
    path = Path(capture) / BOARD_NAME
    if not path.is_file():
        return None
    try:
        own = load_spec(path)
    except MoreError as exc:
        return f"the capture's {BOARD_NAME} cannot be compared with {flag}: {exc}"
    if own == spec:
        return None
    mine, theirs = own.to_json(), spec.to_json()
    diff = [f"{k} {theirs[k]!r} (capture: {mine[k]!r})" for k in mine if mine[k] != theirs[k]]
    return (
        f"{flag} differs from the capture's own {path}: {', '.join(diff)}; "
        "check which board was really in view"
    )


def run_rig(cfg: RigConfig) -> dict[str, Any]:
    """Calibrate, write ``rig.json`` and, unless ``--no-report``, the report folder beside it.

    Inputs and the report folder are checked before anything is written.
    """
    spec = load_spec(cfg.board)
    warning = board_mismatch(cfg.capture, spec)
    folder = report_folder(cfg.out)
    if cfg.report:
        check_folder(folder, "rig-report")
    if cfg.out.is_dir():
        raise MoreError(f"--out {cfg.out} is a folder; name the rig file to write (rig.json)")
    result = calibrate_rig(cfg)
    out = rig_json(cfg, result, spec)
    out["held_out_frames"] = [
        f.index for f in read_frames(cfg.capture) if is_held_out(f.index, cfg.holdout_every)
    ]
    if warning:
        out["warnings"] = [warning]
    write_json_atomic(cfg.out, out)
    if cfg.report:
        from more.calib.report import write_report

        write_report(claim_folder(folder, "rig-report"), out, spec, result.corners,
                     result.T_world_board)  # fmt: skip
    return out


def report_folder(rig_path: Path) -> Path:
    return rig_path.with_name(rig_path.stem + "_report")


# ----------------------------------------------------------------------------- checking


def read_rig(path: Path | str) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise MoreError(f"{path}: no such rig file")
    rig = read_json(path, "a rig file")
    try:
        for s, c in rig["cameras"].items():
            CameraInfo.from_json(c, f"{path}: camera {s}")
            np.asarray(c["T_world_cam"], float).reshape(4, 4)
    except (ValueError, KeyError, TypeError) as exc:
        raise MoreError(f"{path}: not a rig file ({exc!r})") from None
    return dict(rig)


def rig_cameras(
    rig: dict[str, Any], where: str
) -> tuple[dict[str, CameraInfo], dict[str, np.ndarray]]:
    cams = {s: CameraInfo.from_json(c, f"{where}: camera {s}") for s, c in rig["cameras"].items()}
    poses = {s: np.asarray(c["T_world_cam"], float) for s, c in rig["cameras"].items()}
    return cams, poses


def check_rig_matches(cap: Capture, rig: dict[str, Any], where: str) -> None:
    """Refuse a rig file made for other cameras (serials, or sizes, differ)."""
    mine, theirs = set(cap.cameras), set(rig["cameras"])
    if mine != theirs:
        diff = sorted(mine ^ theirs)
        raise MoreError(
            f"{where} is for cameras {', '.join(sorted(theirs))}, but the capture has "
            f"{', '.join(sorted(mine))} (differ: {', '.join(diff)}): a rig file from another "
            "capture"
        )
    for s, cam in cap.cameras.items():
        c = rig["cameras"][s]
        if (c["width"], c["height"]) != (cam.width, cam.height):
            raise MoreError(
                f"{where}: camera {s} was calibrated at {c['width']}x{c['height']}, the capture "
                f"is {cam.width}x{cam.height}"
            )


def board_pose_from_views(
    cams: dict[str, CameraInfo],
    T_world_cam: dict[str, np.ndarray],
    spec: BoardSpec,
    views: dict[str, Detection],
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``T_world_board`` of one frame, cameras fixed; returns it and per-camera residuals."""
    best = max(views, key=lambda s: len(views[s].ids))
    T0 = T_world_cam[best] @ pnp(cams[best], spec, views[best])
    corners = spec.corner_points()

    def res(x: np.ndarray) -> np.ndarray:
        T = rt_to_T(x[:3], x[3:])
        out = []
        for s, d in views.items():
            pw = transform_points_np(T, corners[d.ids])
            Tc = invert(T_world_cam[s])
            out.append((project(cams[s], transform_points_np(Tc, pw)) - d.corners).reshape(-1))
        return np.concatenate(out)

    sol = least_squares(res, T_to_rt(T0), loss="soft_l1", f_scale=1.0, method="trf")
    T = rt_to_T(sol.x[:3], sol.x[3:])
    per: dict[str, np.ndarray] = {}
    r = res(sol.x)
    k = 0
    for s, d in views.items():
        n = 2 * len(d.ids)
        per[s] = r[k : k + n].reshape(-1, 2)
        k += n
    return T, per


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


@dataclass
class CheckConfig:
    """``more calib check``: held-out reprojection errors, and errors against ground truth."""

    capture: CaptureArg
    rig: Path
    board: Path | None = None
    """Board spec; defaults to the one stored in the rig file."""
    max_view_angle: float = 70.0
    """Drop views seen more obliquely than this (degrees), as ``more calib rig`` does."""
    json: Path | None = None


def check_rig(cfg: CheckConfig) -> dict[str, Any]:
    from more.calib.board import spec_from_dict

    cap = open_capture(cfg.capture)
    rig = read_rig(cfg.rig)
    check_rig_matches(cap, rig, str(cfg.rig))
    spec = load_spec(cfg.board) if cfg.board else spec_from_dict(rig["board"], str(cfg.rig))
    warnings = [w for w in [board_mismatch(cfg.capture, spec)] if w]
    if cfg.board and spec.to_json() != rig.get("board"):
        warnings.append(f"--board {cfg.board} is not the board the rig was calibrated with")
    cams, T_world_cam = rig_cameras(rig, str(cfg.rig))
    fit = set(rig.get("fit_frames", []))
    held = [f.index for f in cap.frames if f.index not in fit]
    obs = detect_all(cap, spec)
    if not obs.detections:
        raise MoreError(f"{cfg.capture}: the board is never detected")
    obs = drop_grazing_views(cams, spec, obs, cfg.max_view_angle)
    per_cam: dict[str, list[np.ndarray]] = {s: [] for s in cams}
    frames_used = 0
    for f in held:
        views = {s: d for (ff, s), d in obs.detections.items() if ff == f}
        if not views:
            continue
        frames_used += 1
        _, res = board_pose_from_views(cams, T_world_cam, spec, views)
        for s, r in res.items():
            per_cam[s].append(r)
    out: dict[str, Any] = {"held_out_frames": frames_used}
    if frames_used:
        # The fit's outlier rule, applied once to the held-out corners; the count is reported.
        err = {s: np.linalg.norm(np.concatenate(v), axis=1) for s, v in per_cam.items() if v}
        every = np.concatenate(list(err.values()))
        limit = outlier_limit(float(np.sqrt((every**2).mean())))
        out["held_out_rms_px"] = float(np.sqrt((every[every < limit] ** 2).mean()))
        out["held_out_outliers"] = int((every >= limit).sum())
        out["held_out_corners"] = int(every.size)
        out["held_out_per_camera_rms_px"] = {
            s: float(np.sqrt((e[e < limit] ** 2).mean())) if s in err else None
            for s in per_cam
            for e in [err.get(s, np.zeros(0))]
        }
    truth = cap.ground_truth()
    if truth is not None and "cameras" in truth:
        T_true = {s: np.asarray(truth["cameras"][s]["T_world_cam"], float) for s in cams}
        ref = sorted(cams)[0]
        errs = pose_errors(T_world_cam, T_true, ref)
        gt: dict[str, Any] = {
            "reference_camera": ref,
            "per_camera": errs,
            "mean_position_error_m": float(np.mean([e["position_m"] for e in errs.values()])),
            "mean_rotation_error_deg": float(np.mean([e["rotation_deg"] for e in errs.values()])),
        }
        if rig.get("world") == "robot" and truth.get("world") == "sim":
            # The simulated robot's base is the simulator's origin: absolute T_base_cam errors.
            absolute = {
                s: {
                    "position_m": float(np.linalg.norm(T_world_cam[s][:3, 3] - T_true[s][:3, 3])),
                    "rotation_deg": rotation_angle_deg(
                        T_world_cam[s][:3, :3].T @ T_true[s][:3, :3]
                    ),
                }
                for s in cams
            }
            gt["T_base_cam"] = absolute
            if "T_flange_board" in truth and "T_flange_board" in rig["residuals"]:
                e = np.asarray(rig["residuals"]["T_flange_board"])
                t = np.asarray(truth["T_flange_board"])
                gt["T_flange_board"] = {
                    "position_m": float(np.linalg.norm(e[:3, 3] - t[:3, 3])),
                    "rotation_deg": rotation_angle_deg(e[:3, :3].T @ t[:3, :3]),
                }
        out["ground_truth"] = gt
    if warnings:
        out["warnings"] = warnings
    if cfg.json is not None:
        write_json_atomic(cfg.json, out)
    return out

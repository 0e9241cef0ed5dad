"""Joint multi-camera extrinsic calibration from ChArUco views: ``more calib rig``.

Pipeline:

1. detect the board's chessboard corners in every (frame, camera) image;
2. intrinsics: the factory values of ``cameras.json`` (distortion kept), or
   ``--intrinsics calibrate`` (``cv2.calibrateCamera`` per camera, Brown-Conrady), or
   ``--intrinsics refine`` (calibrate's, refined in the bundle adjustment of step 5);
3. per-view PnP (``calib/init.py``: pycolmap's LO-RANSAC + refinement, OpenCV's IPPE +
   LM where it fails);
4. chain: starting at one camera, board poses and cameras that share a view are
   placed breadth-first through the PnP poses; a camera that shares no view with
   the others is named in an error;
5. one joint bundle adjustment of all camera poses and board poses, the board
   corners fixed in the board frame (they are known), with a robust loss, then
   outlier rejection (residuals over ``max(3 RMS, 1.5 px)``, the RMS that the median
   residual implies) and a second solve:
   on pycolmap (``calib/colmap_ba.py``, Ceres) or scipy (``calib/solve.py``), for the
   board world and the robot world alike.

World frame: ``--world board``: the board's frame in the first fitted frame
that sees it. Frames ``k`` with ``k % holdout_every == holdout_every - 1`` are
left out of the fit, so that ``more calib check`` can report held-out errors.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from more.calib.board import BoardSpec, load_spec
from more.calib.check import (
    CaptureArg,
    CheckConfig,
    check_rig,
    check_rig_matches,
    check_view_angle,
    read_rig,
    rig_cameras,
)
from more.calib.colmap_ba import solve_board_world_colmap, solve_robot_world_colmap
from more.calib.colmap_model import has_skew
from more.calib.init import board_world_guess, robot_world_guess
from more.calib.poses import invert, pose_errors
from more.calib.solve import (
    board_world_problem,
    robot_world_problem,
    solve_board_world,
    solve_robot_world,
    summarise,
)
from more.calib.uncertainty import pose_sigmas
from more.calib.views import (
    MIN_VIEWS,
    Observations,
    board_mismatch,
    calibrate_intrinsics,
    corners_by_camera,
    detect_all,
    drop_grazing_views,
    is_held_out,
    require_views,
)
from more.core.capture import CameraInfo, Capture, open_capture, read_frames
from more.core.errors import MoreError
from more.core.folders import check_folder, claim_folder
from more.core.io import write_json_atomic

__all__ = [
    "CheckConfig",
    "RigConfig",
    "RigResult",
    "board_mismatch",
    "calibrate_rig",
    "check_rig",
    "check_rig_matches",
    "pose_errors",
    "read_rig",
    "rig_cameras",
    "rig_json",
    "run_rig",
]


@dataclass
class RigConfig:
    """``more calib rig``: calibrate every camera's pose from ChArUco views."""

    capture: CaptureArg
    board: Path
    """Board spec (YAML), as printed."""
    out: Path
    """rig.json to write; the report goes to a folder beside it (``<out stem>_report/``)."""
    intrinsics: str = "factory"
    """factory (cameras.json, distortion kept), calibrate (cv2.calibrateCamera on the board
    views, then held) or refine (calibrate's, then refined with the poses in the bundle
    adjustment; pycolmap only)."""
    world: str = "board"
    """board (the board frame in the first fitted frame that sees it) or robot (the robot's
    base; the board is on the flange and frames.jsonl holds T_base_flange per frame)."""
    holdout_every: int = 5
    """Leave every N-th frame out of the fit for held-out validation (0: use all)."""
    min_corners: int = 6
    max_view_angle: float = 70.0
    """Drop views whose board is seen more obliquely than this (degrees)."""
    solver: str = "pycolmap"
    """pycolmap (Ceres) or scipy (least squares), for either world."""
    loss: str | None = None
    """Robust loss: cauchy, huber or soft_l1 (default: cauchy on pycolmap, soft_l1 on
    scipy)."""
    loss_scale: float = 1.0
    """The loss's scale, in pixels: residuals beyond it are down-weighted."""
    report: bool = True
    overwrite: bool = False
    """Replace an existing --out rig file (without it, an existing one is refused)."""

    def __post_init__(self) -> None:
        self.capture, self.board, self.out = Path(self.capture), Path(self.board), Path(self.out)
        if self.intrinsics not in ("factory", "calibrate", "refine"):
            raise MoreError("--intrinsics must be factory, calibrate or refine")
        if self.world not in ("board", "robot"):
            raise MoreError("--world must be board or robot")
        if self.holdout_every < 0 or self.holdout_every == 1:
            raise MoreError("--holdout-every must be 0 or >= 2")
        if self.min_corners < 4:
            raise MoreError("--min-corners must be >= 4 (a board pose needs four corners)")
        check_view_angle(self.max_view_angle)
        if self.solver not in ("pycolmap", "scipy"):
            raise MoreError("--solver must be pycolmap or scipy")
        if self.intrinsics == "refine" and self.solver != "pycolmap":
            raise MoreError("--intrinsics refine is a pycolmap bundle adjustment: drop "
                            "--solver scipy, or use --intrinsics calibrate")  # fmt: skip
        if self.loss is None:
            self.loss = "cauchy" if self.solver == "pycolmap" else "soft_l1"
        if self.loss not in ("cauchy", "huber", "soft_l1"):
            raise MoreError("--loss must be cauchy, huber or soft_l1")
        if not self.loss_scale > 0:
            raise MoreError("--loss-scale must be > 0 (pixels)")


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
    sigmas: dict[str, dict[str, float]] = field(default_factory=dict)
    """Per camera, the 1σ of its pose (``calib.uncertainty.pose_sigmas``)."""


def calibrate_rig(cfg: RigConfig) -> RigResult:
    t0 = time.perf_counter()
    spec = load_spec(cfg.board)  # the small file first: a bad one is named before the capture
    cap = open_capture(cfg.capture)
    obs = detect_all(cap, spec, cfg.min_corners)
    if not obs.detections:
        raise MoreError(
            f"{cfg.capture}: the board ({spec.describe()}) is never detected in "
            f"{sum(len(f.cameras) for f in cap.frames)} images; check its dictionary, squares "
            "and legacy_pattern against the board in view"
        )
    frames = sorted({f.index for f in cap.frames if not is_held_out(f.index, cfg.holdout_every)})
    cams = dict(cap.cameras)
    if cfg.intrinsics in ("calibrate", "refine"):
        cams = {s: calibrate_intrinsics(cap, spec, obs, s, frames) for s in cams}
    skewed = [s for s, c in cams.items() if has_skew(c)]
    if skewed and cfg.solver == "pycolmap":
        raise MoreError(
            f"camera {skewed[0]}: its K has a skew term ({cams[skewed[0]].K[0, 1]:g} px), which "
            "COLMAP's camera models have none of; use --solver scipy"
        )
    obs = drop_grazing_views(cams, spec, obs, cfg.max_view_angle)
    require_views(cap.serials, obs, frames, cfg.max_view_angle)
    if cfg.world == "robot":
        return _calibrate_robot(cfg, cap, cams, spec, obs, frames, t0)
    T_cam, T_board, world_frame = board_world_guess(cams, spec, obs, frames)
    views = [(k, d) for k, d in sorted(obs.detections.items()) if k[0] in T_board]
    if cfg.solver == "pycolmap":
        T_world_cam, T_world_board, res, rows = solve_board_world_colmap(
            cams, spec, views, T_cam, T_board, world_frame, cfg.loss or "cauchy", cfg.loss_scale,
            refine_intrinsics=cfg.intrinsics == "refine",
        )  # fmt: skip
    else:
        T_world_cam, T_world_board, res, rows = solve_board_world(
            cams, spec, obs, T_cam, T_board, world_frame, cfg.loss or "soft_l1", cfg.loss_scale
        )
    residuals = summarise(res, rows, list(cams))
    residuals["world_frame"] = world_frame
    problem, boards = board_world_problem(
        cams, spec, views, world_frame, T_world_board[world_frame]
    )
    kept = np.isfinite(res[:, 0])
    poses = [invert(T_world_cam[s]) for s in cams]
    sigmas = pose_sigmas(problem, poses, [T_world_board[f] for f in boards], kept, min(cams))
    residuals["sigma_reference_camera"] = min(cams)
    used = [(s, d) for (f, s), d in obs.detections.items() if f in T_world_board]
    return RigResult(cams, T_world_cam, T_world_board, residuals, frames,
                     time.perf_counter() - t0, corners_by_camera(cams, used), sigmas)  # fmt: skip


def _calibrate_robot(
    cfg: RigConfig,
    cap: Capture,
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    obs: Observations,
    frames: list[int],
    t0: float,
) -> RigResult:
    """Robot-world/hand-eye: every camera's ``T_base_cam`` and the board's ``T_flange_board``,
    initialised per camera by hand-eye calibration, then refined jointly over every camera
    and view by the same solver core as the board-world solve."""
    flange = {f.index: f.T_base_flange for f in cap.frames if f.T_base_flange is not None}
    frames = [f for f in frames if f in flange]
    if len(frames) < MIN_VIEWS:
        raise MoreError(
            f"{cfg.capture}: --world robot needs T_base_flange in frames.jsonl; "
            f"{len(frames)} fitted frame(s) have it"
        )
    views = {k: d for k, d in obs.detections.items() if k[0] in frames}
    T_cam_base, T_fb0 = robot_world_guess(cams, spec, views, flange)
    if cfg.solver == "pycolmap":
        T_world_cam, T_fb, res, rows = solve_robot_world_colmap(
            cams, spec, views, flange, T_cam_base, T_fb0, cfg.loss or "cauchy", cfg.loss_scale,
            refine_intrinsics=cfg.intrinsics == "refine",
        )  # fmt: skip
    else:
        T_world_cam, T_fb, res, rows = solve_robot_world(
            cams, spec, views, flange, T_cam_base, T_fb0, cfg.loss or "cauchy", cfg.loss_scale
        )
    residuals_out = summarise(res, rows, list(cams))
    residuals_out["world_frame"] = None
    kept = np.isfinite(res[:, 0])
    poses = [invert(T_world_cam[s]) for s in cams]
    problem = robot_world_problem(cams, spec, views, flange)
    sigmas = pose_sigmas(problem, poses, [T_fb], kept, min(cams))
    residuals_out["sigma_reference_camera"] = min(cams)
    residuals_out["T_flange_board"] = T_fb.tolist()
    boards = {f: flange[f] @ T_fb for f in frames}
    used = [(s, d) for (_, s), d in views.items()]
    return RigResult(cams, T_world_cam, boards, residuals_out, frames,
                     time.perf_counter() - t0, corners_by_camera(cams, used), sigmas)  # fmt: skip


def rig_json(cfg: RigConfig, result: RigResult, spec: BoardSpec) -> dict[str, Any]:
    return {
        "world": cfg.world,
        "cameras": {
            s: {
                **cam.to_json(),
                "T_world_cam": result.T_world_cam[s].tolist(),
                **({"sigma": result.sigmas[s]} if s in result.sigmas else {}),
            }
            for s, cam in result.cameras.items()
        },
        "residuals": result.residuals,
        "board": spec.to_json(),
        "intrinsics": cfg.intrinsics,
        "solver": cfg.solver,
        "loss": cfg.loss,
        "loss_scale_px": cfg.loss_scale,
        "fit_frames": result.fit_frames,
        "holdout_every": cfg.holdout_every,
        "capture": str(cfg.capture),
        "solve_seconds": round(result.seconds, 2),
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
    }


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
    if cfg.out.exists() and not cfg.overwrite:
        raise MoreError(f"--out {cfg.out} exists (a calibration already written): choose another "
                        "--out, or pass --overwrite to replace it")  # fmt: skip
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

"""Reading a rig file, and the held-out check: ``more calib check``.

``more calib rig`` leaves every N-th frame out of its fit; here each held-out frame's
board pose is solved with the rig's cameras fixed, and the corners' reprojection errors
are the held-out errors. On a rendered capture the poses are also compared with its
ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro
from scipy.optimize import least_squares

from more.calib.board import BoardSpec, Detection, load_spec, spec_from_dict
from more.calib.poses import T_to_rt, invert, pnp, pose_errors, rotation_angle_deg, rt_to_T
from more.calib.solve import outlier_limit
from more.calib.views import board_mismatch, detect_all, drop_grazing_views
from more.core.camera import project
from more.core.capture import CameraInfo, Capture, open_capture
from more.core.errors import MoreError
from more.core.geometry import transform_points_np
from more.core.io import read_json, write_json_atomic

CaptureArg = Annotated[
    Path, tyro.conf.Positional, tyro.conf.arg(metavar="CAPTURE", help="capture folder")
]


def read_rig(path: Path | str) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise MoreError(f"{path}: no such rig file")
    rig = read_json(path, "a rig file")
    try:
        for s, c in rig["cameras"].items():
            CameraInfo.from_json(c, f"{path}: camera {s}")
            check_pose(np.asarray(c["T_world_cam"], float).reshape(4, 4), f"{path}: camera {s}")
    except (ValueError, KeyError, TypeError) as exc:
        raise MoreError(f"{path}: not a rig file ({exc!r})") from None
    return dict(rig)


def check_pose(T: np.ndarray, where: str) -> None:
    """Refuse a ``T_world_cam`` that is not a rigid motion (a hand-edited or corrupted rig)."""
    R = T[:3, :3]
    if not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]):
        raise MoreError(f"{where}: T_world_cam is not a finite 4x4 rigid transform")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise MoreError(f"{where}: the rotation of T_world_cam is not orthonormal")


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

    def __post_init__(self) -> None:
        check_view_angle(self.max_view_angle)


def check_view_angle(degrees: float) -> None:
    """``--max-view-angle``: a board seen at 0 degrees faces the camera, at 90 edge-on."""
    if not 0.0 < degrees <= 90.0:
        raise MoreError(f"--max-view-angle {degrees}: choose degrees in (0, 90]")


def check_rig(cfg: CheckConfig) -> dict[str, Any]:
    # The rig and the board files first: a bad one is named before the capture is read.
    rig = read_rig(cfg.rig)
    if cfg.board is None and "board" not in rig:
        raise MoreError(f"{cfg.rig} names no board; pass the one it was calibrated with (--board)")
    if "fit_frames" not in rig:
        raise MoreError(
            f"{cfg.rig} has no fit_frames, so its held-out frames cannot be told from the "
            "fitted ones; calibrate again with more calib rig"
        )
    spec = load_spec(cfg.board) if cfg.board else spec_from_dict(rig["board"], str(cfg.rig))
    cap = open_capture(cfg.capture)
    check_rig_matches(cap, rig, str(cfg.rig))
    warnings = [w for w in [board_mismatch(cfg.capture, spec)] if w]
    if cfg.board and spec.to_json() != rig.get("board"):
        warnings.append(f"--board {cfg.board} is not the board the rig was calibrated with")
    cams, T_world_cam = rig_cameras(rig, str(cfg.rig))
    fit = set(rig["fit_frames"])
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
        limit = outlier_limit(every)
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

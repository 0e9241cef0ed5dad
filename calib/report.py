"""The calibration report: a markdown summary and PNG plots beside ``rig.json``.

- ``reprojection_per_camera.png``: RMS reprojection error per camera;
- ``residuals_per_view.png``: RMS per (frame, camera) view over the frames, with the
  frames held out of the fit marked (``more calib check`` scores them); a camera's
  line is broken where it did not see the board, never drawn across those frames;
- ``coverage.png``: where each camera saw board corners in its image (pixels);
- ``pose_uncertainty.png``: each camera's 1σ position and rotation relative to the
  reference camera (``calib/uncertainty.py``), when ``rig.json`` has them;
- ``rig_3d.png``: camera frusta and board poses in the rig's world, drawn with that
  world's up direction up (the robot base's +z; for ``--world board``, the side of
  the board the cameras look from, its -z, since the board frame's z points into the
  board, see docs/conventions.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from more.calib.board import BoardSpec
from more.core.figures import pyplot, save_figure
from more.core.geometry import transform_points_np
from more.core.io import atomic_path

FRUSTUM = np.array([[-1, -0.6, 1.5], [1, -0.6, 1.5], [1, 0.6, 1.5], [-1, 0.6, 1.5]]) * 0.08
"""A camera's drawn frustum: four corners in its own frame, metres (z forward)."""

BOARD_WORLD_UP = np.diag([1.0, -1.0, -1.0, 1.0])
"""Half a turn about x: shows a board-frame world with the cameras' side (-z) up."""


def write_report(
    folder: Path,
    rig: dict[str, Any],
    spec: BoardSpec,
    corners: dict[str, np.ndarray],
    board_poses: dict[int, np.ndarray],
) -> Path:
    """``corners``: per camera, all detected corner pixels (P, 2) used in the fit."""
    folder.mkdir(parents=True, exist_ok=True)
    save_figure(plot_per_camera(rig), folder / "reprojection_per_camera.png")
    save_figure(plot_per_view(rig), folder / "residuals_per_view.png")
    save_figure(plot_coverage(rig, corners), folder / "coverage.png")
    save_figure(plot_rig_3d(rig, spec, board_poses), folder / "rig_3d.png")
    if has_sigmas(rig):
        save_figure(plot_uncertainty(rig), folder / "pose_uncertainty.png")
    else:  # a report of an earlier solve (--overwrite) may have left its plot here
        (folder / "pose_uncertainty.png").unlink(missing_ok=True)
    path = folder / "report.md"
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(_markdown(rig, spec)))
    return path


def plot_per_camera(rig: dict[str, Any]) -> Any:
    res, serials = rig["residuals"], list(rig["cameras"])
    fig, ax = pyplot().subplots(figsize=(5, 3.2))
    vals = [res["per_camera"][s]["rms_px"] or 0.0 for s in serials]
    ax.bar(serials, vals, color="tab:blue")
    ax.set_xlabel("camera")
    ax.set_ylabel("RMS reprojection error (px)")
    ax.set_title(f"all corners: {res['rms_px']:.3f} px")
    fig.tight_layout()
    return fig


def has_sigmas(rig: dict[str, Any]) -> bool:
    return all("sigma" in c for c in rig["cameras"].values())


def plot_uncertainty(rig: dict[str, Any]) -> Any:
    """1σ of each camera's pose relative to the reference camera: position and rotation."""
    serials = list(rig["cameras"])
    sig = [rig["cameras"][s]["sigma"] for s in serials]
    ref = rig["residuals"].get("sigma_reference_camera", serials[0])
    fig, (a, b) = pyplot().subplots(1, 2, figsize=(8, 3.2))
    a.bar(serials, [x["relative_position_mm"] for x in sig], color="tab:orange")
    a.set_ylabel("1σ position (mm)")
    b.bar(serials, [x["relative_rotation_deg"] for x in sig], color="tab:green")
    b.set_ylabel("1σ rotation (deg)")
    for ax in (a, b):
        ax.set_xlabel("camera")
    fig.suptitle(f"pose uncertainty relative to camera {ref} (bundle-adjustment covariance)")
    fig.tight_layout()
    return fig


def held_out_frames(rig: dict[str, Any]) -> list[int]:
    """The capture's frames that the fit left out (``more calib rig --holdout-every``).

    Rig files written before they were listed: the held-out pattern up to the last
    fitted frame.
    """
    if "held_out_frames" in rig:
        return [int(f) for f in rig["held_out_frames"]]
    every = int(rig.get("holdout_every") or 0)
    last = max((int(f) for f in rig["fit_frames"]), default=-1)
    return [f for f in range(last + 1) if every > 0 and f % every == every - 1]


def plot_per_view(rig: dict[str, Any]) -> Any:
    per_view: dict[str, float] = rig["residuals"]["per_view_rms_px"]
    held = held_out_frames(rig)
    seen = [int(f) for f in rig["fit_frames"]] + [int(k.split(":")[0]) for k in per_view]
    last = max([*seen, *held], default=0)
    frames = np.arange(last + 1)
    fig, ax = pyplot().subplots(figsize=(8, 3.2))
    for k, f in enumerate(held):
        ax.axvspan(f - 0.5, f + 0.5, color="0.85", lw=0, label="held out" if k == 0 else None)
    for s in rig["cameras"]:
        # NaN where the camera has no view: matplotlib breaks the line there.
        y = np.full(len(frames), np.nan)
        for key, v in per_view.items():
            frame, cam = key.split(":", 1)
            if cam == s:
                y[int(frame)] = v
        ax.plot(frames, y, "o-", ms=3, label=s)
    ax.set_xlabel("frame")
    ax.set_ylabel("view RMS (px)")
    ax.set_xlim(-0.5, last + 0.5)
    ax.legend(fontsize=8, ncol=2)
    ax.grid(alpha=0.3)
    ax.set_title("reprojection error per view (gaps: the camera did not see the board)",
                 fontsize=9)  # fmt: skip
    fig.tight_layout()
    return fig


def plot_coverage(rig: dict[str, Any], corners: dict[str, np.ndarray]) -> Any:
    serials = list(rig["cameras"])
    fig, axes = pyplot().subplots(1, len(serials), figsize=(3.6 * len(serials), 2.9), squeeze=False)
    for ax, s in zip(axes[0], serials, strict=True):
        cam = rig["cameras"][s]
        pts = corners.get(s, np.zeros((0, 2)))
        ax.scatter(pts[:, 0], pts[:, 1], s=1)
        ax.set_xlim(0, cam["width"])
        ax.set_ylim(cam["height"], 0)  # image rows grow downwards
        ax.set_aspect("equal")
        ax.set_xlabel("u (px)", fontsize=8)
        ax.set_ylabel("v (px)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.set_title(f"{s}: {len(pts)} corners", fontsize=9)
    fig.tight_layout()
    return fig


def plot_rig_3d(rig: dict[str, Any], spec: BoardSpec, board_poses: dict[int, np.ndarray]) -> Any:
    robot = rig["world"] == "robot"
    view = np.eye(4) if robot else BOARD_WORLD_UP
    fig = pyplot().figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d")
    w, h = spec.size_m
    outline = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0], [0, 0, 0]])
    drawn = [np.zeros((1, 3))]
    for T in board_poses.values():
        p = transform_points_np(view @ T, outline)
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color="grey", lw=0.6)
        drawn.append(p)
    for s in rig["cameras"]:
        T = view @ np.asarray(rig["cameras"][s]["T_world_cam"])
        o, tips = T[:3, 3], transform_points_np(T, FRUSTUM)
        for tip in tips:
            ax.plot(*np.stack([o, tip]).T, color="tab:red", lw=0.8)
        loop = np.vstack([tips, tips[:1]])
        ax.plot(loop[:, 0], loop[:, 1], loop[:, 2], color="tab:red", lw=0.8)
        ax.text(*o, s, fontsize=8)
        drawn.append(np.vstack([o, tips]))
    pts = np.concatenate(drawn)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centre, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 0.05)
    for set_lim, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
        set_lim(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))  # metres look like metres on every axis
    if robot:
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_zlabel("z (m), up")
        ax.set_title("cameras and board poses (world: robot base, z up)")
    else:
        ax.set_xlabel("x (m)")
        ax.set_ylabel("-y (m)")
        ax.set_zlabel("-z (m), towards the cameras")
        frame = rig["residuals"].get("world_frame")
        ax.set_title(f"cameras and board poses (world: the board in frame {frame}, -z up)")
    return fig


def _markdown(rig: dict[str, Any], spec: BoardSpec) -> list[str]:
    res = rig["residuals"]
    lines = [
        "# Rig calibration report",
        "",
        f"- capture: `{rig['capture']}`; board: {spec.describe()}",
        f"- world frame: {rig['world']}"
        + (f" (the board in frame {res['world_frame']})" if rig["world"] == "board" else " (base)")
        + f"; intrinsics: {rig['intrinsics']}",
        f"- reprojection RMS: **{res['rms_px']:.3f} px** over {res['observations']} corners, "
        f"{res['outliers']} rejected as outliers; solved in {rig['solve_seconds']:.1f} s",
        f"- fitted frames: {len(rig['fit_frames'])}; every {rig['holdout_every']}th frame held "
        "out (`more calib check` reports them)",
        *(f"- **warning**: {w}" for w in rig.get("warnings", [])),
        "",
        "| camera | RMS (px) | corners | position (m) | 1σ relative: position, rotation |",
        "|---|---|---|---|---|",
    ]
    for s in rig["cameras"]:
        t = np.asarray(rig["cameras"][s]["T_world_cam"])[:3, 3]
        c = res["per_camera"][s]
        sig = rig["cameras"][s].get("sigma")
        sigma = (
            f"{sig['relative_position_mm']:.3f} mm, {sig['relative_rotation_deg']:.4f}°"
            if sig
            else "-"
        )
        lines.append(
            f"| {s} | {c['rms_px']:.3f} | {c['observations']} | "
            f"({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) | {sigma} |"
        )
    lines += [
        "",
        "![per camera](reprojection_per_camera.png)",
        "![per view](residuals_per_view.png)",
        "![coverage](coverage.png)",
        "![rig](rig_3d.png)",
        *(["![uncertainty](pose_uncertainty.png)"] if has_sigmas(rig) else []),
        "",
    ]
    return lines

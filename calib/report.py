"""The calibration report: a markdown summary and four PNG plots beside ``rig.json``.

- ``reprojection_per_camera.png``: RMS reprojection error per camera;
- ``residuals_per_view.png``: RMS per (frame, camera) view;
- ``coverage.png``: where each camera saw board corners in its image;
- ``rig_3d.png``: camera frusta and board poses in the world frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from more.calib.board import BoardSpec
from more.core.geometry import transform_points_np
from more.core.io import atomic_path


def _save(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def write_report(
    folder: Path,
    rig: dict[str, Any],
    spec: BoardSpec,
    corners: dict[str, np.ndarray],
    board_poses: dict[int, np.ndarray],
) -> Path:
    """``corners``: per camera, all detected corner pixels (P, 2) used in the fit."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    res = rig["residuals"]
    serials = list(rig["cameras"])

    fig, ax = plt.subplots(figsize=(5, 3.2))
    vals = [res["per_camera"][s]["rms_px"] or 0.0 for s in serials]
    ax.bar(serials, vals, color="tab:blue")
    ax.set_ylabel("RMS reprojection error (px)")
    ax.set_title(f"all corners: {res['rms_px']:.3f} px")
    fig.tight_layout()
    _save(fig, folder / "reprojection_per_camera.png")

    fig, ax = plt.subplots(figsize=(8, 3.2))
    per_view = res["per_view_rms_px"]
    for s in serials:
        keys = [k for k in per_view if k.endswith(f":{s}")]
        ax.plot([int(k.split(":")[0]) for k in keys], [per_view[k] for k in keys], "o-", label=s)
    ax.set_xlabel("frame")
    ax.set_ylabel("view RMS (px)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, folder / "residuals_per_view.png")

    fig, axes = plt.subplots(1, len(serials), figsize=(3.6 * len(serials), 2.6), squeeze=False)
    for ax, s in zip(axes[0], serials, strict=True):
        cam = rig["cameras"][s]
        pts = corners.get(s, np.zeros((0, 2)))
        ax.scatter(pts[:, 0], pts[:, 1], s=1)
        ax.set_xlim(0, cam["width"])
        ax.set_ylim(cam["height"], 0)
        ax.set_aspect("equal")
        ax.set_title(f"{s}: {len(pts)} corners", fontsize=9)
    fig.tight_layout()
    _save(fig, folder / "coverage.png")

    fig = plt.figure(figsize=(6, 5))
    ax3 = fig.add_subplot(projection="3d")
    w, h = spec.size_m
    outline = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0], [0, 0, 0]])
    for T in board_poses.values():
        p = transform_points_np(T, outline)
        ax3.plot(p[:, 0], p[:, 1], p[:, 2], color="grey", lw=0.6)
    for s in serials:
        T = np.asarray(rig["cameras"][s]["T_world_cam"])
        o = T[:3, 3]
        size = 0.08
        tips = np.array([[-1, -0.6, 1.5], [1, -0.6, 1.5], [1, 0.6, 1.5], [-1, 0.6, 1.5]]) * size
        tips = tips @ T[:3, :3].T + o
        for tip in tips:
            ax3.plot(*np.stack([o, tip]).T, color="tab:red", lw=0.8)
        loop = np.vstack([tips, tips[:1]])
        ax3.plot(loop[:, 0], loop[:, 1], loop[:, 2], color="tab:red", lw=0.8)
        ax3.text(*o, s, fontsize=8)
    ax3.set_xlabel("x (m)")
    ax3.set_ylabel("y (m)")
    ax3.set_zlabel("z (m)")
    ax3.set_title(f"cameras and board poses (world: {rig['world']})")
    _save(fig, folder / "rig_3d.png")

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
        "",
        "| camera | RMS (px) | corners | position (m) |",
        "|---|---|---|---|",
    ]
    for s in serials:
        t = np.asarray(rig["cameras"][s]["T_world_cam"])[:3, 3]
        c = res["per_camera"][s]
        lines.append(
            f"| {s} | {c['rms_px']:.3f} | {c['observations']} | "
            f"({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f}) |"
        )
    lines += [
        "",
        "![per camera](reprojection_per_camera.png)",
        "![per view](residuals_per_view.png)",
        "![coverage](coverage.png)",
        "![rig](rig_3d.png)",
        "",
    ]
    path = folder / "report.md"
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines))
    return path

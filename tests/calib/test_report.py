"""The calibration report's plots, on a rig file whose views are known (fast, no rendering)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from more.calib.board import BoardSpec
from more.calib.report import (
    held_out_frames,
    plot_coverage,
    plot_per_view,
    plot_rig_3d,
    write_report,
)

SEEN = {"a": [0, 1, 2, 3, 5, 6, 7, 8], "b": [0, 1, 5, 6]}
"""Fitted frames each camera saw the board in; 4 and 9 are held out (every 5th)."""


def _rig(world: str, cam_z: float) -> dict[str, Any]:
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, cam_z]
    cam = {"width": 848, "height": 480, "T_world_cam": T.tolist()}
    per_view = {f"{f}:{s}": 0.1 + 0.01 * f for s, frames in SEEN.items() for f in frames}
    return {
        "world": world,
        "cameras": {"a": cam, "b": cam},
        "residuals": {"rms_px": 0.2, "observations": 100, "outliers": 0, "world_frame": 0,
                      "per_camera": {s: {"rms_px": 0.2, "observations": 50} for s in SEEN},
                      "per_view_rms_px": per_view},
        "fit_frames": [0, 1, 2, 3, 5, 6, 7, 8],
        "holdout_every": 5,
        "held_out_frames": [4, 9],
        "intrinsics": "factory",
        "capture": "cap",
        "solve_seconds": 1.0,
        "warnings": ["--board differs from the capture's own board.yaml"],
    }  # fmt: skip


def test_per_view_lines_break_where_a_camera_did_not_see_and_held_out_frames_are_marked() -> None:
    rig = _rig("board", -0.5)
    assert held_out_frames(rig) == [4, 9]
    old = {k: v for k, v in rig.items() if k != "held_out_frames"}  # an older rig file
    assert held_out_frames(old) == [4]
    fig = plot_per_view(rig)
    (ax,) = fig.axes
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    for s, frames in SEEN.items():
        y = np.asarray(lines[s].get_ydata(), float)
        assert np.isfinite(y[frames]).all()
        unseen = sorted(set(range(len(y))) - set(frames))
        assert np.isnan(y[unseen]).all()  # no segment drawn across them
    spans = [p.get_x() for p in ax.patches]  # one shaded span per held-out frame
    assert sorted(spans) == [3.5, 8.5]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "held out" in legend


def test_coverage_axes_are_image_pixels() -> None:
    rig = _rig("board", -0.5)
    fig = plot_coverage(rig, {"a": np.array([[10.0, 20.0]]), "b": np.zeros((0, 2))})
    for ax in fig.axes:
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("u (px)", "v (px)")
        assert ax.get_ylim() == (480.0, 0.0)  # rows grow downwards, as in the image


def _drawn_camera_height(fig: Any) -> float:
    """The vertical coordinate at which the camera's label is drawn."""
    (ax,) = fig.axes
    (label,) = [t for t in ax.texts if t.get_text() == "a"]
    return float(label._z)


def test_rig_3d_puts_the_cameras_up_in_either_world() -> None:
    spec = BoardSpec()
    board = {0: np.eye(4)}
    # Board world: the board frame's z points into the table, so the cameras above the
    # board sit at negative z; drawn with -z up, they appear above it.
    assert _drawn_camera_height(plot_rig_3d(_rig("board", -0.5), spec, board)) == 0.5
    # Robot world: the base's z is up already.
    fig = plot_rig_3d(_rig("robot", 0.8), spec, board)
    assert _drawn_camera_height(fig) == 0.8
    assert "z (m), up" in fig.axes[0].get_zlabel()


def test_the_report_folder_holds_the_plots_and_the_warning(tmp_path: Path) -> None:
    rig = _rig("board", -0.5)
    corners = {"a": np.array([[10.0, 20.0]]), "b": np.zeros((0, 2))}
    md = write_report(tmp_path / "r", rig, BoardSpec(), corners, {0: np.eye(4)})
    names = sorted(p.name for p in md.parent.iterdir())
    assert names == ["coverage.png", "report.md", "reprojection_per_camera.png",
                     "residuals_per_view.png", "rig_3d.png"]  # fmt: skip
    assert "**warning**: --board differs" in md.read_text()
    # A solve with pose sigmas adds their plot; a later one without them (the same
    # folder, as --overwrite reuses it) leaves no stale plot behind.
    sigma = {"relative_position_mm": 0.1, "relative_rotation_deg": 0.01}
    with_sigmas = {**rig, "cameras": {s: {**c, "sigma": sigma} for s, c in rig["cameras"].items()}}
    write_report(tmp_path / "r", with_sigmas, BoardSpec(), corners, {0: np.eye(4)})
    assert (tmp_path / "r" / "pose_uncertainty.png").is_file()
    write_report(tmp_path / "r", rig, BoardSpec(), corners, {0: np.eye(4)})
    assert sorted(p.name for p in md.parent.iterdir()) == names

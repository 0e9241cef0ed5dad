"""Joint rig calibration on rendered rigs with known poses, and its bad-input errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from more.calib.board import BoardSpec, board_image, save_spec
from more.calib.rig import CheckConfig, RigConfig, check_rig, pose_errors, run_rig
from more.core.capture import CaptureWriter
from more.core.errors import MoreError
from more.sim import render as R
from more.tools.cli import main

# Each test renders and solves a small rig (about a minute on 2 cores): CI runs them.
pytestmark = [pytest.mark.timeout(600), pytest.mark.slow]


def _render(
    root: Path,
    frames: int,
    cameras: int = 3,
    seen: dict[str, list[int]] | None = None,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """A small rendered board rig (848x480, D455 distortion); ``seen`` limits frames per camera."""
    rng = np.random.default_rng(seed)
    spec = BoardSpec()
    serials = [f"c{k}" for k in range(cameras)]
    cams = {s: R.d455_camera("848x480", "inverse_brown_conrady", rng) for s in serials}
    poses = dict(zip(serials, R.sample_camera_poses(cameras, rng), strict=True))
    boards = R.sample_board_poses(frames, spec, rng)
    opts = R.RenderOptions(supersample=2, depth_noise=False, holes=False, colour_noise=1.0)
    tex = board_image(spec, R.TEXTURE_PX_PER_M)
    w = CaptureWriter(root, cams)
    for i in range(frames):
        who = [s for s in serials if seen is None or i in seen.get(s, range(frames))]
        color, depth = {}, {}
        for s in who:
            color[s], depth[s], _ = R.render_board_view(
                cams[s], poses[s], spec, boards[i], opts, rng, tex
            )
        w.write_frame(i, color, depth)
    w.write_ground_truth(
        {"world": "sim", "cameras": {s: {"T_world_cam": T.tolist()} for s, T in poses.items()},
         "board_poses": [T.tolist() for T in boards]}
    )  # fmt: skip
    save_spec(spec, root / "board.yaml")
    return poses


def test_rig_recovers_rendered_poses(tmp_path: Path) -> None:
    truth = _render(tmp_path / "cap", frames=10)
    rig = run_rig(RigConfig(tmp_path / "cap", tmp_path / "cap/board.yaml", tmp_path / "rig.json"))
    report = tmp_path / "rig_report"
    for name in (
        "report.md",
        "reprojection_per_camera.png",
        "residuals_per_view.png",
        "coverage.png",
        "rig_3d.png",
        "pose_uncertainty.png",
    ):
        assert (report / name).is_file(), name
    assert rig["world"] == "board" and set(rig["cameras"]) == {"c0", "c1", "c2"}
    assert rig["residuals"]["rms_px"] < 0.5
    est = {s: np.asarray(c["T_world_cam"]) for s, c in rig["cameras"].items()}
    errs = pose_errors(est, truth, "c0")
    assert all(e["position_m"] < 1.5e-3 and e["rotation_deg"] < 0.1 for e in errs.values()), errs
    assert rig["solver"] == "pycolmap" and rig["residuals"]["sigma_reference_camera"] == "c0"
    sig = {s: c["sigma"] for s, c in rig["cameras"].items()}
    assert all(1e3 * e["position_m"] < 3 * sig[s]["relative_position_mm"] for s, e in errs.items())
    # The world is the board of the first fitted frame: its pose maps truth to estimate.
    gt = json.loads((tmp_path / "cap/ground_truth.json").read_text())
    T_sim_board = np.asarray(gt["board_poses"][rig["residuals"]["world_frame"]])
    for s in est:
        pos = (T_sim_board @ est[s])[:3, 3]
        assert np.linalg.norm(pos - truth[s][:3, 3]) < 5e-3
    check = check_rig(CheckConfig(tmp_path / "cap", tmp_path / "rig.json"))
    assert check["held_out_frames"] == 2  # frames 4 and 9
    assert check["held_out_rms_px"] < 0.6  # 848x480: corners are detected to ~0.24 px here
    assert check["ground_truth"]["mean_position_error_m"] < 1.5e-3


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("more: error:") and "\n" not in err, err
    return err


def test_bad_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # A camera that never shares a view with the others.
    _render(tmp_path / "apart", frames=9, seen={"c2": [5, 6, 7, 8], "c0": [0, 1, 2, 3, 4],
            "c1": [0, 1, 2, 3, 4]})  # fmt: skip
    argv = ["calib", "rig", str(tmp_path / "apart"), "--board", str(tmp_path / "apart/board.yaml"),
            "--out", str(tmp_path / "r.json"), "--holdout-every", "0"]  # fmt: skip
    assert main(argv) == 2
    assert "camera c2 shares no board view" in _one_line(capsys)
    # A camera with too few detections.
    _render(tmp_path / "few", frames=6, seen={"c1": [0, 1]})
    argv = ["calib", "rig", str(tmp_path / "few"), "--board", str(tmp_path / "few/board.yaml"),
            "--out", str(tmp_path / "r.json")]  # fmt: skip
    assert main(argv) == 2
    assert "camera c1 sees the board in 2 fitted frame(s)" in _one_line(capsys)
    # A camera that never sees the board: its images blank.
    shutil.copytree(tmp_path / "few", tmp_path / "blind")
    for png in (tmp_path / "blind/c1/color").glob("*.png"):
        cv2.imwrite(str(png), np.zeros((480, 848, 3), np.uint8))
    assert main(["calib", "rig", str(tmp_path / "blind"), *argv[3:]]) == 2
    assert "camera c1 sees the board in 0 fitted frame(s)" in _one_line(capsys)
    # A K with skew (which COLMAP's camera models lack): refused for the pycolmap solver.
    shutil.copytree(tmp_path / "few", tmp_path / "skew")
    cams = json.loads((tmp_path / "skew/cameras.json").read_text())
    cams["c0"]["K"][0][1] = 0.5
    (tmp_path / "skew/cameras.json").write_text(json.dumps(cams))
    assert main(["calib", "rig", str(tmp_path / "skew"), *argv[3:]]) == 2
    assert "camera c0: its K has a skew term" in _one_line(capsys)
    # ... and so with calibrated intrinsics, before OpenCV is asked to fit it (a traceback).
    for mode in ("calibrate", "refine"):
        assert main(["calib", "rig", str(tmp_path / "blind"), *argv[3:], "--intrinsics", mode]) == 2
        assert "camera c1 sees the board in 0 fitted frame(s)" in _one_line(capsys)
    # A board never detected (the capture shows another board).
    other = tmp_path / "other.yaml"
    save_spec(BoardSpec(squares_x=5, squares_y=4, dictionary="DICT_4X4_50"), other)
    argv = [
        "calib",
        "rig",
        str(tmp_path / "few"),
        "--board",
        str(other),
        "--out",
        str(tmp_path / "r.json"),
        "--overwrite",  # even allowed to replace it, a refused run leaves it as it was
    ]
    (tmp_path / "r.json").write_text("an earlier rig")
    assert main(argv) == 2
    assert "never detected" in _one_line(capsys)
    # The right board with the legacy pattern flag flipped (an even number of rows: the
    # old pattern shifts the markers): no corners either.
    legacy = tmp_path / "legacy.yaml"
    save_spec(BoardSpec(legacy_pattern=True), legacy)
    argv[4] = str(legacy)
    assert main(argv) == 2
    assert "never detected" in _one_line(capsys)
    assert (tmp_path / "r.json").read_text() == "an earlier rig"  # nothing overwritten
    # A rig file from another capture's cameras.
    _render(tmp_path / "good", frames=6)
    argv = ["calib", "rig", str(tmp_path / "good"), "--board", str(tmp_path / "good/board.yaml"),
            "--out", str(tmp_path / "good.json")]  # fmt: skip
    assert main(argv) == 0
    capsys.readouterr()
    # The same capture with a board of the wrong square size: it still calibrates (and
    # reprojects well, at the wrong scale), so the capture's own board.yaml is compared.
    save_spec(BoardSpec(square_length=0.04, marker_length=0.03), tmp_path / "scaled.yaml")
    argv = ["calib", "rig", str(tmp_path / "good"), "--board", str(tmp_path / "scaled.yaml"),
            "--out", str(tmp_path / "scaled.json"), "--no-report"]  # fmt: skip
    assert main(argv) == 0
    warned = [x for x in capsys.readouterr().out.splitlines() if x.startswith("warning:")]
    assert len(warned) == 1 and "square_length 0.04 (capture: 0.045)" in warned[0], warned
    assert json.loads((tmp_path / "scaled.json").read_text())["warnings"]
    argv = ["calib", "check", str(tmp_path / "good"), "--rig", str(tmp_path / "good.json"),
            "--board", str(tmp_path / "scaled.yaml")]  # fmt: skip
    assert main(argv) == 0
    warned = [x for x in capsys.readouterr().out.splitlines() if x.startswith("warning:")]
    assert len(warned) == 2 and "not the board the rig was calibrated with" in warned[1], warned
    rig = json.loads((tmp_path / "good.json").read_text())
    rig["cameras"]["zz"] = rig["cameras"].pop("c1")
    (tmp_path / "foreign.json").write_text(json.dumps(rig))
    assert (
        main(["calib", "check", str(tmp_path / "good"), "--rig", str(tmp_path / "foreign.json")])
        == 2
    )
    assert "a rig file from another capture" in _one_line(capsys)


def test_calibrated_intrinsics_also_recover_the_poses(tmp_path: Path) -> None:
    """``--intrinsics calibrate`` (cv2 per camera, then held) and ``refine`` (the same,
    then refined with the poses in pycolmap's bundle adjustment) on one rendered rig."""
    truth = _render(tmp_path / "cap", frames=12, seed=1)
    # One camera's depth in 0.1 mm units (a D405's): calibrating its colour intrinsics
    # keeps it (they used to come back with the default 1 mm, and fused 10x too deep).
    gt = json.loads((tmp_path / "cap/cameras.json").read_text())
    gt["c1"]["depth_scale"] = 1e-4
    (tmp_path / "cap/cameras.json").write_text(json.dumps(gt))
    worst = {}
    for mode in ("calibrate", "refine"):
        out = tmp_path / f"{mode}.json"
        rig = run_rig(RigConfig(tmp_path / "cap", tmp_path / "cap/board.yaml", out,
                                intrinsics=mode, report=False))  # fmt: skip
        # rig.json holds Brown-Conrady's five coefficients: a refined camera's k4-k6 came
        # back from the solve exactly zero (colmap_model.camera_info refuses anything else).
        assert all(c["dist_model"] == "brown_conrady" for c in rig["cameras"].values())
        assert rig["intrinsics"] == mode
        est = {s: np.asarray(c["T_world_cam"]) for s, c in rig["cameras"].items()}
        errs = pose_errors(est, truth, "c0")
        worst[mode] = max(e["position_m"] for e in errs.values())
        # Intrinsics from ~10 views of one board are much looser than factory ones
        # (measured: calibrate 24 mm and 1.2 deg at worst here, the focal length and the
        # depth trade off); the factory intrinsics give ~0.1 mm on the same capture
        # (test_rig_recovers_rendered_poses).
        assert all(e["position_m"] < 4e-2 and e["rotation_deg"] < 2.0 for e in errs.values())
        for s, c in rig["cameras"].items():
            f_true, f_est = gt[s]["K"][0][0], c["K"][0][0]
            assert abs(f_est - f_true) / f_true < 0.03
            assert c["depth_scale"] == gt[s]["depth_scale"]
    # Measured: worst camera 24.2 mm calibrated, 7.3 mm refined.
    assert worst["refine"] < 0.7 * worst["calibrate"], worst
    with pytest.raises(MoreError, match="--intrinsics refine is a pycolmap bundle adjustment"):
        RigConfig(tmp_path / "cap", tmp_path / "cap/board.yaml", tmp_path / "x.json",
                  intrinsics="refine", solver="scipy")  # fmt: skip


def test_robot_world_hand_eye(tmp_path: Path) -> None:
    from more.sim.render_rig import RenderRigConfig, render_rig

    cap = tmp_path / "robot"
    render_rig(RenderRigConfig("board-on-robot", cap, cameras=3, poses=16, resolution="848x480",
                               seed=2, progress=False))  # fmt: skip
    frames = [json.loads(line) for line in (cap / "frames.jsonl").read_text().splitlines()]
    assert all(len(f["T_base_flange"]) == 4 for f in frames)
    out = tmp_path / "rig.json"
    rig = run_rig(RigConfig(cap, cap / "board.yaml", out, world="robot", report=False))
    assert rig["world"] == "robot" and "T_flange_board" in rig["residuals"]
    assert rig["solver"] == "pycolmap"  # the default, for the robot world too
    check = check_rig(CheckConfig(cap, out))
    absolute = check["ground_truth"]["T_base_cam"]
    assert all(e["position_m"] < 1e-3 and e["rotation_deg"] < 0.1 for e in absolute.values()), (
        absolute
    )
    fb = check["ground_truth"]["T_flange_board"]
    assert fb["position_m"] < 1e-3 and fb["rotation_deg"] < 0.1
    # The scipy core (rigid board) on the same capture: as accurate (measured on this
    # capture: worst T_base_cam 0.54 mm against pycolmap's 0.52 mm).
    run_rig(RigConfig(cap, cap / "board.yaml", out, world="robot", solver="scipy", report=False,
                      overwrite=True))  # fmt: skip
    theirs = check_rig(CheckConfig(cap, out))["ground_truth"]["T_base_cam"]
    assert all(e["position_m"] < 1e-3 and e["rotation_deg"] < 0.1 for e in theirs.values())
    worst = max(e["position_m"] for e in absolute.values())
    assert worst < max(e["position_m"] for e in theirs.values()) + 2e-4, (absolute, theirs)
    # Intrinsics refined in the robot world's bundle adjustment too (the virtual
    # reference sensor's held): the solve runs and stays near the truth.
    refined = run_rig(RigConfig(cap, cap / "board.yaml", out, world="robot",
                                intrinsics="refine", report=False, overwrite=True))  # fmt: skip
    assert refined["intrinsics"] == "refine"
    got = check_rig(CheckConfig(cap, out))["ground_truth"]["T_base_cam"]
    # Measured: 0.28, 0.96 and 0.22 mm (cv2's Brown-Conrady fit of the D455's model).
    assert all(e["position_m"] < 5e-3 and e["rotation_deg"] < 0.5 for e in got.values()), got

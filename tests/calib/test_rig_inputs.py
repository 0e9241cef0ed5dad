"""``more calib rig``: inputs refused before anything is written (no rendering, fast)."""

from __future__ import annotations

from pathlib import Path

import pytest

from more.calib.board import BoardSpec, save_spec, write_pdf
from more.calib.rig import board_mismatch
from more.core.folders import claim_folder
from more.tools.cli import main


def _err(capsys: pytest.CaptureFixture[str]) -> str:
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("more: error:"), lines
    return lines[0]


def test_the_printed_pdf_as_board_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_pdf(BoardSpec(), tmp_path / "board.pdf")
    argv = ["calib", "rig", str(tmp_path / "cap"), "--board", str(tmp_path / "board.pdf"),
            "--out", str(tmp_path / "rig.json")]  # fmt: skip
    assert main(argv) == 2
    assert "printed PDF" in _err(capsys) and not (tmp_path / "rig.json").exists()


def test_a_report_folder_of_another_kind_is_refused_before_writing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    save_spec(BoardSpec(), tmp_path / "board.yaml")
    claim_folder(tmp_path / "rig_report", "dataset")
    argv = ["calib", "rig", str(tmp_path / "cap"), "--board", str(tmp_path / "board.yaml"),
            "--out", str(tmp_path / "rig.json")]  # fmt: skip
    assert main(argv) == 2
    err = _err(capsys)
    assert "episode dataset" in err and "calibration report" in err
    assert not (tmp_path / "rig.json").exists()


def test_an_existing_rig_file_is_kept_unless_overwrite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    save_spec(BoardSpec(), tmp_path / "board.yaml")
    (tmp_path / "rig.json").write_text('{"a calibration": "already written"}')
    argv = ["calib", "rig", str(tmp_path / "cap"), "--board", str(tmp_path / "board.yaml"),
            "--out", str(tmp_path / "rig.json")]  # fmt: skip
    assert main(argv) == 2
    assert "--overwrite" in _err(capsys)
    assert (tmp_path / "rig.json").read_text() == '{"a calibration": "already written"}'
    # With --overwrite it goes on to the capture (missing here, so refused on that instead).
    assert main([*argv, "--overwrite"]) == 2
    assert "--overwrite" not in _err(capsys)


def test_a_capture_board_that_differs_is_named_field_by_field(tmp_path: Path) -> None:
    cap = tmp_path / "cap"
    cap.mkdir()
    assert board_mismatch(cap, BoardSpec()) is None  # no board.yaml: nothing to compare
    save_spec(BoardSpec(), cap / "board.yaml")
    assert board_mismatch(cap, BoardSpec()) is None
    wrong = BoardSpec(square_length=0.04, marker_length=0.03)
    warning = board_mismatch(cap, wrong)
    assert warning is not None
    assert "square_length 0.04 (capture: 0.045)" in warning
    assert "marker_length 0.03 (capture: 0.034)" in warning and "squares_x" not in warning
    (cap / "board.yaml").write_text("squares_x: 8\n")  # partial: compared, not trusted
    warning = board_mismatch(cap, BoardSpec())
    assert warning is not None and "missing board field" in warning


def test_a_rig_file_without_board_or_fit_frames_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    import numpy as np

    from more.core.capture import CameraInfo, CaptureWriter

    cam = CameraInfo(64, 48, np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]))
    w = CaptureWriter(tmp_path / "cap", {"c0": cam})
    w.write_frame(0, {"c0": np.zeros((48, 64, 3), np.uint8)}, {"c0": np.zeros((48, 64), np.uint16)})
    rig = {"cameras": {"c0": {**cam.to_json(), "T_world_cam": np.eye(4).tolist()}}}
    (tmp_path / "no_board.json").write_text(json.dumps({**rig, "fit_frames": [0]}))
    (tmp_path / "no_fit.json").write_text(json.dumps({**rig, "board": BoardSpec().to_json()}))
    cap = str(tmp_path / "cap")
    assert main(["calib", "check", cap, "--rig", str(tmp_path / "no_board.json")]) == 2
    assert "names no board" in _err(capsys)
    assert main(["calib", "check", cap, "--rig", str(tmp_path / "no_fit.json")]) == 2
    assert "has no fit_frames" in _err(capsys)
    # A rotation that is not orthonormal (scaled by 1.01): refused on reading, by every
    # command that reads rig files (check here; export in test_export.py).
    bent = {**rig, "board": BoardSpec().to_json(), "fit_frames": [0]}
    bent["cameras"]["c0"]["T_world_cam"] = (np.diag([1.01, 1.01, 1.01, 1.0])).tolist()
    (tmp_path / "bent.json").write_text(json.dumps(bent))
    out = tmp_path / "check.json"
    out.write_text("earlier")
    argv = ["calib", "check", cap, "--rig", str(tmp_path / "bent.json"), "--json", str(out)]
    assert main(argv) == 2
    assert "camera c0" in (err := _err(capsys)) and "not orthonormal" in err, err
    assert out.read_text() == "earlier"

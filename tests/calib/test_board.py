"""ChArUco boards: spec validation, true-scale PDF, and subpixel detection against a known warp."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from more.calib.board import (
    BoardSpec,
    Detector,
    board_image,
    board_page,
    load_spec,
    pdf_page_size_m,
    save_spec,
    write_pdf,
)
from more.core.errors import MoreError
from more.tools.cli import main

PX_PER_M = 4000.0  # 4 px per mm


def _view(spec: BoardSpec, H: np.ndarray, size: tuple[int, int] = (800, 600)) -> np.ndarray:
    """The board seen through ``H``, rendered 4x supersampled then area-averaged (a camera's
    pixels integrate light; point-sampling a hard-edged board would alias)."""
    img = board_image(spec, PX_PER_M)
    ss = 4
    # Pixel centres: x_fine = ss * x + (ss - 1) / 2 maps view pixels to fine pixels.
    S = np.array([[ss, 0, (ss - 1) / 2], [0, ss, (ss - 1) / 2], [0, 0, 1.0]])
    fine = cv2.warpPerspective(
        img, S @ H, (size[0] * ss, size[1] * ss), flags=cv2.INTER_LINEAR, borderValue=255
    )
    return cv2.resize(fine, size, interpolation=cv2.INTER_AREA)


def _truth(spec: BoardSpec, H: np.ndarray) -> np.ndarray:
    # Board metres -> board-image pixel centres (square edges lie on pixel edges) -> view.
    src = spec.corner_points()[:, :2] * PX_PER_M - 0.5
    return cv2.perspectiveTransform(src.reshape(-1, 1, 2), H).reshape(-1, 2)


def test_detection_is_subpixel_under_a_known_homography() -> None:
    spec = BoardSpec()
    H = np.array([[0.4, 0.06, 90.0], [-0.04, 0.45, 70.0], [1e-4, 6e-5, 1.0]])
    det = Detector(spec).detect(_view(spec, H))
    assert det is not None and len(det.ids) == spec.num_corners
    err = np.linalg.norm(det.corners - _truth(spec, H)[det.ids], axis=1)
    assert err.mean() < 0.1 and err.max() < 0.3, err


def test_marker_corners_match_the_known_homography() -> None:
    spec = BoardSpec()
    H = np.array([[0.4, 0.06, 90.0], [-0.04, 0.45, 70.0], [1e-4, 6e-5, 1.0]])
    found = Detector(spec).detect_markers(_view(spec, H))
    assert found is not None
    obj, img = found
    assert len(obj) == 4 * len(spec.cv_board().getIds())
    assert np.allclose(obj[:, 2], 0.0)
    src = obj[:, :2] * PX_PER_M - 0.5
    truth = cv2.perspectiveTransform(src.reshape(-1, 1, 2), H).reshape(-1, 2)
    err = np.linalg.norm(img - truth, axis=1)
    assert err.mean() < 0.4 and err.max() < 0.8, err


def test_too_few_corners_or_no_board_is_rejected() -> None:
    spec = BoardSpec()
    H = np.array([[0.55, 0.0, 90.0], [0.0, 0.55, 70.0], [0.0, 0.0, 1.0]])
    view = _view(spec, H)
    assert Detector(spec).detect(np.full_like(view, 255)) is None
    corner = view.copy()
    corner[:, 400:] = 255  # the top-left squares stay visible: 4 corners, not collinear
    corner[350:, :] = 255
    found = Detector(spec, min_corners=4).detect(corner)
    assert found is not None and len(found[0]) == 4
    assert Detector(spec, min_corners=5).detect(corner) is None
    # A board of another dictionary is not this board.
    other = BoardSpec(dictionary="DICT_4X4_50")
    assert Detector(other).detect(view) is None


def test_spec_yaml_round_trip_and_errors(tmp_path: Path) -> None:
    spec = BoardSpec(squares_x=9, squares_y=6, square_length=0.03, marker_length=0.022)
    save_spec(spec, tmp_path / "b.yaml")
    assert load_spec(tmp_path / "b.yaml") == spec
    full = "squares_x: 7\nsquares_y: 5\ndictionary: DICT_5X5_100\nlegacy_pattern: false\n"
    (tmp_path / "bad.yaml").write_text(full + "square_length: 35\nmarker_length: 26\n")
    with pytest.raises(MoreError, match="lengths are metres"):
        load_spec(tmp_path / "bad.yaml")
    # A partial spec is refused, not filled in with the default board's values.
    (tmp_path / "partial.yaml").write_text("squares_x: 7\nsquares_y: 5\nsquare_length: 0.04\n")
    with pytest.raises(MoreError, match=r"missing board field.*marker_length, dictionary"):
        load_spec(tmp_path / "partial.yaml")
    # The printed PDF, or any binary file, handed over by mistake: one line, no traceback.
    write_pdf(spec, tmp_path / "board.pdf")
    with pytest.raises(MoreError, match=r"printed PDF.*board\.yaml"):
        load_spec(tmp_path / "board.pdf")
    (tmp_path / "img.yaml").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    with pytest.raises(MoreError, match="not a text file"):
        load_spec(tmp_path / "img.yaml")
    (tmp_path / "typo.yaml").write_text("squares: 7\n")
    with pytest.raises(MoreError, match="unknown board field"):
        load_spec(tmp_path / "typo.yaml")
    with pytest.raises(MoreError, match="marker_length"):
        BoardSpec(marker_length=0.05)
    with pytest.raises(MoreError, match="needs"):
        BoardSpec(squares_x=12, squares_y=12, dictionary="DICT_4X4_50")
    # legacy_pattern is a yes or a no: null or a word is refused (null read as "no", a word
    # failed later, in the detector, with a TypeError).
    lengths = "square_length: 0.04\nmarker_length: 0.03\n"
    for value in ("yes please", "null"):
        (tmp_path / "odd.yaml").write_text(full.replace("false", value) + lengths)
        with pytest.raises(MoreError, match="legacy_pattern must be true or false"):
            load_spec(tmp_path / "odd.yaml")


def test_pdf_page_is_the_smallest_iso_sheet_that_holds_the_board(tmp_path: Path) -> None:
    # ISO 216: A3 is 297 x 420 mm, A4 210 x 297 mm. The default 8x6 board of 45 mm
    # squares (360 x 270 mm) with 8 mm margins and its caption fits A3 landscape.
    spec = BoardSpec()
    out, paper = write_pdf(spec, tmp_path / "board.pdf")
    assert paper == "A3 landscape"
    w, h = pdf_page_size_m(out)
    assert (w, h) == (pytest.approx(0.420, abs=2e-4), pytest.approx(0.297, abs=2e-4))
    bw, bh = spec.size_m
    assert bw + 0.016 <= w and bh + 0.016 <= h
    small = BoardSpec(squares_x=5, squares_y=7, square_length=0.03, marker_length=0.022)
    _, paper = write_pdf(small, tmp_path / "small.pdf")
    w, h = pdf_page_size_m(tmp_path / "small.pdf")
    assert paper == "A4 portrait" and (w, h) == (pytest.approx(0.210, abs=2e-4),
                                                  pytest.approx(0.297, abs=2e-4))  # fmt: skip
    huge = BoardSpec(squares_x=10, squares_y=8, square_length=0.2, marker_length=0.15)
    _, paper = write_pdf(huge, tmp_path / "huge.pdf", dpmm=1)
    assert paper == "custom"
    w, h = pdf_page_size_m(tmp_path / "huge.pdf")
    assert w == pytest.approx(2.0 + 2 * 0.008, abs=2e-4)


@pytest.mark.parametrize(
    "spec",
    [BoardSpec(), BoardSpec(squares_x=5, squares_y=4, square_length=0.02, marker_length=0.015)],
)
def test_the_caption_is_on_the_page_below_the_board_and_names_paper_and_square(
    spec: BoardSpec,
) -> None:
    fig, paper = board_page(spec, dpmm=2)
    renderer = fig.canvas.get_renderer()
    page = fig.bbox
    (board,) = fig.axes
    (caption,) = fig.texts
    box = caption.get_window_extent(renderer)
    assert page.x0 <= box.x0 and box.x1 <= page.x1 and page.y0 <= box.y0
    assert box.y1 < board.get_window_extent(renderer).y0  # under the board, not over it
    text = caption.get_text()
    assert paper in text and f"one square measures {spec.square_length * 1e3:.1f} mm" in text


def test_calib_board_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calib", "board", "--out", str(tmp_path / "b.pdf")]) == 0
    assert load_spec(tmp_path / "b.yaml") == BoardSpec()
    assert (tmp_path / "b.pdf").read_bytes()[:5] == b"%PDF-"
    bad = BoardSpec().to_json() | {"squares_x": 1}
    (tmp_path / "s.yaml").write_text("".join(f"{k}: {v}\n" for k, v in bad.items()))
    capsys.readouterr()
    argv = ["calib", "board", "--spec", str(tmp_path / "s.yaml"), "--out", str(tmp_path / "c.pdf")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("more: error:") and "squares_x" in err and "\n" not in err


def test_a_pdf_path_that_is_a_folder_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The PDF's path is checked before the spec beside it is written (a folder named
    b.pdf left b.yaml behind, then the error)."""
    (tmp_path / "b.pdf").mkdir()
    assert main(["calib", "board", "--out", str(tmp_path / "b.pdf")]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.pdf"]

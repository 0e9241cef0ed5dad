"""ChArUco calibration boards: the YAML spec, a printable true-scale PDF, and detection.

The board frame (OpenCV's): origin at the outer corner of the first square, x
along the squares_x direction, y along squares_y, z out of the board's back
(a camera looking at the printed side sees z pointing away from it). The
chessboard corner with id j sits at ``corner_points()[j]``, metres.
"""

from __future__ import annotations

import dataclasses
import functools
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import yaml

from more.core.errors import MoreError
from more.core.io import atomic_path

DICTIONARIES = {n for n in dir(cv2.aruco) if n.startswith("DICT_")}


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board. Lengths in metres."""

    squares_x: int = 8
    squares_y: int = 6
    square_length: float = 0.045
    marker_length: float = 0.034
    dictionary: str = "DICT_5X5_100"
    legacy_pattern: bool = False
    """True for boards made by OpenCV < 4.6 (and some generators), whose first square
    is white when squares_y is even."""

    def __post_init__(self) -> None:
        for name in ("squares_x", "squares_y"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 2:
                raise MoreError(f"board spec: {name} must be an integer >= 2, got {v!r}")
        if not 0 < self.marker_length < self.square_length:
            raise MoreError(
                f"board spec: need 0 < marker_length ({self.marker_length}) < square_length "
                f"({self.square_length}), in metres"
            )
        if self.square_length > 1.0:
            raise MoreError(f"board spec: square_length {self.square_length} m; lengths are metres")
        if self.dictionary not in DICTIONARIES:
            raise MoreError(f"board spec: unknown ArUco dictionary {self.dictionary!r}")
        dict_size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        markers = (self.squares_x * self.squares_y) // 2
        if dict_size.bytesList.shape[0] < markers:
            raise MoreError(
                f"board spec: {self.dictionary} has {dict_size.bytesList.shape[0]} markers, "
                f"the board needs {markers}"
            )

    @property
    def size_m(self) -> tuple[float, float]:
        return self.squares_x * self.square_length, self.squares_y * self.square_length

    @property
    def num_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)

    def cv_board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        board = cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_length, self.marker_length, d
        )
        board.setLegacyPattern(self.legacy_pattern)
        return board

    def corner_points(self) -> np.ndarray:
        """(num_corners, 3) float64 chessboard corners in the board frame, by id."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64)

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def describe(self) -> str:
        w, h = self.size_m
        return (
            f"ChArUco {self.squares_x}x{self.squares_y}, square {self.square_length * 1e3:.1f} mm, "
            f"marker {self.marker_length * 1e3:.1f} mm, {self.dictionary}"
            f"{', legacy pattern' if self.legacy_pattern else ''}; board {w * 1e3:.0f} x "
            f"{h * 1e3:.0f} mm"
        )


def load_spec(path: Path | str) -> BoardSpec:
    path = Path(path)
    if not path.is_file():
        raise MoreError(f"{path}: no such board spec")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise MoreError(f"{path}: not YAML ({' '.join(str(exc).split())})") from None
    return spec_from_dict(raw, str(path))


def spec_from_dict(raw: Any, where: str) -> BoardSpec:
    if not isinstance(raw, dict):
        raise MoreError(f"{where}: a board spec is a mapping of fields")
    known = {f.name for f in dataclasses.fields(BoardSpec)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise MoreError(f"{where}: unknown board field(s) {', '.join(unknown)}")
    try:
        return BoardSpec(**raw)
    except MoreError as exc:
        raise MoreError(f"{where}: {exc}") from None
    except TypeError as exc:
        raise MoreError(f"{where}: {exc}") from None


def save_spec(spec: BoardSpec, path: Path | str) -> None:
    with atomic_path(Path(path)) as tmp:
        tmp.write_text(yaml.safe_dump(spec.to_json(), sort_keys=False))


def board_image(spec: BoardSpec, px_per_m: float, margin_px: int = 0) -> np.ndarray:
    """Greyscale uint8 image of the board at ``px_per_m`` (square edges on pixel edges)."""
    w, h = spec.size_m
    size = (round(w * px_per_m) + 2 * margin_px, round(h * px_per_m) + 2 * margin_px)
    img = spec.cv_board().generateImage(size, marginSize=margin_px, borderBits=1)
    return np.asarray(img, dtype=np.uint8)


def write_pdf(spec: BoardSpec, out: Path | str, margin: float = 0.015, dpmm: int = 12) -> Path:
    """A one-page PDF with the board at true scale (print at 100 %), its size written on it.

    The page is the board plus ``margin`` metres on every side and a caption strip;
    the board is a raster of ``dpmm`` pixels per millimetre placed at its exact
    physical size, so the printed squares measure ``square_length``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    w, h = spec.size_m
    caption = 0.012
    page_w, page_h = w + 2 * margin, h + 2 * margin + caption
    inch = 0.0254
    fig = plt.figure(figsize=(page_w / inch, page_h / inch))
    ax = fig.add_axes((margin / page_w, (margin + caption) / page_h, w / page_w, h / page_h))
    ax.imshow(board_image(spec, dpmm * 1000.0), cmap="gray", vmin=0, vmax=255, interpolation="none")
    ax.set_axis_off()
    fig.text(
        margin / page_w,
        (margin + caption * 0.25) / page_h,
        f"{spec.describe()}. Print at 100 % (no scaling); check one square with a ruler.",
        fontsize=7,
    )
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="pdf")
    plt.close(fig)
    return out


def pdf_page_size_m(path: Path | str) -> tuple[float, float]:
    """The first MediaBox of a PDF, metres (for checks; PDF points are 1/72 inch)."""
    text = Path(path).read_bytes().decode("latin-1")
    m = re.search(r"/MediaBox\s*\[\s*0\s+0\s+([\d.]+)\s+([\d.]+)\s*\]", text)
    if m is None:
        raise MoreError(f"{path}: no MediaBox found")
    return float(m.group(1)) * 0.0254 / 72, float(m.group(2)) * 0.0254 / 72


class Detection(NamedTuple):
    ids: np.ndarray  # (n,) int, chessboard corner ids
    corners: np.ndarray  # (n, 2) float64 subpixel image points, pixel centres at integers


class Detector:
    """ChArUco detection through ``cv2.aruco.CharucoDetector`` (subpixel corners)."""

    def __init__(self, spec: BoardSpec, min_corners: int = 6) -> None:
        self.spec = spec
        self.min_corners = min_corners
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        charuco = cv2.aruco.CharucoParameters()
        charuco.tryRefineMarkers = True
        self._board = spec.cv_board()
        self._det = cv2.aruco.CharucoDetector(self._board, charuco, params)

    def detect(self, image: np.ndarray) -> Detection | None:
        """Corners of one view, or None when fewer than ``min_corners`` are found."""
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        corners, ids, _, _ = self._det.detectBoard(grey)
        if ids is None or len(ids) < self.min_corners:
            return None
        if self._board.checkCharucoCornersCollinear(ids):
            return None  # corners on one line fix no pose
        ids = ids.reshape(-1).astype(np.int64)
        pts = corners.reshape(-1, 2).astype(np.float64)
        order = np.argsort(ids)
        return Detection(ids[order], pts[order])

    def detect_markers(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The ArUco markers' own corners of one view: ``(object (n, 3), image (n, 2))``.

        These are the points the old ``estimatePoseBoard`` fitted a pose to (what most
        single-snapshot rigs still do); the bench compares against them. The chessboard
        corners of :meth:`detect` are the more precise ones.
        """
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        _, _, marker_corners, marker_ids = self._det.detectBoard(grey)
        if marker_ids is None or 4 * len(marker_ids) < self.min_corners:
            return None
        obj, img = self._marker_board.matchImagePoints(marker_corners, marker_ids)
        return obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)

    @functools.cached_property
    def _marker_board(self) -> cv2.aruco.Board:
        """A plain aruco Board over the same markers (CharucoBoard.matchImagePoints
        expects chessboard corners); built once, on the first :meth:`detect_markers`."""
        b = self._board
        obj_pts = [np.asarray(p, dtype=np.float32) for p in b.getObjPoints()]
        ids = np.asarray(b.getIds(), dtype=np.int32)
        return cv2.aruco.Board(obj_pts, b.getDictionary(), ids)

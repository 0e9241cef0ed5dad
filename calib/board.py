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
from more.core.figures import pyplot, save_figure
from more.core.io import atomic_path

DICTIONARIES = {n for n in dir(cv2.aruco) if n.startswith("DICT_")}
BOARD_NAME = "board.yaml"
"""The board spec a rendered board capture keeps beside its images."""
BOARD_STANDOFF_M = 0.13
"""A hand-eye session's board mount: the board's plane sits this far out along the
flange's z axis (past the hand), centred on it."""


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
        if not isinstance(self.legacy_pattern, bool):  # YAML's null or "yes please"
            raise MoreError(
                f"board spec: legacy_pattern must be true or false, got {self.legacy_pattern!r}"
            )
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


def flange_to_board(spec: BoardSpec) -> np.ndarray:
    """``T_flange_board`` of the hand-eye mount: the printed face looks out along the
    flange's +z, its plane :data:`BOARD_STANDOFF_M` out, centred on the flange's axis
    (the real session's mount, and the simulated arm's)."""
    w, h = spec.size_m
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = np.array([0.0, 0.0, BOARD_STANDOFF_M]) - T[:3, :3] @ np.array([w / 2, h / 2, 0.0])
    return T


def load_spec(path: Path | str) -> BoardSpec:
    """The board spec YAML at ``path``; every field is required (see :func:`spec_from_dict`)."""
    path = Path(path)
    if not path.is_file():
        raise MoreError(f"{path}: no such board spec")
    data = path.read_bytes()
    if data.startswith(b"%PDF"):
        raise MoreError(
            f"{path} is the printed PDF; pass the board's YAML spec, which `more calib board` "
            f"writes beside it ({path.with_suffix('.yaml').name})"
        )
    try:
        raw = yaml.safe_load(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise MoreError(f"{path}: not a text file; a board spec is YAML") from None
    except yaml.YAMLError as exc:
        raise MoreError(f"{path}: not YAML ({' '.join(str(exc).split())})") from None
    return spec_from_dict(raw, str(path))


def spec_from_dict(raw: Any, where: str) -> BoardSpec:
    """A spec from a mapping that names every field: a board filled in with defaults would
    calibrate silently at the wrong scale (a wrong square_length still reprojects well)."""
    if not isinstance(raw, dict):
        raise MoreError(f"{where}: a board spec is a mapping of fields")
    names = [f.name for f in dataclasses.fields(BoardSpec)]
    unknown = sorted(set(raw) - set(names))
    if unknown:
        raise MoreError(f"{where}: unknown board field(s) {', '.join(unknown)}")
    missing = [n for n in names if n not in raw]
    if missing:
        raise MoreError(
            f"{where}: missing board field(s) {', '.join(missing)}; every field is required "
            "(the board.yaml that `more calib board` writes has them all)"
        )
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


PAPER_MM: dict[str, tuple[float, float]] = {
    "A4": (210.0, 297.0),
    "A3": (297.0, 420.0),
    "A2": (420.0, 594.0),
    "A1": (594.0, 841.0),
    "A0": (841.0, 1189.0),
}
"""ISO 216 sheets (short x long side, mm), smallest first."""


def paper_for(
    size_m: tuple[float, float], margin: float, caption: float
) -> tuple[str, tuple[float, float]]:
    """The smallest ISO sheet, either way round, that holds a ``size_m`` board with ``margin``
    on every side and a ``caption`` strip below it: ``(name, (width, height) metres)``.

    A board larger than A0 gets a custom page of its own size (``"custom"``).
    """
    w, h = size_m
    need_w, need_h = w + 2 * margin, h + 2 * margin + caption
    for name, (short, long) in PAPER_MM.items():
        for pw, ph, turn in ((short, long, "portrait"), (long, short, "landscape")):
            if need_w <= pw / 1e3 + 1e-9 and need_h <= ph / 1e3 + 1e-9:
                return f"{name} {turn}", (pw / 1e3, ph / 1e3)
    return "custom", (need_w, need_h)


CAPTION_M = 0.009
"""Height of the two caption lines under the board, metres (7 pt text)."""


def write_pdf(
    spec: BoardSpec, out: Path | str, margin: float = 0.008, dpmm: int = 12
) -> tuple[Path, str]:
    """A one-page PDF with the board at true scale (print at 100 %); returns ``(out, paper)``.

    See :func:`board_page`; a ``margin`` of 8 mm is inside what office printers can print
    to, and keeps the default board on A3.
    """
    fig, paper = board_page(spec, margin, dpmm)
    return save_figure(fig, Path(out)), paper


def board_page(spec: BoardSpec, margin: float = 0.008, dpmm: int = 12) -> tuple[Any, str]:
    """The board's page: a figure the size of the paper, and the paper's name.

    The page is the smallest ISO sheet (:func:`paper_for`) that holds the board with
    ``margin`` metres on every side and a caption strip; the board is centred on it, a
    raster of ``dpmm`` pixels per millimetre placed at its exact physical size, so the
    printed squares measure ``square_length``. The caption names the board, the paper
    and the true square length, to check with a ruler.
    """
    w, h = spec.size_m
    paper, (page_w, page_h) = paper_for(spec.size_m, margin, CAPTION_M)
    left = (page_w - w) / 2
    bottom = (page_h - h + CAPTION_M) / 2
    inch = 0.0254
    fig = pyplot().figure(figsize=(page_w / inch, page_h / inch))
    ax = fig.add_axes((left / page_w, bottom / page_h, w / page_w, h / page_h))
    ax.imshow(board_image(spec, dpmm * 1000.0), cmap="gray", vmin=0, vmax=255, interpolation="none")
    ax.set_axis_off()
    lines = (
        f"{spec.describe()}.\n{paper} paper ({page_w * 1e3:.0f} x {page_h * 1e3:.0f} mm). "
        f"Print at 100 % (no scaling): one square measures {spec.square_length * 1e3:.1f} mm."
    )
    fig.text(margin / page_w, (bottom - CAPTION_M) / page_h, lines, fontsize=7, va="bottom")
    return fig, paper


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

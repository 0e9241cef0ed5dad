"""The multi-camera capture folder: writer, reader and validator.

One folder per capture session (docs/conventions.md, "The capture folder"),
written the same way by the renderer and the real recorder::

    CAPTURE/
      cameras.json              {SERIAL: {"width", "height", "K", "dist_model", "dist",
                                "depth_scale"}}
      frames.jsonl              one line per frame: {"index": i, "cameras": {SERIAL: {"device_ts",
                                "host_ts"}}, "T_base_flange": 4x4 (optional)}
      SERIAL/color/NNNNNN.png   8-bit RGB
      SERIAL/depth/NNNNNN.png   uint16 depth in units of depth_scale metres, aligned to colour
      SERIAL/mask/NNNNNN.png    optional uint16 label image (0 = background)
      ground_truth.json         rendered captures only

A camera missing from a frame has no entry in that frame's ``cameras`` and no
image for that index. Images are written atomically (temporary name, rename) and
a frame's line is added to ``frames.jsonl`` only after its images, which is
rewritten atomically, so after a crash every listed frame is complete and a
writer reopened on the folder continues after the last one.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from more.core.errors import MoreError
from more.core.io import atomic_path, fsync_dir, read_json, write_json_atomic

CAMERAS_NAME = "cameras.json"
FRAMES_NAME = "frames.jsonl"
GROUND_TRUTH_NAME = "ground_truth.json"
DIST_MODELS = ("none", "brown_conrady", "inverse_brown_conrady")


CameraKey = tuple[int, int, bytes, str, bytes]
"""What :meth:`CameraInfo.model_key` returns."""


@dataclass(frozen=True)
class CameraInfo:
    """Intrinsics of one colour stream (depth is aligned to it)."""

    width: int
    height: int
    K: np.ndarray  # (3, 3) float64, pixels
    dist_model: str = "none"
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))  # k1, k2, p1, p2, k3
    depth_scale: float = 0.001  # metres per depth unit

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", np.asarray(self.K, dtype=np.float64))
        object.__setattr__(self, "dist", np.asarray(self.dist, dtype=np.float64).reshape(-1))

    def model_key(self) -> CameraKey:
        """The camera model as a hashable value (size, K, distortion): the key of the
        per-camera ray caches (calib.fusion, real.segment, sim.render)."""
        return (self.width, self.height, self.K.tobytes(), self.dist_model, self.dist.tobytes())

    @classmethod
    def from_model_key(cls, key: CameraKey) -> CameraInfo:
        """The camera of :meth:`model_key` (default depth scale)."""
        w, h, k_bytes, model, d_bytes = key
        return cls(w, h, np.frombuffer(k_bytes).reshape(3, 3), model, np.frombuffer(d_bytes))

    def fault(self) -> str | None:
        if not (isinstance(self.width, int) and isinstance(self.height, int)):
            return "width and height must be integers"
        if self.width < 1 or self.height < 1:
            return f"image size {self.width}x{self.height} is not positive"
        if self.K.shape != (3, 3) or not np.isfinite(self.K).all():
            return f"K must be a finite 3x3 matrix, got shape {self.K.shape}"
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0 or self.K[2, 2] != 1 or self.K[1, 0] != 0:
            return "K must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0"
        if self.dist_model not in DIST_MODELS:
            return f"dist_model {self.dist_model!r} is not one of {', '.join(DIST_MODELS)}"
        if self.dist.shape != (5,) or not np.isfinite(self.dist).all():
            return f"dist must be 5 finite numbers (k1, k2, p1, p2, k3), got {self.dist.shape[0]}"
        if not (math.isfinite(self.depth_scale) and self.depth_scale > 0):
            return f"depth_scale must be a positive number, got {self.depth_scale}"
        return None

    def to_json(self) -> dict[str, Any]:
        return {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist_model": self.dist_model,
            "dist": self.dist.tolist(),
            "depth_scale": self.depth_scale,
        }

    @staticmethod
    def from_json(d: Mapping[str, Any], where: str) -> CameraInfo:
        try:
            cam = CameraInfo(
                width=d["width"],
                height=d["height"],
                K=np.asarray(d["K"], dtype=np.float64),
                dist_model=d.get("dist_model", "none"),
                dist=np.asarray(d.get("dist", [0.0] * 5), dtype=np.float64),
                depth_scale=float(d.get("depth_scale", 0.001)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise MoreError(f"{where}: bad camera entry ({exc!r})") from None
        fault = cam.fault()
        if fault:
            raise MoreError(f"{where}: {fault}")
        return cam


@dataclass
class FrameRecord:
    index: int
    cameras: dict[str, dict[str, float]]  # serial -> {"device_ts", "host_ts"}
    T_base_flange: np.ndarray | None = None  # (4, 4)

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"index": self.index, "cameras": self.cameras}
        if self.T_base_flange is not None:
            d["T_base_flange"] = np.asarray(self.T_base_flange).tolist()
        return d


def check_serial(serial: str, where: str) -> str:
    """``serial``, refused unless it can name one folder (images live in ``CAPTURE/SERIAL``)."""
    if (
        not serial
        or serial in (".", "..")
        or any(c in serial for c in "/\\\0")
        or serial != serial.strip()
    ):
        raise MoreError(
            f"{where}: camera serial {serial!r} cannot name a folder (empty, '.', '..', "
            "a slash or surrounding spaces)"
        )
    return serial


def image_path(root: Path, serial: str, kind: str, index: int) -> Path:
    return Path(root) / serial / kind / f"{index:06d}.png"


def write_png(path: Path, image: np.ndarray) -> None:
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise MoreError(f"{path}: PNG encoding failed")
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())


class CaptureWriter:
    """Write a capture folder frame by frame; reopening an existing one resumes it.

    The cameras of an existing folder must equal the ones given (a different rig
    is refused, not overwritten). Frame indices must increase.
    """

    def __init__(self, root: Path | str, cameras: Mapping[str, CameraInfo]) -> None:
        self.root = Path(root)
        self.cameras = dict(cameras)
        if not self.cameras:
            raise MoreError("a capture needs at least one camera")
        for serial, cam in self.cameras.items():
            check_serial(serial, "a camera")
            fault = cam.fault()
            if fault:
                raise MoreError(f"camera {serial}: {fault}")
        path = self.root / CAMERAS_NAME
        mine = {s: c.to_json() for s, c in self.cameras.items()}
        self.frames: list[FrameRecord] = []
        if path.is_file():
            stored = read_json(path, "a capture's cameras")
            if stored != json.loads(json.dumps(mine)):
                raise MoreError(
                    f"{self.root} already holds a capture from other cameras; choose another folder"
                )
            self.frames = read_frames(self.root)
            _cut_torn_line(self.root / FRAMES_NAME)
        else:
            self.root.mkdir(parents=True, exist_ok=True)
            for serial in self.cameras:
                for kind in ("color", "depth"):
                    (self.root / serial / kind).mkdir(parents=True, exist_ok=True)
            write_json_atomic(path, mine)

    @property
    def next_index(self) -> int:
        return self.frames[-1].index + 1 if self.frames else 0

    def write_frame(
        self,
        index: int,
        color: Mapping[str, np.ndarray],
        depth: Mapping[str, np.ndarray],
        masks: Mapping[str, np.ndarray] | None = None,
        stamps: Mapping[str, tuple[float, float]] | None = None,
        T_base_flange: np.ndarray | None = None,
    ) -> None:
        """Write one frame: RGB uint8 (H, W, 3) and depth uint16 (H, W) per camera present."""
        if index < self.next_index:
            raise MoreError(f"frame {index} is already written (next is {self.next_index})")
        if set(color) != set(depth):
            raise MoreError(f"frame {index}: colour and depth come from different cameras")
        for serial in color:
            if serial not in self.cameras:
                raise MoreError(f"frame {index}: camera {serial} is not in {CAMERAS_NAME}")
            cam = self.cameras[serial]
            rgb, d = np.asarray(color[serial]), np.asarray(depth[serial])
            if rgb.shape != (cam.height, cam.width, 3) or rgb.dtype != np.uint8:
                raise MoreError(
                    f"frame {index}, camera {serial}: colour must be uint8 "
                    f"({cam.height}, {cam.width}, 3), got {rgb.dtype} {rgb.shape}"
                )
            if d.shape != (cam.height, cam.width) or d.dtype != np.uint16:
                raise MoreError(
                    f"frame {index}, camera {serial}: depth must be uint16 "
                    f"({cam.height}, {cam.width}), got {d.dtype} {d.shape}"
                )
            write_png(image_path(self.root, serial, "color", index), rgb[..., ::-1])
            write_png(image_path(self.root, serial, "depth", index), d)
            if masks is not None and serial in masks:
                m = np.asarray(masks[serial])
                if m.shape != d.shape:
                    raise MoreError(f"frame {index}, camera {serial}: mask size {m.shape}")
                write_png(image_path(self.root, serial, "mask", index), m.astype(np.uint16))
        stamp = dict(stamps or {})
        cams = {
            s: {
                "device_ts": float(stamp.get(s, (0.0, 0.0))[0]),
                "host_ts": float(stamp.get(s, (0.0, 0.0))[1]),
            }
            for s in color
        }
        rec = FrameRecord(index, cams, T_base_flange)
        # Appended, one line per frame after its images: the line is the frame's commit.
        # Rewriting the whole file per frame cost a long live recording time in
        # proportion to its length; a crash mid-line leaves a torn last line, which
        # read_frames ignores and a resumed writer cuts off.
        path = self.root / FRAMES_NAME
        new = not path.exists()
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(rec.to_json()) + "\n")
            f.flush()
            os.fsync(f.fileno())
        if new:  # the file's own name, durable too
            fsync_dir(self.root)
        self.frames.append(rec)

    def write_ground_truth(self, truth: Mapping[str, Any]) -> None:
        write_json_atomic(self.root / GROUND_TRUTH_NAME, dict(truth))


def read_cameras(root: Path | str) -> dict[str, CameraInfo]:
    root = Path(root)
    path = root / CAMERAS_NAME
    if not root.is_dir():
        raise MoreError(f"{root}: not a folder")
    if not path.is_file():
        raise MoreError(f"{root}: not a capture folder (no {CAMERAS_NAME})")
    raw = read_json(path, "a capture's cameras")
    if not isinstance(raw, dict) or not raw:
        raise MoreError(f"{path}: expected an object of cameras keyed by serial")
    for s in raw:
        check_serial(s, str(path))
    return {str(s): CameraInfo.from_json(d, f"{path}: camera {s}") for s, d in raw.items()}


def _pose(raw: Any, where: str) -> np.ndarray:
    """A finite rigid 4x4 pose, or one MoreError line (a solve would take it as given)."""
    T = np.asarray(raw, dtype=np.float64).reshape(4, 4)
    R = T[:3, :3]
    rigid = np.allclose(R.T @ R, np.eye(3), atol=1e-6) and np.linalg.det(R) > 0
    if not np.isfinite(T).all() or not rigid or not np.allclose(T[3], [0, 0, 0, 1]):
        raise MoreError(f"{where} is not a finite rigid pose")
    return T


def _cut_torn_line(path: Path) -> None:
    """Cut a last line that a crash left without its newline (a frame never committed)."""
    if not path.is_file():
        return
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)
            f.flush()
            os.fsync(f.fileno())


def read_frames(root: Path | str) -> list[FrameRecord]:
    """The frame records of a capture; a torn last line (no newline: the writer crashed
    while appending it) is not a frame."""
    path = Path(root) / FRAMES_NAME
    if not path.is_file():
        return []
    frames: list[FrameRecord] = []
    text = path.read_text()
    lines = text.splitlines()
    if lines and not text.endswith("\n"):
        lines.pop()
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            T = d.get("T_base_flange")
            rec = FrameRecord(
                int(d["index"]),
                {
                    check_serial(str(k), f"{path}: line {n}"): dict(v)
                    for k, v in d["cameras"].items()
                },
                None if T is None else _pose(T, f"{path}: line {n}: T_base_flange"),
            )
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise MoreError(f"{path}: line {n} is not a frame record ({exc!r})") from None
        if frames and rec.index <= frames[-1].index:
            raise MoreError(f"{path}: line {n}: frame index {rec.index} does not increase")
        frames.append(rec)
    return frames


class Capture:
    """A validated capture folder (see :func:`open_capture`)."""

    def __init__(self, root: Path, cameras: dict[str, CameraInfo], frames: list[FrameRecord]):
        self.root = root
        self.cameras = cameras
        self.frames = frames

    @property
    def serials(self) -> list[str]:
        return list(self.cameras)

    def has(self, serial: str, index: int) -> bool:
        return image_path(self.root, serial, "color", index).is_file()

    def _read(self, serial: str, kind: str, index: int) -> np.ndarray:
        path = image_path(self.root, serial, kind, index)
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise MoreError(f"{path}: missing or unreadable image")
        return img

    def color(self, serial: str, index: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        img = self._read(serial, "color", index)
        if img.ndim != 3 or img.dtype != np.uint8:
            raise MoreError(f"{image_path(self.root, serial, 'color', index)}: not 8-bit colour")
        return np.ascontiguousarray(img[..., 2::-1])

    def depth(self, serial: str, index: int) -> np.ndarray:
        """(H, W) uint16 in depth units; see :meth:`depth_m`."""
        img = self._read(serial, "depth", index)
        if img.ndim != 2 or img.dtype != np.uint16:
            raise MoreError(f"{image_path(self.root, serial, 'depth', index)}: not 16-bit depth")
        return img

    def depth_m(self, serial: str, index: int) -> np.ndarray:
        return self.depth(serial, index).astype(np.float32) * self.cameras[serial].depth_scale

    def mask(self, serial: str, index: int) -> np.ndarray | None:
        path = image_path(self.root, serial, "mask", index)
        return self._read(serial, "mask", index) if path.is_file() else None

    def ground_truth(self) -> dict[str, Any] | None:
        path = self.root / GROUND_TRUTH_NAME
        if not path.is_file():
            return None
        truth = read_json(path, "a capture's ground truth")
        if not isinstance(truth, dict):
            raise MoreError(f"{path}: expected an object")
        return truth


def open_capture(root: Path | str, check_images: bool = True) -> Capture:
    """Open and validate a capture folder; every fault is one clear :class:`MoreError` line.

    Checks: cameras.json parses; every camera has a folder and every camera
    folder is in cameras.json; frames.jsonl parses with increasing indices; each
    listed (frame, camera) has a colour and a depth image, and (with
    ``check_images``) their sizes match cameras.json and each other.
    """
    root = Path(root)
    cameras = read_cameras(root)
    folders = {p.name for p in root.iterdir() if p.is_dir() and (p / "color").is_dir()}
    missing = sorted(set(cameras) - folders)
    if missing:
        raise MoreError(f"{root}: {CAMERAS_NAME} lists camera {missing[0]} but it has no folder")
    extra = sorted(folders - set(cameras))
    if extra:
        raise MoreError(f"{root}: camera folder {extra[0]} is not in {CAMERAS_NAME}")
    frames = read_frames(root)
    if not frames:
        raise MoreError(f"{root}: no frames ({FRAMES_NAME} is missing or empty)")
    cap = Capture(root, cameras, frames)
    for f in frames:
        for serial in f.cameras:
            if serial not in cameras:
                raise MoreError(f"{root}: frame {f.index} names unknown camera {serial}")
            for kind in ("color", "depth"):
                if not image_path(root, serial, kind, f.index).is_file():
                    raise MoreError(f"{root}: frame {f.index}, camera {serial}: no {kind} image")
            if check_images:
                cam = cameras[serial]
                rgb, d = cap.color(serial, f.index), cap.depth(serial, f.index)
                if rgb.shape[:2] != d.shape:
                    raise MoreError(
                        f"{root}: frame {f.index}, camera {serial}: colour {rgb.shape[1]}x"
                        f"{rgb.shape[0]} and depth {d.shape[1]}x{d.shape[0]} sizes differ"
                    )
                if rgb.shape[:2] != (cam.height, cam.width):
                    raise MoreError(
                        f"{root}: frame {f.index}, camera {serial}: image {rgb.shape[1]}x"
                        f"{rgb.shape[0]} but {CAMERAS_NAME} says {cam.width}x{cam.height}"
                    )
    return cap

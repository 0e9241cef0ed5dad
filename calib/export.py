"""``more calib export``: a rig file as a COLMAP model that other tools read.

One COLMAP camera per rig camera, one rig (the first camera the reference sensor), one
frame, one image per camera, no points; world = the rig's world. Written as text
(``cameras.txt``, ``images.txt``, ``points3D.txt``, with ``rigs.txt`` and
``frames.txt``) and binary (``.bin``), by pycolmap itself.

Camera models: nerfstudio and gsplat read ``OPENCV`` and ``PINHOLE``, not
``FULL_OPENCV``, so ``none`` is ``PINHOLE`` and every distortion model is written as
``OPENCV`` (k1, k2, p1, p2): exactly for ``brown_conrady`` with k3 = 0; otherwise
(k3 != 0, or ``inverse_brown_conrady``, which COLMAP lacks) fitted by linear least
squares to the camera's own model over the image, and the largest pixel error the fit
leaves is reported. With ``--undistort CAPTURE`` the cameras are ``PINHOLE`` of the same
K instead, exact for the undistorted images written beside the model. COLMAP puts the
first pixel's centre at (0.5, 0.5), this project at (0, 0) (docs/conventions.md): the
principal point is shifted by half a pixel.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import pycolmap
import tyro

from more.calib.check import check_rig_matches, read_rig, rig_cameras
from more.calib.colmap_model import rigid
from more.calib.poses import invert
from more.core.camera import pixel_rays, project
from more.core.capture import CameraInfo, open_capture
from more.core.errors import MoreError
from more.core.folders import describe_kind, folder_kind
from more.core.io import atomic_path

FORMATS = ("colmap",)
MODEL_FILES = frozenset(
    f"{name}.{ext}" for name in ("cameras", "images", "points3D", "rigs", "frames")
    for ext in ("bin", "txt")
)  # fmt: skip
"""What a COLMAP model folder holds: an --out holding any of them is refused."""


@dataclass
class ExportConfig:
    """``more calib export``: write a rig file as a COLMAP model."""

    rig: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RIG")]
    """rig.json from ``more calib rig``."""
    out: Path
    """Folder to write the model into (created; one that holds a model is refused, unless
    --overwrite)."""
    format: str = "colmap"
    """colmap (the only one)."""
    undistort: Path | None = None
    """A capture of the rig: its colour images of ``--frame`` are written undistorted to
    ``OUT/images/SERIAL.png``, and every camera is exported as PINHOLE (exact for them)."""
    frame: int | None = None
    """The capture's frame to undistort (default: its first)."""
    overwrite: bool = False
    """Replace the model files (and undistorted images) already in --out."""

    def __post_init__(self) -> None:
        self.rig, self.out = Path(self.rig), Path(self.out)
        self.undistort = None if self.undistort is None else Path(self.undistort)
        if self.format not in FORMATS:
            raise MoreError(f"--format must be one of {', '.join(FORMATS)}")
        if self.frame is not None and self.undistort is None:
            raise MoreError("--frame names the frame of --undistort CAPTURE; pass both")


def opencv_fit(cam: CameraInfo, grid: int = 40) -> tuple[list[float], float]:
    """``OPENCV`` (k1, k2, p1, p2) for ``cam``'s distortion, and the largest pixel error of
    the fit over a grid of pixels covering the image."""
    u, v = np.meshgrid(np.linspace(0, cam.width - 1, grid), np.linspace(0, cam.height - 1, grid))
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    xy = pixel_rays(cam, uv)[:, :2]
    want = project(cam, np.concatenate([xy, np.ones((len(xy), 1))], axis=1))
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    fx, fy = cam.K[0, 0], cam.K[1, 1]
    # OPENCV's distortion is linear in its coefficients given the undistorted point.
    A = np.zeros((2 * len(x), 4))
    A[0::2] = np.stack([fx * x * r2, fx * x * r2 * r2, fx * 2 * x * y, fx * (r2 + 2 * x * x)], 1)
    A[1::2] = np.stack([fy * y * r2, fy * y * r2 * r2, fy * (r2 + 2 * y * y), fy * 2 * x * y], 1)
    base = np.stack([fx * x + cam.K[0, 2], fy * y + cam.K[1, 2]], axis=1)
    b = (want - base).reshape(-1)
    coef = np.linalg.lstsq(A, b, rcond=None)[0]
    err = np.linalg.norm((A @ coef - b).reshape(-1, 2), axis=1)
    return [float(c) for c in coef], float(err.max())


def colmap_model(
    cam: CameraInfo, camera_id: int, pinhole: bool = False
) -> tuple[pycolmap.Camera, float]:
    """The COLMAP camera for ``cam`` (see the module's doc), and the fit's largest error (px);
    ``pinhole``: PINHOLE of the same K, for images undistorted by :func:`undistort`."""
    fx, fy = cam.K[0, 0], cam.K[1, 1]
    cx, cy = cam.K[0, 2] + 0.5, cam.K[1, 2] + 0.5
    if abs(cam.K[0, 1]) > 1e-9:
        raise MoreError(f"camera {camera_id}: a skewed K has no OPENCV or PINHOLE model")
    if pinhole or cam.dist_model == "none" or not np.any(cam.dist):
        params, model, err = [fx, fy, cx, cy], "PINHOLE", 0.0
    elif cam.dist_model == "brown_conrady" and cam.dist[4] == 0:
        params, model, err = [fx, fy, cx, cy, *map(float, cam.dist[:4])], "OPENCV", 0.0
    else:
        coef, err = opencv_fit(cam)
        params, model = [fx, fy, cx, cy, *coef], "OPENCV"
    camera = pycolmap.Camera(model=model, width=cam.width, height=cam.height, params=params,
                             camera_id=camera_id)  # fmt: skip
    return camera, err


def undistort(cam: CameraInfo, image: np.ndarray) -> np.ndarray:
    """``image`` as a pinhole camera of the same K and size sees it (OpenCV's remap; pixels
    that map outside the image are black)."""
    u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height))
    rays = np.stack([(u - cam.K[0, 2]) / cam.K[0, 0], (v - cam.K[1, 2]) / cam.K[1, 1],
                     np.ones_like(u)], axis=-1)  # fmt: skip
    src = project(cam, rays).astype(np.float32)
    out = cv2.remap(
        image, src[..., 0], src[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )
    return np.asarray(out)


def _frame_images(cfg: ExportConfig, rig: dict[str, Any]) -> dict[str, np.ndarray]:
    """The colour images of ``--frame`` of ``--undistort``, one per rig camera (checked)."""
    assert cfg.undistort is not None
    cap = open_capture(cfg.undistort)
    check_rig_matches(cap, rig, str(cfg.rig))
    frames = {f.index: f for f in cap.frames}
    index = cfg.frame if cfg.frame is not None else min(frames, default=-1)
    if index not in frames:
        raise MoreError(f"{cfg.undistort} has no frame {index}")
    lacking = sorted(set(rig["cameras"]) - set(frames[index].cameras))
    if lacking:
        raise MoreError(f"{cfg.undistort}: frame {index} has no image of camera {lacking[0]}")
    return {s: cap.color(s, index) for s in rig["cameras"]}


def export_rig(cfg: ExportConfig) -> dict[str, Any]:
    """Write the model; returns, per camera, its COLMAP model and the fit's largest error."""
    rig_json = read_rig(cfg.rig)
    cams, poses = rig_cameras(rig_json, str(cfg.rig))
    if not cams:
        raise MoreError(f"{cfg.rig}: the rig file holds no cameras")
    if cfg.out.exists() and not cfg.out.is_dir():
        raise MoreError(f"--out {cfg.out} is a file; name a folder")
    kind = folder_kind(cfg.out)
    if kind is not None:  # a COLMAP model goes into a folder of its own
        raise MoreError(f"--out {cfg.out} holds {describe_kind(kind)}; choose another --out")
    held = sorted(f.name for f in cfg.out.glob("*") if f.name in MODEL_FILES)
    if held and not cfg.overwrite:
        raise MoreError(f"--out {cfg.out} already holds a COLMAP model ({held[0]}, ...): choose "
                        "another --out, or pass --overwrite to replace it")  # fmt: skip
    photos = _frame_images(cfg, rig_json) if cfg.undistort is not None else {}
    rec = pycolmap.Reconstruction()
    serials = list(cams)
    fits = {}
    for i, s in enumerate(serials):
        camera, err = colmap_model(cams[s], i + 1, pinhole=bool(photos))
        rec.add_camera(camera)
        fits[s] = {"model": camera.model.name, "fit_error_px": err}
    rig = pycolmap.Rig(rig_id=1)
    sensors = [pycolmap.sensor_t(pycolmap.SensorType.CAMERA, i + 1) for i in range(len(serials))]
    ref_from_world = invert(poses[serials[0]])
    rig.add_ref_sensor(sensors[0])
    for s, sensor in zip(serials[1:], sensors[1:], strict=True):
        rig.add_sensor(sensor, rigid(invert(poses[s]) @ poses[serials[0]]))
    rec.add_rig(rig)
    frame = pycolmap.Frame(frame_id=1, rig_id=1, rig_from_world=rigid(ref_from_world))
    images = []
    for i, s in enumerate(serials):
        im = pycolmap.Image(name=f"{s}.png", camera_id=i + 1, image_id=i + 1)
        im.frame_id = 1
        frame.add_data_id(im.data_id)
        images.append(im)
    rec.add_frame(frame)
    for im in images:
        rec.add_image(im)
    cfg.out.mkdir(parents=True, exist_ok=True)
    # pycolmap writes into a scratch folder (removed after); each file then lands
    # atomically, so no model file is ever half written.
    with tempfile.TemporaryDirectory(dir=cfg.out) as scratch:
        rec.write_text(scratch)
        rec.write_binary(scratch)
        for f in sorted(Path(scratch).iterdir()):
            with atomic_path(cfg.out / f.name) as tmp:
                tmp.write_bytes(f.read_bytes())
    for s, image in photos.items():
        ok, png = cv2.imencode(".png", undistort(cams[s], image)[..., ::-1])
        assert ok
        with atomic_path(cfg.out / "images" / f"{s}.png") as tmp:
            tmp.write_bytes(png.tobytes())
    return fits

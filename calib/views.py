"""Board detections and the filters on them: which views the calibration fits.

Detection runs ``cv2.aruco``'s ChArUco detector (``calib.board``) on every (frame,
camera) image; views seen too obliquely or whose PnP fails are dropped; every N-th
frame is held out of the fit for ``more calib check``.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from more.calib.board import BOARD_NAME, BoardSpec, Detection, Detector, load_spec
from more.calib.poses import try_pnp
from more.core.capture import CameraInfo, Capture
from more.core.errors import MoreError

MIN_VIEWS = 3
"""A camera needs board detections in at least this many fitted frames."""


@dataclass
class Observations:
    """Board detections: ``(frame, serial) -> Detection``."""

    detections: dict[tuple[int, str], Detection] = field(default_factory=dict)

    def frames_of(self, serial: str) -> list[int]:
        return sorted(f for f, s in self.detections if s == serial)


def detect_all(
    cap: Capture, spec: BoardSpec, min_corners: int = 6, workers: int | None = None
) -> Observations:
    """Every image's detection, ``workers`` images at a time (default: one per CPU core;
    threads suffice, as OpenCV releases the GIL while it decodes and detects). Each thread
    has its own detector; the result does not depend on ``workers``."""
    local = threading.local()

    def detect(key: tuple[int, str]) -> Detection | None:
        if not hasattr(local, "det"):
            local.det = Detector(spec, min_corners)
        return local.det.detect(cap.color(key[1], key[0]))

    keys = [(f.index, serial) for f in cap.frames for serial in f.cameras]
    with ThreadPoolExecutor(max_workers=workers or os.cpu_count() or 1) as pool:
        found = list(tqdm(pool.map(detect, keys), total=len(keys), desc="detect the board",
                          unit="image", leave=False, disable=None))  # fmt: skip
    return Observations({k: d for k, d in zip(keys, found, strict=True) if d is not None})


def view_angle_deg(T_cam_board: np.ndarray, spec: BoardSpec) -> float:
    """Angle between the board's normal and the ray from the camera to the board's centre."""
    w, h = spec.size_m
    centre = T_cam_board[:3, :3] @ np.array([w / 2, h / 2, 0.0]) + T_cam_board[:3, 3]
    n = T_cam_board[:3, 2]
    return float(np.degrees(np.arccos(abs(n @ centre) / np.linalg.norm(centre))))


def drop_grazing_views(
    cams: dict[str, CameraInfo], spec: BoardSpec, obs: Observations, max_angle: float
) -> Observations:
    """Keep views whose board faces the camera within ``max_angle`` degrees (corners of a
    board seen nearly edge-on are detected with biases of pixels) and whose PnP solves."""
    kept = {}
    for k, d in obs.detections.items():
        T = try_pnp(cams[k[1]], spec, d)
        if T is not None and view_angle_deg(T, spec) <= max_angle:
            kept[k] = d
    return Observations(kept)


def is_held_out(frame: int, every: int) -> bool:
    return every > 0 and frame % every == every - 1


def require_views(
    serials: list[str], obs: Observations, frames: list[int], max_angle: float
) -> None:
    """Refuse, naming the camera, when one sees the board in fewer than MIN_VIEWS fitted frames."""
    for s in serials:
        n = sum(1 for f in obs.frames_of(s) if f in frames)
        if n < MIN_VIEWS:
            raise MoreError(
                f"camera {s} sees the board in {n} fitted frame(s) (views within "
                f"{max_angle:.0f} deg of face-on); it needs at least {MIN_VIEWS}"
            )


def calibrate_intrinsics(
    cap: Capture, spec: BoardSpec, obs: Observations, serial: str, fit: list[int]
) -> CameraInfo:
    """``serial``'s K and Brown-Conrady distortion (OpenCV, from its factory K) from its
    views of the board in the frames ``fit`` (the held-out frames stay out, so that
    ``more calib check`` holds the intrinsics to frames they never saw). Oblique views
    stay in: a tilted board is what pins the focal length down. Depth keeps its scale."""
    cam = cap.cameras[serial]
    use = set(fit)
    frames = [f for f in obs.frames_of(serial) if f in use]
    if len(frames) < MIN_VIEWS:
        raise MoreError(
            f"camera {serial} sees the board in {len(frames)} fitted frame(s); "
            f"--intrinsics calibrate and refine need at least {MIN_VIEWS}"
        )
    objs = [
        spec.corner_points()[obs.detections[(f, serial)].ids].astype(np.float32) for f in frames
    ]
    imgs = [obs.detections[(f, serial)].corners.astype(np.float32) for f in frames]
    _, K, dist, _, _ = cv2.calibrateCamera(
        objs, imgs, (cam.width, cam.height), cam.K.copy(), np.zeros(5),
        flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3,
    )  # fmt: skip
    return CameraInfo(
        cam.width, cam.height, K, "brown_conrady", dist.reshape(-1)[:5], cam.depth_scale
    )


def corners_by_camera(
    cams: dict[str, CameraInfo], views: list[tuple[str, Detection]]
) -> dict[str, np.ndarray]:
    """Every corner pixel each camera contributed to the fit, ``(P, 2)`` (the report's)."""
    corners: dict[str, list[np.ndarray]] = {s: [] for s in cams}
    for s, d in views:
        corners[s].append(d.corners)
    return {s: np.concatenate(v) if v else np.zeros((0, 2)) for s, v in corners.items()}


def board_mismatch(capture: Path, spec: BoardSpec, flag: str = "--board") -> str | None:
    """A warning when ``capture`` carries its own ``board.yaml`` that differs from ``spec``.

    The fit cannot tell a wrong board from a right one by its reprojection error (a wrong
    ``square_length`` scales the rig and still reprojects well), so the capture's own
    record of its board is compared with the one given.
    """
    path = Path(capture) / BOARD_NAME
    if not path.is_file():
        return None
    try:
        own = load_spec(path)
    except MoreError as exc:
        return f"the capture's {BOARD_NAME} cannot be compared with {flag}: {exc}"
    if own == spec:
        return None
    mine, theirs = own.to_json(), spec.to_json()
    diff = [f"{k} {theirs[k]!r} (capture: {mine[k]!r})" for k in mine if mine[k] != theirs[k]]
    return (
        f"{flag} differs from the capture's own {path}: {', '.join(diff)}; "
        "check which board was really in view"
    )


def displace_corners(
    views: list[tuple[tuple[int, str], Detection]],
    fraction: float,
    px: tuple[float, float],
    rng: np.random.Generator,
) -> tuple[list[tuple[tuple[int, str], Detection]], np.ndarray]:
    """Outliers for benches and tests: ``fraction`` of the corners moved by ``px[0]`` to
    ``px[1]`` pixels in random directions; returns the views and the moved corners' mask."""
    out, moved = [], []
    for k, d in views:
        hit = rng.random(len(d.ids)) < fraction
        step = rng.uniform(px[0], px[1], hit.sum())[:, None]
        angle = rng.uniform(0, 2 * np.pi, hit.sum())
        corners = d.corners.copy()
        corners[hit] += step * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        out.append((k, d._replace(corners=corners)))
        moved.append(hit)
    return out, np.concatenate(moved) if moved else np.zeros(0, bool)


def partial_views(
    views: list[tuple[tuple[int, str], Detection]], serials: list[str]
) -> list[tuple[tuple[int, str], Detection]]:
    """For benches and tests: the views cut so that no frame is seen by all cameras and the
    last one sees 3 frames. Camera i of the first m sees the frames in the window
    [i, i + 2) / (m + 1) of the frames' order (neighbours overlap, no frame is in every
    window); the last camera keeps 3 of its frames, spread out, among those that not all
    the others see (none, when it has fewer than 3 of those)."""
    frames = sorted({f for (f, _), _ in views})
    m = len(serials) - 1
    pos = {f: i / len(frames) for i, f in enumerate(frames)}

    def sees(i: int, f: int) -> bool:
        return i / (m + 1) <= pos[f] < (i + 2) / (m + 1)

    last = serials[-1]
    mine = [f for (f, s), _ in views if s == last and not all(sees(i, f) for i in range(m))]
    keep = {mine[int(k)] for k in np.linspace(0, len(mine) - 1, 3)} if len(mine) >= 3 else set()
    return [((f, s), d) for (f, s), d in views
            if (s == last and f in keep) or (s != last and sees(serials.index(s), f))]  # fmt: skip

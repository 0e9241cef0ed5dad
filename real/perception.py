"""Real perception for the driver: a frame set -> the object's tracked cloud.

Data flow per call of :meth:`Perception.observe`::

    FrameSet -> segmenter masks (every view) -> calib.fusion.fuse (back-project, merge,
    workspace crop, outlier removal, FPS to N points) -> calib.fusion.Track (point i
    stays one material point) -> (N, 3) float32, world frame of rig.json

The cloud is *not* centred here: centring by the object mean happens once, in the
model's input (:func:`more.core.geometry.object_centre`, which the gate below uses
too). A lost object raises :class:`~more.plan.driver.PerceptionLost` with the reason:
no mask in any view, too few points, or a jump of the object's centre beyond
``jump_gate_m`` between two observations.

``more real fuse CAP --rig rig.json --out clouds.h5`` runs the same per frame of a
capture folder whose masks ``more real segment`` wrote.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from more.calib.fusion import FuseOptions, Track, fuse
from more.core.capture import CameraInfo
from more.core.errors import MoreError
from more.core.geometry import object_centre
from more.plan.driver import PerceptionLost
from more.real.realsense import FrameSet
from more.real.segment import DEFAULT_WORKSPACE, NoObject, Segmenter, View, views_for


@dataclass(frozen=True)
class PerceptionOptions:
    points: int = 512
    """Points per cloud (FPS), as the model expects."""
    workspace: tuple[float, float, float, float, float, float] = DEFAULT_WORKSPACE
    """Fusion crop box, world frame (xmin, xmax, ymin, ymax, zmin, zmax), metres."""
    jump_gate_m: float = 0.05
    """The object's centre may move at most this far between two observations (at 20 Hz,
    1 m/s); farther is a lost track (a wrong object, or a bad mask)."""
    erode: int = 1
    """Pixels eroded off each mask edge before back-projection."""
    follow: bool = False
    """Put the segmenter's seed (the geometric one's) on the object's last centre: the
    tool beside the object is then never as near the seed as the object (from the
    workspace's centre the two can be, and the segmenter refuses to guess). What the
    driver does during an episode."""

    def __post_init__(self) -> None:
        if self.points < 16:
            raise MoreError("points must be >= 16")
        if self.jump_gate_m <= 0:
            raise MoreError("jump_gate_m must be positive")


@dataclass
class StageTimes:
    """Seconds spent in each stage of the last observation."""

    segment: float = 0.0
    fuse: float = 0.0
    track: float = 0.0


@dataclass
class Perception:
    """Masks -> fusion -> tracking against one calibrated rig.

    ``rig`` is a parsed rig.json (:func:`more.calib.rig.read_rig`) or its path.
    """

    rig: Mapping[str, Any] | Path | str
    segmenter: Segmenter
    options: PerceptionOptions = field(default_factory=PerceptionOptions)

    def __post_init__(self) -> None:
        from more.calib.rig import read_rig

        rig = read_rig(self.rig) if isinstance(self.rig, (str, Path)) else dict(self.rig)
        self._where = str(self.rig) if isinstance(self.rig, (str, Path)) else "rig"
        self._cams, self._poses = views_for(rig, list(rig["cameras"]), self._where)
        self._fuse = FuseOptions(
            points=self.options.points, workspace=self.options.workspace, erode=self.options.erode
        )
        self._track: Track | None = None
        self.times = StageTimes()

    def reset(self) -> None:
        """Forget the track (a new episode, or after PerceptionLost)."""
        self._track = None

    def views(self, frameset: FrameSet) -> dict[str, View]:
        unknown = [s for s in frameset.frames if s not in self._cams]
        if unknown:
            raise MoreError(
                f"camera {unknown[0]} is not in {self._where} (it has "
                f"{', '.join(sorted(self._cams))}): a rig file from another rig"
            )
        return {
            s: View(self._cams[s], self._poses[s], f.colour, f.depth)
            for s, f in frameset.frames.items()
        }

    def observe(self, frameset: FrameSet) -> np.ndarray:
        """``(N, 3)`` float32 object points, world frame, point i tracked across calls."""
        views = self.views(frameset)
        t0 = time.perf_counter()
        seg: Any = self.segmenter
        if self.options.follow and self._track is not None and hasattr(seg, "opts"):
            centre = tuple(float(v) for v in self._track.points.mean(axis=0))
            seg.opts = dataclasses.replace(seg.opts, seed=centre)
        try:
            masks = self.segmenter.masks(views)
        except NoObject as exc:
            raise PerceptionLost(f"no object mask in any view: {exc}") from None
        t1 = time.perf_counter()
        if not any(m.any() for m in masks.values()):
            raise PerceptionLost(f"no object mask in any of the {len(views)} view(s)")
        cloud = fuse_masked(views, masks, self._fuse)
        t2 = time.perf_counter()
        track = Track.start(cloud) if self._track is None else self._track.follow(cloud)
        if self._track is not None:
            jump = _jump(self._track.points, track.points)
            if jump > self.options.jump_gate_m:
                raise PerceptionLost(
                    f"the object's centre jumped {jump * 100:.1f} cm in one observation "
                    f"(gate {self.options.jump_gate_m * 100:.1f} cm)"
                )
        t3 = time.perf_counter()
        self._track = track
        self.times = StageTimes(t1 - t0, t2 - t1, t3 - t2)
        return track.points


def _jump(before: np.ndarray, after: np.ndarray) -> float:
    """How far the object's centre moved, metres."""
    return float(np.linalg.norm(object_centre(after)[0] - object_centre(before)[0]))


CROP_GRID_PX = 32
"""Crop boxes snap outwards to this grid, so a slowly moving object keeps its box and
the fusion's per-camera ray cache keeps hitting."""


def crop_to_mask(
    v: View, mask: np.ndarray, erode: int
) -> tuple[CameraInfo, np.ndarray, np.ndarray, np.ndarray]:
    """``(camera, T_world_cam, depth, mask)`` cut to the mask's box (plus the erosion
    margin), with the principal point moved by the crop: the same pixels, the same rays."""
    rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    cam, g, pad = v.camera, CROP_GRID_PX, erode + 1
    r0, c0 = max(0, (rows[0] - pad) // g * g), max(0, (cols[0] - pad) // g * g)
    r1 = min(cam.height, -(-(rows[-1] + 1 + pad) // g) * g)
    c1 = min(cam.width, -(-(cols[-1] + 1 + pad) // g) * g)
    K = cam.K.copy()
    K[0, 2] -= c0
    K[1, 2] -= r0
    crop = CameraInfo(int(c1 - c0), int(r1 - r0), K, cam.dist_model, cam.dist, cam.depth_scale)
    return crop, v.T_world_cam, v.depth[r0:r1, c0:c1], mask[r0:r1, c0:c1]


def fuse_masked(
    views: Mapping[str, View], masks: Mapping[str, np.ndarray], opts: FuseOptions
) -> np.ndarray:
    """Fused (N, 3) float32 world points of the masked views; PerceptionLost if too few.

    Each view is cropped to its mask's box first (:func:`crop_to_mask`), so fusion
    back-projects a few thousand pixels rather than the whole image; the result is the
    same, since every pixel outside the box is outside the mask.
    """
    parts = [crop_to_mask(v, masks[s], opts.erode) for s, v in views.items() if masks[s].any()]
    try:
        return fuse(parts, opts).points
    except MoreError as exc:
        raise PerceptionLost(f"too few object points: {exc}") from None


@dataclass
class FuseCaptureResult:
    frames: int
    points: int


def fuse_capture_frames(capture: Path, rig_path: Path, out: Path, points: int = 512,
                        progress: bool = True) -> FuseCaptureResult:  # fmt: skip
    """Per frame of a segmented capture: fuse its masks, FPS, track; write an HDF5 file.

    ``out`` (HDF5, written atomically), world frame of rig.json, metres:

    - ``points (T, N, 3)`` float32, tracked: point i of a track is one material point;
    - ``fused (T, N, 3)`` float32, each frame's own fused and FPS-sampled cloud;
    - ``track_start (T,)`` bool: a track starts here (the first frame, or the object's
      centre jumped beyond the perception gate, as between unrelated scenes);
    - ``frames (T,)`` the capture frame indices; ``ids (N,)`` the point ids.
    """
    import h5py
    from tqdm import tqdm

    from more.calib.rig import check_rig_matches, read_rig
    from more.core.capture import open_capture
    from more.core.io import atomic_path

    cap = open_capture(capture)
    rig = read_rig(rig_path)
    check_rig_matches(cap, rig, str(rig_path))
    cams, poses = views_for(rig, cap.serials, str(rig_path))
    opts = PerceptionOptions(points=points)
    fuse_opts = FuseOptions(points=points, workspace=opts.workspace, erode=opts.erode)
    clouds: list[np.ndarray] = []
    fused: list[np.ndarray] = []
    starts: list[bool] = []
    track: Track | None = None
    indices = []
    for rec in tqdm(cap.frames, desc="fuse", unit="frame", disable=not progress):
        views = {
            s: View(cams[s], poses[s], cap.color(s, rec.index), cap.depth(s, rec.index))
            for s in rec.cameras
        }
        masks = {}
        for s in rec.cameras:
            m = cap.mask(s, rec.index)
            if m is None:
                raise MoreError(
                    f"{capture}: frame {rec.index}, camera {s} has no mask; run "
                    "`more real segment` first"
                )
            masks[s] = m > 0
        try:
            cloud = fuse_masked(views, masks, fuse_opts)
        except PerceptionLost as exc:
            raise MoreError(f"{capture}: frame {rec.index}: {exc}") from None
        if track is None:
            track, start = Track.start(cloud), True
        else:
            nxt = track.follow(cloud)
            # another object, or a lost track: a new track starts here
            start = _jump(track.points, nxt.points) > opts.jump_gate_m
            track = Track.start(cloud) if start else nxt
        starts.append(start)
        clouds.append(track.points)
        fused.append(cloud)
        indices.append(rec.index)
    with atomic_path(Path(out)) as tmp:
        with h5py.File(tmp, "w") as f:
            f["points"] = np.stack(clouds).astype(np.float32)
            f["fused"] = np.stack(fused).astype(np.float32)
            f["track_start"] = np.asarray(starts, bool)
            f["frames"] = np.asarray(indices, np.int64)
            f["ids"] = np.arange(points, dtype=np.int64)
            f.attrs["frame"] = str(rig.get("world", "world"))
            f.attrs["units"] = "m"
    return FuseCaptureResult(len(clouds), points)

"""Fuse masked RGB-D views into one object cloud: ``more fuse``.

Per camera: back-project the depth pixels inside the object's mask through the
camera's model (vectorised numpy; the rays of a camera are computed once and
cached), move them into the world by ``T_world_cam``, merge; crop to an optional
workspace box; remove statistical outliers (Open3D); optionally refine each
view onto the others by point-to-point ICP (Open3D); farthest-point-sample to
N points (Open3D); optionally centre. :func:`fuse` is what the real driver calls
on live frames.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import numpy as np
import open3d as o3d
import tyro
from scipy.spatial import cKDTree

from more.core.camera import pixel_rays
from more.core.capture import CameraInfo, CameraKey, open_capture
from more.core.errors import MoreError
from more.core.geometry import transform_points_np
from more.core.io import atomic_path


@dataclass(frozen=True)
class FuseOptions:
    points: int = 512
    """Points in the fused cloud (farthest-point sampled)."""
    workspace: tuple[float, float, float, float, float, float] | None = None
    """Crop box (xmin, xmax, ymin, ymax, zmin, zmax) in the world frame, metres."""
    outlier_neighbours: int = 20
    """Statistical outlier removal: neighbours per point."""
    outlier_std: float = 2.0
    """Statistical outlier removal: standard deviations beyond which a point goes."""
    icp: bool = False
    """Refine each camera's points onto the others' (point-to-point ICP, 5 mm gate)."""
    centre: bool = False
    """Subtract the fused cloud's mean (the cloud's centroid is reported either way)."""
    max_depth: float = 3.0
    """Depth beyond this many metres is ignored."""
    erode: int = 1
    """Pixels eroded off each mask edge, where depth mixes object and background."""

    def __post_init__(self) -> None:
        if self.points < 1 or self.outlier_neighbours < 1 or self.erode < 0:
            raise MoreError("--points and --outlier-neighbours must be >= 1, --erode >= 0")
        if not (self.outlier_std > 0 and self.max_depth > 0):
            raise MoreError("--outlier-std and --max-depth must be positive")
        if self.workspace is not None:
            box_bounds(self.workspace, "--workspace")


class Fused(NamedTuple):
    points: np.ndarray  # (N, 3) float32, world frame (centred if asked)
    centroid: np.ndarray  # (3,) float64, world frame
    raw_points: int  # back-projected points before filtering


@functools.lru_cache(maxsize=16)
def _rays(cam_key: CameraKey) -> np.ndarray:
    cam = CameraInfo.from_model_key(cam_key)
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    return pixel_rays(cam, np.stack([u, v], axis=-1).astype(np.float64)).astype(np.float32)


def camera_rays(cam: CameraInfo) -> np.ndarray:
    """(H, W, 3) float32 pixel rays with z = 1, cached per camera model."""
    return _rays(cam.model_key())


def _erode(mask: np.ndarray, px: int) -> np.ndarray:
    if px <= 0:
        return mask
    import cv2

    kernel = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    return cv2.erode(mask.astype(np.uint8), kernel).astype(bool)


def ray_points(rays: np.ndarray, z: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """``rays[sel] * z[sel, None]``, the camera-frame points of the selected pixels.

    ``np.compress`` on the flattened arrays gives the same values several times faster
    than boolean indexing of the (H, W, 3) ray image, which was much of the fusion's
    and the segmenter's back-projection time."""
    flat = sel.ravel()
    return np.compress(flat, rays.reshape(-1, 3), axis=0) * np.compress(flat, z.ravel())[:, None]


def box_bounds(
    workspace: tuple[float, float, float, float, float, float], where: str
) -> tuple[np.ndarray, np.ndarray]:
    """The lower and upper corners ``(3,)`` of a box given as (xmin, xmax, ymin, ymax,
    zmin, zmax), metres; a box whose min is not below its max on every axis is refused."""
    x0, x1, y0, y1, z0, z1 = workspace
    if not (x0 < x1 and y0 < y1 and z0 < z1):
        raise MoreError(f"{where} {workspace}: each min must be below its max")
    return np.array([x0, y0, z0]), np.array([x1, y1, z1])


def inside_box(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Which rows of ``p (P, 3)`` lie in the box [lo, hi] (bounds included): one axis at
    a time, without the (P, 3) temporaries of ``np.all((p >= lo) & (p <= hi), axis=1)``."""
    keep = (p[:, 0] >= lo[0]) & (p[:, 0] <= hi[0])
    for a in (1, 2):
        keep &= (p[:, a] >= lo[a]) & (p[:, a] <= hi[a])
    return keep


def back_project(
    cam: CameraInfo, T_world_cam: np.ndarray, depth: np.ndarray, mask: np.ndarray, opts: FuseOptions
) -> np.ndarray:
    """World points ``(P, 3)`` float64 of the valid depth pixels inside ``mask``."""
    if depth.shape != (cam.height, cam.width) or mask.shape != depth.shape:
        raise MoreError(
            f"depth {depth.shape[::-1]} / mask {mask.shape[::-1]} do not match the camera's "
            f"{cam.width}x{cam.height}"
        )
    z = depth.astype(np.float32) * np.float32(cam.depth_scale)
    sel = _erode(mask, opts.erode) & (z > 0) & (z < opts.max_depth)
    pts = ray_points(camera_rays(cam), z, sel)
    return transform_points_np(T_world_cam, pts.astype(np.float64))


def fuse(
    views: list[tuple[CameraInfo, np.ndarray, np.ndarray, np.ndarray]], opts: FuseOptions
) -> Fused:
    """``views``: (camera, T_world_cam, depth uint16, boolean mask) per camera."""
    parts = [back_project(cam, T, d, m, opts) for cam, T, d, m in views]
    raw = sum(len(p) for p in parts)
    if opts.workspace is not None:
        lo, hi = box_bounds(opts.workspace, "--workspace")
        parts = [p[inside_box(p, lo, hi)] for p in parts]
    if opts.icp and len(parts) > 1:
        parts = _icp_refine(parts)
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    if len(pts) < opts.points:
        raise MoreError(
            f"only {len(pts)} object points from {len(views)} view(s); need {opts.points} "
            "(is the object masked and in range?)"
        )
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc, _ = pc.remove_statistical_outlier(opts.outlier_neighbours, opts.outlier_std)
    if len(pc.points) < opts.points:
        raise MoreError(f"only {len(pc.points)} points left after outlier removal")
    pc = pc.farthest_point_down_sample(opts.points)
    out = np.asarray(pc.points)
    centroid = out.mean(axis=0)
    if opts.centre:
        out = out - centroid
    return Fused(out.astype(np.float32), centroid, raw)


def _icp_refine(parts: list[np.ndarray]) -> list[np.ndarray]:
    out = list(parts)
    for i in range(len(out)):
        rest = np.concatenate([p for j, p in enumerate(out) if j != i])
        if len(out[i]) < 10 or len(rest) < 10:
            continue
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(out[i]))
        dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rest))
        reg = o3d.pipelines.registration.registration_icp(
            src, dst, 0.005, np.eye(4),
            o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        )  # fmt: skip
        T = np.asarray(reg.transformation)
        out[i] = transform_points_np(T, out[i])
    return out


def write_ply(path: Path, points: np.ndarray) -> None:
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    with atomic_path(path) as tmp:
        # Open3D picks the format from the extension, so the temporary keeps ".ply".
        tmp_ply = tmp.with_name(tmp.name + ".ply")
        if not o3d.io.write_point_cloud(tmp_ply, pc, write_ascii=False):
            raise MoreError(f"{path}: could not write the point cloud")
        tmp_ply.replace(tmp)


@dataclass
class FuseConfig:
    """``more fuse``: one object's masked views of one frame -> an N-point cloud (.ply)."""

    capture: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="CAPTURE")]
    rig: Path
    frame: int
    object: str
    """The object's mask label: a number, or a name from ground_truth.json (obj1, ...)."""
    out: Path
    """The fused cloud (.ply)."""
    fuse: Annotated[FuseOptions, tyro.conf.OmitArgPrefixes] = FuseOptions()
    """How the views are fused."""

    def __post_init__(self) -> None:
        if self.frame < 0:
            raise MoreError(f"--frame {self.frame}: frame indices start at 0")
        if self.object.isdigit() and int(self.object) == 0:  # the masks' label of the rest
            raise MoreError("--object 0 is the background's label; objects are 1, 2, ...")
        if Path(self.out).suffix.lower() != ".ply":
            raise MoreError(f"--out {self.out}: the fused cloud is written as .ply")


def object_label(capture_truth: dict[str, Any] | None, frame: int, name: str) -> int:
    if name.isdigit():
        return int(name)
    objs = ((capture_truth or {}).get("objects") or {}).get("frames", {}).get(str(frame), {})
    if name not in objs:
        known = ", ".join(sorted(objs)) or "none"
        raise MoreError(f"no object {name!r} in frame {frame} (objects: {known})")
    return int(objs[name]["label"])


def fuse_capture(cfg: FuseConfig) -> Fused:
    from more.calib.rig import check_rig_matches, read_rig, rig_cameras

    rig = read_rig(cfg.rig)  # the small file first: a bad one is named before the capture
    cap = open_capture(cfg.capture)
    check_rig_matches(cap, rig, str(cfg.rig))
    cams, poses = rig_cameras(rig, str(cfg.rig))
    rec = next((f for f in cap.frames if f.index == cfg.frame), None)
    if rec is None:
        raise MoreError(f"{cfg.capture}: no frame {cfg.frame}")
    label = object_label(cap.ground_truth(), cfg.frame, cfg.object)
    views = []
    for s in rec.cameras:
        mask = cap.mask(s, cfg.frame)
        if mask is None:
            raise MoreError(f"{cfg.capture}: frame {cfg.frame}, camera {s} has no mask image")
        views.append((cams[s], poses[s], cap.depth(s, cfg.frame), mask == label))
    fused = fuse(views, cfg.fuse)
    write_ply(cfg.out, fused.points)
    return fused


TRACK_GATE_M = 0.02
"""ICP correspondences farther apart than this are ignored when tracking."""
TRACK_SMOOTH_K = 16


TRACK_REANCHOR_M = 0.002
"""Where a point's non-rigid remainder is longer than this, the excess joins the track's
shape (see :class:`Track`); below it the remainder is sampling noise as often as not."""


def register(previous: np.ndarray, cloud: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One step of tracking: ``previous (N, 3)`` onto a new fused ``cloud``.

    Fused clouds are re-sampled every frame (FPS), so point i of one frame is not point
    i of the next; the world model needs it to be. This registers ``previous`` to the
    new cloud by point-to-point ICP (Open3D) and measures the non-rigid remainder: each
    point's offset to its nearest new point, averaged over its ``TRACK_SMOOTH_K``
    neighbours (so sampling noise averages out and a deforming object is followed).
    Returns float64 ``(ICP transform (4, 4), remainder (N, 3))``.
    """
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(previous.astype(np.float64)))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.astype(np.float64)))
    init = np.eye(4)
    init[:3, 3] = cloud.mean(axis=0) - previous.mean(axis=0)
    reg = o3d.pipelines.registration.registration_icp(
        src, dst, TRACK_GATE_M, init,
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50),
    )  # fmt: skip
    T = np.asarray(reg.transformation)
    moved = transform_points_np(T, previous.astype(np.float64))
    # Bulk kNN through scipy's cKDTree: Open3D's KDTreeFlann answers one query per Python
    # call (two loops over N points were most of this function's time); both are exact
    # kNN, so the neighbours are the same ones (up to the order of exact ties).
    new = np.asarray(cloud, dtype=np.float64)
    _, nearest = cKDTree(new).query(moved, k=1)
    offset = new[nearest] - moved
    k = min(TRACK_SMOOTH_K, len(moved))
    _, idx = cKDTree(moved).query(moved, k=k)
    return T, offset[idx.reshape(len(moved), k)].mean(axis=1)


def shrink(v: np.ndarray, length: float) -> np.ndarray:
    """Each row of ``v (N, 3)`` shortened by ``length`` (rows shorter than it become 0)."""
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return v * np.clip(1.0 - length / np.maximum(norm, 1e-300), 0.0, None)


@dataclass(frozen=True, eq=False)
class Track:
    """The object's points followed across fused clouds: point i of every frame is one
    material point.

    ``shape`` is the first cloud, carried by ``pose``; each new cloud moves the pose by
    ICP from the carried shape (:func:`register`), and the frame's points are the carried
    shape plus that frame's remainder. Registering frame to frame instead (each frame's
    points, remainder included, the next one's start) keeps every frame's sampling noise
    in the points for good, a random walk: on the demo's rendered rig (2 probes and 2 MPC
    steps, 29-45 frames) the tracked points were 3.4 and 4.5 mm from the true ones on
    average for a pushed box, 6.5 and 3.2 mm for a pushed teddy and 5.7 mm for a grasped
    toy, against 1.4, 1.7, 2.8, 1.6 and 5.4 mm carried from the shape. Where a frame's
    remainder exceeds ``TRACK_REANCHOR_M``, the excess joins the shape, so a dent or a
    bend carries on into later frames; a one-frame bump leaves at most that much of
    itself in the shape, which the next frames' remainders cancel in the points.
    ``tests/calib/test_track.py`` has the analytic cases.

    :meth:`follow` returns the next track and leaves this one as it was, so a caller can
    check the next one (a jump) before keeping it.
    """

    shape: np.ndarray
    """``(N, 3)`` float64: the object's points in the first cloud's pose."""
    pose: np.ndarray
    """``(4, 4)``: the shape's rigid motion from the first cloud to now."""
    points: np.ndarray
    """``(N, 3)`` float32: this frame's tracked points."""

    @classmethod
    def start(cls, cloud: np.ndarray) -> Track:
        """A track whose first frame is ``cloud``."""
        return cls(cloud.astype(np.float64), np.eye(4), cloud.astype(np.float32))

    def follow(self, cloud: np.ndarray) -> Track:
        """This track carried onto the next fused ``cloud``."""
        delta, remainder = register(transform_points_np(self.pose, self.shape), cloud)
        pose = delta @ self.pose
        rigid = transform_points_np(pose, self.shape)
        kept = shrink(remainder, TRACK_REANCHOR_M)
        shape = self.shape
        if kept.any():
            shape = transform_points_np(np.linalg.inv(pose), rigid + kept)
        return Track(shape, pose, (rigid + remainder).astype(np.float32))

"""The object's mask in every view: ``more real segment``.

One interface, :class:`Segmenter`: ``masks(views) -> {serial: bool (H, W)}``, raising
:class:`NoObject` or :class:`SeveralObjects`. Segmenters are found by name in
:data:`SEGMENTERS` (``"module:factory"``, imported on first use), so an extra
segmenter is one file plus its line there.

The default, :class:`GeometricSegmenter`, needs no weights:

1. back-project every view's depth into the world frame of ``rig.json``
   (:func:`more.calib.fusion.back_project`), every ``stride``-th pixel;
2. crop to the workspace box (world frame, metres);
3. remove the table: the largest plane (Open3D RANSAC) and everything below it;
4. cluster the rest (Open3D DBSCAN) on a voxel grid;
5. pick the object: the cluster nearest the seed point (default: the workspace
   centre on the table). Two clusters about as near (within ``ambiguity``) are
   several objects, and refused;
6. project it back into each view: the pixels whose 3D point lies within ``radius``
   of the cluster, then depth-edge cleanup (pixels on a depth step are dropped) and
   a small closing that fills sensor holes inside the silhouette.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import cv2
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from more.calib.fusion import FuseOptions, box_bounds, camera_rays, inside_box, ray_points
from more.core.capture import CameraInfo
from more.core.errors import MoreError
from more.core.geometry import transform_points_np
from more.plan.driver import Limits

_LIMITS = Limits()
DEFAULT_WORKSPACE = (
    _LIMITS.workspace_min[0], _LIMITS.workspace_max[0],
    _LIMITS.workspace_min[1], _LIMITS.workspace_max[1],
    -0.02, _LIMITS.workspace_max[2],
)  # fmt: skip
"""The executor's tool workspace (plan.driver.Limits), reaching 2 cm below the table top
so the table is in the crop and RANSAC can find it."""


PLANE_SAMPLE = 6000
"""Points the table's RANSAC plane fit sees (a random subsample of the workspace crop)."""


class View(NamedTuple):
    """One camera's aligned frame and where the camera is."""

    camera: CameraInfo
    T_world_cam: np.ndarray
    """(4, 4), camera frame -> world frame of rig.json."""
    colour: np.ndarray
    """(H, W, 3) uint8 RGB."""
    depth: np.ndarray
    """(H, W) uint16 in depth units, aligned to colour."""


class NoObject(MoreError):
    """No object in the workspace (or in any view)."""


class SeveralObjects(MoreError):
    """More than one object could be the one meant."""


class Segmenter(Protocol):
    name: str

    def masks(self, views: Mapping[str, View]) -> dict[str, np.ndarray]:
        """``{serial: bool (H, W)}`` of the one object; a view that does not see it gets an
        all-False mask. Raises NoObject / SeveralObjects."""
        ...


@dataclass(frozen=True)
class GeometricOptions:
    workspace: tuple[float, float, float, float, float, float] = DEFAULT_WORKSPACE
    """Crop box (xmin, xmax, ymin, ymax, zmin, zmax), world frame, metres."""
    seed: tuple[float, float, float] | None = None
    """Pick the cluster nearest this world point; None: the workspace centre on the table."""
    stride: int = 3
    """Back-project every stride-th pixel (rows and columns) for the 3D steps."""
    voxel: float = 0.004
    plane_distance: float = 0.006
    """RANSAC inlier distance to the table plane, metres (above it: object)."""
    cluster_eps: float = 0.012
    min_cluster_points: int = 30
    ambiguity: float = 0.02
    """Two clusters whose distances to the seed differ by less than this: several objects."""
    radius: float = 0.008
    """A pixel belongs to the object when its 3D point is this close to the cluster."""
    edge_step: float = 0.01
    """Depth-edge cleanup: drop pixels next to a depth step larger than this, metres."""
    max_depth: float = 3.0

    def __post_init__(self) -> None:
        box_bounds(self.workspace, "workspace")
        if self.stride < 1 or self.voxel <= 0 or self.radius <= 0 or self.cluster_eps <= 0:
            raise MoreError("stride, voxel, radius and cluster eps must be positive")


_RAYS: dict[tuple[int, int, bytes, str, bytes, int], np.ndarray] = {}


def _rays(cam: CameraInfo, stride: int = 1) -> np.ndarray:
    """The camera's full-image rays (every ``stride``-th row and column, contiguous, so
    the strided 3D steps index a compact array), kept here for the rig's few cameras
    (the fusion's small cache also holds cropped cameras, which would push these out)."""
    w, h, k, model, dist = cam.model_key()
    key = (w, h, k, model, dist, stride)
    if key not in _RAYS:
        if len(_RAYS) >= 32:
            _RAYS.clear()
        _RAYS[key] = np.ascontiguousarray(camera_rays(cam)[::stride, ::stride])
    return _RAYS[key]


def _world_points(v: View, stride: int, max_depth: float) -> np.ndarray:
    """World points (P, 3) float32 of the valid depth pixels on the stride grid."""
    d = v.depth[::stride, ::stride].astype(np.float32) * np.float32(v.camera.depth_scale)
    sel = (d > 0) & (d < max_depth)
    pts = ray_points(_rays(v.camera, stride), d, sel)
    T = v.T_world_cam.astype(np.float32)  # float32 is ample for a crop and a clustering
    return transform_points_np(T, pts)


class GeometricSegmenter:
    """Workspace crop, RANSAC table removal, DBSCAN, nearest cluster, back into each view."""

    name = "geometric"

    def __init__(self, options: GeometricOptions | None = None) -> None:
        self.opts = options or GeometricOptions()

    def object_points(self, views: Mapping[str, View]) -> tuple[np.ndarray, np.ndarray]:
        """The chosen object's points (K, 3), world frame (voxel centres), and the table
        plane ``(a, b, c, d)`` (normal up; height = p @ (a, b, c) + d)."""
        o = self.opts
        lo, hi = box_bounds(o.workspace, "workspace")
        parts = []
        for v in views.values():
            p = _world_points(v, o.stride, o.max_depth)
            parts.append(p[inside_box(p, lo, hi)])
        pts = np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)
        if len(pts) < o.min_cluster_points:
            raise NoObject(f"no surface inside the workspace {o.workspace} in any view")
        # The table plane from a fixed random subsample (RANSAC needs no more), then the
        # points above it, voxelised: the few thousand left are what DBSCAN clusters.
        rng = np.random.default_rng(0)
        sample = pts[rng.integers(0, len(pts), min(len(pts), PLANE_SAMPLE))].astype(np.float64)
        plane = np.array([0.0, 0.0, 1.0, -lo[2]])  # no table found: the crop's floor
        if len(sample) >= 3:
            pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sample))
            n = np.asarray(pc.segment_plane(o.plane_distance, 3, 200)[0])
            if n[2] < 0:  # the table's normal points up (+z of the world), towards the object
                n = -n
            if n[2] > 0.8:  # a table, not a box's side
                plane = n
        above = pts[pts @ plane[:3].astype(np.float32) + plane[3] > o.plane_distance]
        if len(above) < o.min_cluster_points:
            raise NoObject("nothing stands on the table inside the workspace")
        voxels = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(above)).voxel_down_sample(
            o.voxel
        )
        above = np.asarray(voxels.points)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(above))
        labels = np.asarray(cloud.cluster_dbscan(o.cluster_eps, 4))
        clusters = [above[labels == k] for k in range(labels.max() + 1)]
        clusters = [c for c in clusters if len(c) >= o.min_cluster_points]
        if not clusters:
            raise NoObject("no cluster large enough for an object above the table")
        table_centre = np.array([*((lo[:2] + hi[:2]) / 2), 0.0])
        seed = np.array(o.seed) if o.seed is not None else table_centre
        dist = np.array([np.linalg.norm(c - seed, axis=1).min() for c in clusters])
        order = np.argsort(dist)
        if len(order) > 1 and dist[order[1]] - dist[order[0]] < o.ambiguity:
            raise SeveralObjects(
                f"{len(clusters)} objects, two of them about as near the seed "
                f"{np.round(seed, 3).tolist()} ({dist[order[0]]:.3f} and {dist[order[1]]:.3f} m): "
                "give a seed point near the one meant"
            )
        return clusters[int(order[0])], plane

    def masks(self, views: Mapping[str, View]) -> dict[str, np.ndarray]:
        obj, plane = self.object_points(views)
        tree = cKDTree(obj)
        return {s: self._view_mask(v, obj, tree, plane) for s, v in views.items()}

    def _view_mask(self, v: View, obj: np.ndarray, tree: Any, plane: np.ndarray) -> np.ndarray:
        o = self.opts
        mask = np.zeros(v.depth.shape, bool)
        roi = _roi(v, obj, o.radius)
        if roi is None:
            return mask
        r0, r1, c0, c1 = roi
        depth = v.depth[r0:r1, c0:c1]
        z = depth.astype(np.float32) * np.float32(v.camera.depth_scale)
        sel = (z > 0) & (z < o.max_depth)
        pts = ray_points(_rays(v.camera)[r0:r1, c0:c1], z, sel)
        T = v.T_world_cam
        world = transform_points_np(T, pts.astype(np.float64))
        # Only pixels above the table and inside the object's box grown by the radius can
        # be within the radius of the object; the tree is asked about those alone.
        keep = world @ plane[:3] + plane[3] > o.plane_distance / 2
        keep &= inside_box(world, obj.min(axis=0) - o.radius, obj.max(axis=0) + o.radius)
        near, _ = tree.query(world[keep], distance_upper_bound=o.radius)
        keep[keep] = np.isfinite(near)
        sub = np.zeros(z.shape, bool)
        sub[sel] = keep
        # Depth-edge cleanup: a pixel on the far side of a depth step is background or a
        # mixed (flying) pixel, not the object's silhouette, which is the near side.
        kernel = np.ones((3, 3), np.uint8)
        zmin = cv2.erode(np.where(z > 0, z, np.float32(1e3)), kernel)
        sub &= ~(z - zmin > o.edge_step)
        sub = cv2.morphologyEx(sub.astype(np.uint8), cv2.MORPH_CLOSE, kernel).astype(bool)
        mask[r0:r1, c0:c1] = sub
        return mask


def _roi(v: View, obj: np.ndarray, margin: float) -> tuple[int, int, int, int] | None:
    """Pixel rows and columns (r0, r1, c0, c1) where the object's box shows in a view."""
    from more.core.camera import project

    lo, hi = obj.min(axis=0) - margin, obj.max(axis=0) + margin
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])  # fmt: skip
    T_cam_world = np.linalg.inv(v.T_world_cam)
    cam_pts = transform_points_np(T_cam_world, corners)
    if (cam_pts[:, 2] <= 0.01).any():
        return None
    uv = project(v.camera, cam_pts)
    pad = 4
    c0, r0 = np.floor(uv.min(axis=0)).astype(int) - pad
    c1, r1 = np.ceil(uv.max(axis=0)).astype(int) + pad
    c0, r0 = max(c0, 0), max(r0, 0)
    c1, r1 = min(c1, v.camera.width), min(r1, v.camera.height)
    return None if c0 >= c1 or r0 >= r1 else (int(r0), int(r1), int(c0), int(c1))


SEGMENTERS: dict[str, str] = {
    "geometric": "more.real.segment:GeometricSegmenter",
    "sam3": "more.real.segment_sam3:Sam3Segmenter",
}
"""Segmenter name -> ``module:factory``; the factory takes keyword options."""


def check_segmenter(name: str) -> str:
    """``name`` if it names a segmenter; else one MoreError line."""
    if name not in SEGMENTERS:
        raise MoreError(f"unknown segmenter {name!r}; choose one of {', '.join(SEGMENTERS)}")
    return name


def make_segmenter(name: str, **options: Any) -> Segmenter:
    check_segmenter(name)
    module, attr = SEGMENTERS[name].split(":")
    factory = getattr(importlib.import_module(module), attr)
    seg: Segmenter = factory(**options)
    return seg


@dataclass
class SegmentResult:
    frames: int
    masks_written: int
    pixels: dict[str, int]


def views_for(rig: Mapping[str, Any], serials: list[str], where: str) -> tuple[dict, dict]:
    """Cameras and poses of ``serials`` from a rig file; any serial not in it is refused."""
    from more.calib.rig import rig_cameras

    cams, poses = rig_cameras(dict(rig), where)
    absent = [s for s in serials if s not in cams]
    if absent:
        raise MoreError(
            f"{where} has no camera {absent[0]} (it has {', '.join(sorted(cams))}): "
            "a rig file from another capture"
        )
    return cams, poses


MASKS_NAME = "masks.json"
"""What a capture's masks were made with (segmenter, its settings, the rig's digest)."""


def segment_capture(
    capture: Path,
    rig_path: Path,
    out: Path,
    segmenter: Segmenter,
    progress: bool = True,
    settings: Mapping[str, Any] | None = None,
) -> SegmentResult:
    """Write ``OUT/<serial>/mask/NNNNNN.png`` (uint16, 1 = object) for every frame.

    ``out`` is the capture folder itself (masks go beside the images). A frame whose
    masks are all written is skipped on a rerun (resume). ``settings`` (JSON values: the
    segmenter's options) and the rig file's digest are kept in ``masks.json``; a rerun
    with others is refused, so one capture's masks never mix two segmentations.
    """
    from tqdm import tqdm

    from more.calib.rig import check_rig_matches, read_rig
    from more.core.capture import image_path, open_capture, write_png
    from more.core.io import file_sha256, read_json, write_json_atomic

    cap = open_capture(capture)
    if Path(out).resolve() != Path(capture).resolve():
        raise MoreError(f"--out {out}: masks go into the capture folder itself ({capture})")
    rig = read_rig(rig_path)
    check_rig_matches(cap, rig, str(rig_path))
    cams, poses = views_for(rig, cap.serials, str(rig_path))
    made = {"segmenter": segmenter.name, **dict(settings or {}),
            "rig_sha256": file_sha256(Path(rig_path))}  # fmt: skip
    record = cap.root / MASKS_NAME
    if record.is_file():
        before = read_json(record, "a capture's mask settings")
        if before != made:
            differ = sorted(k for k in {*before, *made} if before.get(k) != made.get(k))
            raise MoreError(
                f"{capture}: its masks were made with other settings ({', '.join(differ)} "
                f"differ: {MASKS_NAME}); rerun with those, or delete its */mask folders "
                f"and {MASKS_NAME} to segment it again"
            )
    else:
        write_json_atomic(record, made)
    written, pixels = 0, {s: 0 for s in cap.serials}
    for rec in tqdm(cap.frames, desc="segment", unit="frame", disable=not progress):
        paths = {s: image_path(cap.root, s, "mask", rec.index) for s in rec.cameras}
        if all(p.is_file() for p in paths.values()):
            continue
        views = {
            s: View(cams[s], poses[s], cap.color(s, rec.index), cap.depth(s, rec.index))
            for s in rec.cameras
        }
        try:
            masks = segmenter.masks(views)
        except MoreError as exc:
            raise type(exc)(f"{capture}: frame {rec.index}: {exc}") from None
        for s, m in masks.items():
            write_png(paths[s], m.astype(np.uint16))
            pixels[s] += int(m.sum())
            written += 1
    return SegmentResult(len(cap.frames), written, pixels)


def fuse_options(opts: GeometricOptions, points: int = 512) -> FuseOptions:
    """Fusion options that crop to the same workspace as the segmenter."""
    return FuseOptions(points=points, workspace=opts.workspace)

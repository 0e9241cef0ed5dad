"""Render RGB-D camera rigs: D455-like cameras, distortion, depth noise, board and object scenes.

Two renderers share the cameras and the distortion step:

- **Plane scenes** (a ChArUco board on or above the table) are ray-cast exactly:
  every pixel's ray (distortion removed, :func:`more.core.camera.pixel_rays`)
  is intersected with the table plane z = 0 and the board's plate, and the board
  texture is sampled where it is hit. Colour is supersampled (``supersample``^2
  rays per pixel, averaged, as a sensor integrates light); depth and masks come
  from the ray through the pixel centre. A rasteriser would add its own
  sampling error to the corner positions that calibration is judged on.
- **Object scenes** go through pybullet's TinyRenderer: a pinhole canvas large
  enough for the distorted field of view is rendered at ``supersample`` times the
  resolution, then remapped through the distortion model (colour linear, depth and
  labels nearest). TinyRenderer's image is offset by about one canvas row against an
  ideal pinhole (see :data:`TINY_RENDERER_ROW_OFFSET`); the remap compensates.

Depth is uint16 millimetres, with optional noise (sigma = ``DEPTH_NOISE_PER_M2`` z^2,
like a stereo sensor's) and holes (dropped pixels at depth edges and at random).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, NamedTuple

import cv2
import numpy as np

from more.calib.board import BoardSpec, board_image
from more.core.camera import pixel_rays
from more.core.capture import CameraInfo, CameraKey
from more.core.errors import MoreError
from more.core.geometry_np import rotation_z, transform_points_np

# D455 colour stream intrinsics (typical factory values; each unit differs slightly).
D455_INTRINSICS = {
    "1280x720": (1280, 720, 645.2, 644.6, 640.8, 361.9),
    "848x480": (848, 480, 427.4, 427.0, 424.5, 239.8),
}
D455_DIST = np.array([-0.0552, 0.0661, -0.00048, 0.00071, -0.0211])
"""Typical D455 colour coefficients (k1, k2, p1, p2, k3), RealSense's inverse Brown-Conrady."""
DEPTH_NOISE_PER_M2 = 0.0015
"""Depth noise sigma in metres per squared metre of range (1.5 mm at 1 m)."""
BOARD_BORDER_SQUARES = 0.5
"""White plate around the printed pattern, in squares (printed boards have a margin)."""
TEXTURE_PX_PER_M = 8000.0


def d455_camera(
    resolution: str = "1280x720",
    distortion: str = "inverse_brown_conrady",
    rng: np.random.Generator | None = None,
) -> CameraInfo:
    """A D455-like colour camera; ``rng`` varies the unit (+-1 % focal, +-3 px centre)."""
    if resolution not in D455_INTRINSICS:
        raise MoreError(f"unknown resolution {resolution!r}; choose {', '.join(D455_INTRINSICS)}")
    w, h, fx, fy, cx, cy = D455_INTRINSICS[resolution]
    dist = D455_DIST.copy()
    if rng is not None:
        fx, fy = fx * rng.uniform(0.99, 1.01), fy * rng.uniform(0.99, 1.01)
        cx, cy = cx + rng.uniform(-3, 3), cy + rng.uniform(-3, 3)
        dist = dist * rng.uniform(0.9, 1.1, size=5)
    if distortion == "none":
        dist = np.zeros(5)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return CameraInfo(w, h, K, distortion, dist)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """``T_world_cam`` of an OpenCV camera at ``eye`` looking at ``target`` (z forward, y down)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise MoreError("look_at: the view direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def sample_camera_poses(
    n: int,
    rng: np.random.Generator,
    centre: tuple[float, float, float] = (0.5, 0.0, 0.0),
    radius: tuple[float, float] = (0.5, 0.65),
    height: tuple[float, float] = (0.4, 0.55),
    arc: float = 2 * np.pi,
) -> list[np.ndarray]:
    """``n`` cameras spread around a table workspace, all looking near its centre.

    ``arc`` < 2 pi keeps them on an arc facing the robot's side of the table (azimuths
    within +-arc/2 of +x, seen from the centre), out of the arm's way.
    """
    poses = []
    for k in range(n):
        if arc >= 2 * np.pi:
            az = 2 * np.pi * k / n + rng.uniform(-0.3, 0.3)
        else:
            az = -arc / 2 + arc * (k + 0.5) / n + rng.uniform(-0.15, 0.15)
        r, z = rng.uniform(*radius), rng.uniform(*height)
        eye = np.array(centre) + np.array([r * np.cos(az), r * np.sin(az), z])
        target = np.array(centre) + rng.uniform([-0.05, -0.05, 0.0], [0.05, 0.05, 0.05])
        poses.append(look_at(eye, target))
    return poses


def random_rotation(rng: np.random.Generator, max_tilt: float) -> np.ndarray:
    """A yaw anywhere and a tilt of at most ``max_tilt`` radians about a random horizontal axis."""
    yaw = rng.uniform(-np.pi, np.pi)
    Rz = rotation_z(yaw)
    axis = np.array([np.cos(rng.uniform(0, 2 * np.pi)), np.sin(rng.uniform(0, 2 * np.pi)), 0.0])
    axis /= np.linalg.norm(axis)
    rvec = axis * rng.uniform(0, max_tilt)
    Rt, _ = cv2.Rodrigues(rvec)
    return np.asarray(Rt @ Rz)


def sample_board_poses(
    n: int,
    spec: BoardSpec,
    rng: np.random.Generator,
    centre: tuple[float, float, float] = (0.5, 0.0, 0.0),
    spread: float = 0.12,
    lift: tuple[float, float] = (0.0, 0.25),
    max_tilt: float = 0.9,
) -> list[np.ndarray]:
    """``T_world_board`` poses on and above the table, printed side up (facing +z).

    The board frame's z points into the board (OpenCV's convention), so a board
    lying face up has z pointing down. Every plate corner stays above the table.
    """
    w, h = spec.size_m
    flip = np.diag([1.0, -1.0, -1.0])  # face up: board z down
    out: list[np.ndarray] = []
    while len(out) < n:
        R = random_rotation(rng, max_tilt) @ flip
        centre_xy = np.array(centre[:2]) + rng.uniform(-spread, spread, 2)
        z = rng.uniform(*lift) + 0.005
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.array([*centre_xy, z]) - R @ np.array([w / 2, h / 2, 0.0])
        b = BOARD_BORDER_SQUARES * spec.square_length
        plate = np.array([[-b, -b, 0], [w + b, -b, 0], [w + b, h + b, 0], [-b, h + b, 0]])
        if transform_points_np(T, plate)[:, 2].min() > 0.002:
            out.append(T)
    return out


@dataclass(frozen=True)
class RenderOptions:
    supersample: int = 3
    depth_noise: bool = True
    holes: bool = True
    colour_noise: float = 2.0
    """sigma of additive colour noise, 8-bit levels."""


def _pixel_grid(cam: CameraInfo, ss: int) -> np.ndarray:
    """(H*ss, W*ss, 2) subpixel sample centres in pixel coordinates (centres at integers)."""
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(cam.width)[:, None] + offs[None, :]).reshape(-1)
    v = (np.arange(cam.height)[:, None] + offs[None, :]).reshape(-1)
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], axis=-1)


@dataclass(frozen=True)
class CameraRays:
    """Ray directions (z = 1, camera frame, distortion removed) of a camera's pixels."""

    supersample: int
    fine: np.ndarray  # (H*ss, W*ss, 3) float32, subpixel sample rays
    centre: np.ndarray  # (H, W, 3) float32, pixel-centre rays


@functools.lru_cache(maxsize=16)
def _geometry(key: CameraKey, supersample: int) -> tuple[CameraRays, _Canvas]:
    """A camera model's pixel rays for the ray caster and its TinyRenderer canvas
    (:func:`pybullet_raw`), from one undistortion of each pixel grid: undistorting a
    supersampled image is most of a camera's first view, and the two were built from
    the same rays."""
    cam = CameraInfo.from_model_key(key)
    centre = pixel_rays(cam, _pixel_grid(cam, 1))
    fine = centre if supersample == 1 else pixel_rays(cam, _pixel_grid(cam, supersample))
    rays = CameraRays(supersample, fine.astype(np.float32), centre.astype(np.float32))
    rays.fine.flags.writeable = rays.centre.flags.writeable = False  # shared by every caller
    return rays, _canvas(cam, supersample, centre, fine)


def camera_rays(cam: CameraInfo, supersample: int) -> CameraRays:
    """The camera's pixel rays, kept per camera model (:func:`_geometry`: undistorting a
    supersampled 848 x 480 grid takes as long as one or two board views)."""
    return _geometry(cam.model_key(), supersample)[0]


def _table_texture(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """A faint procedural wood-grey so the table is not a flat colour."""
    return 140.0 + 12.0 * np.sin(u * 37.0) * np.cos(v * 23.0)


def board_raw(
    cam: CameraInfo,
    T_world_cam: np.ndarray,
    spec: BoardSpec,
    T_world_board: np.ndarray | None,
    supersample: int,
    texture: np.ndarray | None = None,
    rays: CameraRays | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(grey float (H, W), depth metres, label)`` of the ray-cast table and board."""
    tex = board_image(spec, TEXTURE_PX_PER_M) if texture is None else texture
    ss = max(1, supersample)
    if rays is None or rays.supersample != ss:
        rays = camera_rays(cam, ss)

    def cast(rays: np.ndarray, shade: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(grey, depth, label)`` along ``rays``; grey only if ``shade`` (the subpixel
        rays give the colour, the pixel centres depth and label)."""
        R, o = T_world_cam[:3, :3], T_world_cam[:3, 3]
        d = rays @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t_table = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
        hit = np.isfinite(t_table)
        value = np.full(d.shape[:-1], 60.0)  # far background
        if shade:
            pts = o[:2] + d[hit, :2] * t_table[hit, None]
            value[hit] = _table_texture(pts[:, 0], pts[:, 1])
        depth = t_table
        label = np.zeros(d.shape[:-1], dtype=np.uint16)
        if T_world_board is not None:
            Rb, pb = T_world_board[:3, :3], T_world_board[:3, 3]
            n = Rb[:, 2]
            denom = d @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                t_b = ((pb - o) @ n) / denom
            local = (o + d * t_b[..., None] - pb) @ Rb  # board frame
            w, h = spec.size_m
            b = BOARD_BORDER_SQUARES * spec.square_length
            on = (
                (t_b > 0)
                & (t_b < depth)
                & (local[..., 0] >= -b)
                & (local[..., 0] <= w + b)
                & (local[..., 1] >= -b)
                & (local[..., 1] <= h + b)
            )
            if shade:
                front = denom > 0  # the ray runs along +z_board: it sees the printed side
                mx = (local[..., 0] * TEXTURE_PX_PER_M - 0.5).astype(np.float32)
                my = (local[..., 1] * TEXTURE_PX_PER_M - 0.5).astype(np.float32)
                printed = cv2.remap(
                    tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=255
                ).astype(np.float64)
                value = np.where(on, np.where(front, printed, 90.0), value)
            depth = np.where(on, t_b, depth)
            label = np.where(on, np.uint16(1), label)
        return value, depth, label

    fine, _, _ = cast(rays.fine, shade=True)
    grey = fine.reshape(cam.height, ss, cam.width, ss).mean(axis=(1, 3))
    _, depth, label = cast(rays.centre, shade=False)
    return grey, depth, label


def grey_to_rgb(grey: np.ndarray) -> np.ndarray:
    return np.repeat(grey[..., None], 3, axis=-1) * np.array([1.0, 0.98, 0.95])


def render_board_view(
    cam: CameraInfo,
    T_world_cam: np.ndarray,
    spec: BoardSpec,
    T_world_board: np.ndarray | None,
    opts: RenderOptions,
    rng: np.random.Generator,
    texture: np.ndarray | None = None,
    rays: CameraRays | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast the table and (optionally) the board: ``(rgb uint8, depth uint16 mm, mask)``.

    The mask is 1 on the board, 0 elsewhere. ``texture`` and ``rays`` may be passed
    in to reuse them over many views.
    """
    grey, depth, label = board_raw(
        cam, T_world_cam, spec, T_world_board, opts.supersample, texture, rays
    )
    rgb = grey_to_rgb(grey)
    return finish(rgb, depth, label, opts, rng)


def finish(
    rgb: np.ndarray,
    depth_m: np.ndarray,
    label: np.ndarray,
    opts: RenderOptions,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sensor effects: noise on colour; noise, holes and mm units on depth."""
    if opts.colour_noise > 0:
        rgb = rgb + rng.normal(0.0, opts.colour_noise, rgb.shape)
    depth = np.where(np.isfinite(depth_m), depth_m, 0.0)
    if opts.depth_noise:
        depth = depth + rng.normal(0.0, 1.0, depth.shape) * DEPTH_NOISE_PER_M2 * depth**2
    if opts.holes:
        edge = np.zeros(depth.shape, bool)
        dz = np.abs(np.diff(depth, axis=1)) > 0.02
        edge[:, 1:] |= dz
        edge[:, :-1] |= dz
        dz = np.abs(np.diff(depth, axis=0)) > 0.02
        edge[1:] |= dz
        edge[:-1] |= dz
        drop = edge & (rng.random(depth.shape) < 0.5) | (rng.random(depth.shape) < 0.003)
        depth = np.where(drop, 0.0, depth)
    depth_mm = np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16)
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8), depth_mm, label.astype(np.uint16)


# ----------------------------------------------------------------------------- pybullet


def _gl_matrices(
    K: np.ndarray, width: int, height: int, T_world_cam: np.ndarray, near: float, far: float
) -> tuple[list[float], list[float]]:
    """pybullet (OpenGL, column-major) view and projection matrices of an OpenCV camera."""
    gl_from_cv = np.diag([1.0, -1.0, -1.0, 1.0])
    view = gl_from_cv @ np.linalg.inv(T_world_cam)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # OpenCV pixel centres sit at integers, OpenGL's at half-integers: hence the + 0.5.
    proj = np.array(
        [
            [2 * fx / width, 0.0, 1 - 2 * (cx + 0.5) / width, 0.0],
            [0.0, 2 * fy / height, 2 * (cy + 0.5) / height - 1, 0.0],
            [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )
    return view.T.reshape(-1).tolist(), proj.T.reshape(-1).tolist()


TINY_RENDERER_ROW_OFFSET = -1.0
"""Canvas rows added to the sampling map's y to undo TinyRenderer's offset against an ideal
pinhole. Measured against an analytically ray-cast, tilted box (640x480, one sample per
pixel): 184 silhouette pixels differ at -1, 204 at 0 and 382 at +1 (of 11631)."""


class _Canvas(NamedTuple):
    """Where a distorted camera's pixels sample TinyRenderer's ideal pinhole canvas."""

    width: int
    height: int
    K: np.ndarray  # the canvas's pinhole intrinsics
    centre: tuple[np.ndarray, np.ndarray]  # canvas x, y of each output pixel (depth, ids)
    fine: tuple[np.ndarray, np.ndarray]  # canvas x, y of each subpixel (colour)


def _canvas(cam: CameraInfo, ss: int, rays: np.ndarray, fine_rays: np.ndarray) -> _Canvas:
    """The canvas of ``cam`` from its pixel-centre and subpixel rays (float64: the
    ideal normalised coordinates of each)."""
    x, y = rays[..., 0], rays[..., 1]
    pad = 2.0 / cam.K[0, 0]
    x0, x1 = float(x.min()) - pad, float(x.max()) + pad
    y0, y1 = float(y.min()) - pad, float(y.max()) + pad
    f = cam.K[0, 0] * ss  # canvas focal length (square pixels)
    cw, ch = int(np.ceil((x1 - x0) * f)) + 1, int(np.ceil((y1 - y0) * f)) + 1
    Kc = np.array([[f, 0.0, -x0 * f], [0.0, f, -y0 * f], [0.0, 0.0, 1.0]])

    def on_canvas(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return (
            (r[..., 0] * f + Kc[0, 2]).astype(np.float32),
            (r[..., 1] * f + Kc[1, 2] + TINY_RENDERER_ROW_OFFSET).astype(np.float32),
        )

    centre = on_canvas(rays)
    fine = centre if ss == 1 else on_canvas(fine_rays)
    return _Canvas(cw, ch, Kc, centre, fine)


def pybullet_raw(
    client: Any,
    cam: CameraInfo,
    T_world_cam: np.ndarray,
    supersample: int,
    near: float = 0.05,
    far: float = 4.0,
    ids: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(colour float (H, W, 3), depth metres (inf where empty), body id)`` of a pybullet
    world seen through a distorted camera (body ids all 0 unless ``ids``: pybullet then
    skips its segmentation pass).

    TinyRenderer draws an ideal pinhole canvas wide enough for every pixel's ray; each
    output pixel then samples it where its undistorted ray lands. The sampling maps are
    kept per camera model (a twin renders the same cameras every control period, and
    undistorting every pixel cost as much as the drawing)."""
    import pybullet as p

    ss = max(1, supersample)
    cv = _geometry(cam.model_key(), ss)[1]
    cw, ch = cv.width, cv.height
    view, proj = _gl_matrices(cv.K, cw, ch, T_world_cam, near, far)
    flags = 0 if ids else p.ER_NO_SEGMENTATION_MASK
    _, _, rgba, zbuf, seg = client.getCameraImage(
        cw, ch, view, proj, renderer=p.ER_TINY_RENDERER, flags=flags
    )
    rgba = np.asarray(rgba, dtype=np.uint8).reshape(ch, cw, 4)
    zbuf = np.asarray(zbuf, dtype=np.float64).reshape(ch, cw)
    seg = np.asarray(seg, dtype=np.int64).reshape(ch, cw) if ids else np.zeros((ch, cw), np.int64)
    z = far * near / (far - (far - near) * zbuf)
    z = np.where(zbuf >= 1.0, np.inf, z)
    (mx, my), (fx_, fy_) = cv.centre, cv.fine
    colour = cv2.remap(rgba[..., :3], fx_, fy_, cv2.INTER_LINEAR).astype(np.float64)
    colour = colour.reshape(cam.height, ss, cam.width, ss, 3).mean(axis=(1, 3))
    depth = cv2.remap(z.astype(np.float32), mx, my, cv2.INTER_NEAREST).astype(np.float64)
    body = cv2.remap((seg & ((1 << 24) - 1)).astype(np.float32), mx, my, cv2.INTER_NEAREST).astype(
        np.int64
    )
    return colour, depth, body


def render_pybullet_view(
    client: Any,
    cam: CameraInfo,
    T_world_cam: np.ndarray,
    labels: dict[int, int],
    opts: RenderOptions,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render a pybullet world through a distorted camera: ``(rgb, depth mm, label)``.

    ``labels`` maps pybullet body ids to mask values (others are 0).
    """
    colour, depth, body = pybullet_raw(client, cam, T_world_cam, opts.supersample, ids=bool(labels))
    label = np.zeros(body.shape, np.uint16)
    for uid, value in labels.items():
        label[body == uid] = value
    return finish(colour, depth, label, opts, rng)

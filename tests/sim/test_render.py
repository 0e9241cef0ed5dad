"""Rendered rigs against ground truth: projected board corners and ray-cast silhouettes."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pybullet_utils.bullet_client as bc
import pytest

from more.calib.board import BoardSpec, Detector
from more.core.camera import pixel_rays, project
from more.core.capture import CameraInfo
from more.sim import render as R


@pytest.mark.parametrize("distortion", ["none", "inverse_brown_conrady", "brown_conrady"])
def test_board_corners_land_where_the_camera_model_projects_them(distortion: str) -> None:
    rng = np.random.default_rng(3)
    spec = BoardSpec()
    cam = R.d455_camera("1280x720", distortion, rng)
    T_board = R.sample_board_poses(1, spec, rng, max_tilt=0.5)[0]
    centre = T_board[:3, 3] + T_board[:3, :3] @ np.array([*np.array(spec.size_m) / 2, 0])
    T_cam = R.look_at(centre + np.array([0.35, 0.25, 0.45]), centre)
    opts = R.RenderOptions(supersample=3, colour_noise=0.0, depth_noise=False, holes=False)
    rgb, depth, mask = R.render_board_view(cam, T_cam, spec, T_board, opts, rng)
    det = Detector(spec).detect(rgb)
    assert det is not None and len(det.ids) == spec.num_corners
    pts = spec.corner_points() @ T_board[:3, :3].T + T_board[:3, 3]
    truth = project(cam, (pts - T_cam[:3, 3]) @ T_cam[:3, :3])
    err = det.corners - truth[det.ids]
    assert np.abs(err.mean(axis=0)).max() < 0.05, err.mean(axis=0)  # no bias
    assert np.sqrt((err**2).sum(1).mean()) < 0.15  # the detector's own subpixel spread
    # Depth at the board centre is the distance along the optical axis, in mm.
    uv = project(cam, ((centre - T_cam[:3, 3]) @ T_cam[:3, :3])[None])[0]
    z_true = ((centre - T_cam[:3, 3]) @ T_cam[:3, :3])[2]
    u, v = np.round(uv).astype(int)
    assert mask[v, u] == 1 and abs(int(depth[v, u]) - z_true * 1000) <= 2


def test_pybullet_silhouette_matches_ray_casting() -> None:
    """A tilted box in the image's top-left corner, where the D455's distortion moves
    pixels most: TinyRenderer's silhouette and depth against the box ray-cast through
    each pixel's ray. A render without the distortion misses by 485 pixels there (the
    limit: 261), and its depth by 0.8 mm at the median."""
    from scipy import ndimage

    cl = bc.BulletClient(connection_mode=p.DIRECT)
    half = np.array([0.1, 0.07, 0.05])
    q = p.getQuaternionFromEuler([0.2, 0.3, 0.7])
    pos = np.array([0.5, 0.0, 0.12])
    vs = cl.createVisualShape(p.GEOM_BOX, halfExtents=half.tolist())
    body = cl.createMultiBody(0, -1, vs, basePosition=pos.tolist(), baseOrientation=q)
    rot = np.array(p.getMatrixFromQuaternion(q)).reshape(3, 3)
    cam = R.d455_camera("848x480", "inverse_brown_conrady")
    T = R.look_at(np.array([0.9, 0.35, 0.8]), np.array([0.8, 0.35, 0.05]))
    assert np.all(project(cam, ((pos - T[:3, 3]) @ T[:3, :3])[None])[0] < [250, 100])
    rays = pixel_rays(cam, R._pixel_grid(cam, 1)) @ T[:3, :3].T
    ob, db = (T[:3, 3] - pos) @ rot, rays @ rot
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - ob) / db, (half - ob) / db
    near = np.minimum(t1, t2).max(-1)  # the camera-frame depth of the hit (rays have z = 1)
    ideal = near <= np.maximum(t1, t2).min(-1)
    opts = R.RenderOptions(supersample=1, depth_noise=False, holes=False, colour_noise=0)
    _, depth, label = R.render_pybullet_view(cl, cam, T, {body: 3}, opts, np.random.default_rng(0))
    got = label == 3
    # TinyRenderer's edges are not exact; the silhouettes agree to a one-pixel rim.
    assert (got != ideal).sum() < 0.02 * ideal.sum()
    inner = ndimage.binary_erosion(ideal, iterations=2) & got
    err = np.abs(depth[inner] - 1000.0 * near[inner])  # mm
    assert np.median(err) < 0.5 and np.percentile(err, 95) < 6.0, (np.median(err), err.max())
    cl.disconnect()


def test_camera_poses_look_at_the_workspace() -> None:
    rng = np.random.default_rng(0)
    cam: CameraInfo = R.d455_camera()
    centre = np.array([0.5, 0.0, 0.0])
    for T in R.sample_camera_poses(4, rng):
        assert np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
        uv = project(cam, ((centre - T[:3, 3]) @ T[:3, :3])[None])[0]
        assert (
            0.3 * cam.width < uv[0] < 0.7 * cam.width
            and 0.3 * cam.height < uv[1] < 0.7 * cam.height
        )

"""Rendered one-object scenes for the segmentation and perception tests.

A 4-camera D455 rig (848x480, inverse Brown-Conrady) of :mod:`more.sim.render` looks at
a table with one object of the sim library at a known pose; the renderer's label image
is the true mask, and the object's surface mesh the true surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p
import pybullet_utils.bullet_client as bc
import trimesh

from more.core.capture import CameraInfo
from more.real.realsense import CameraFrame, FrameSet
from more.real.segment import View
from more.sim import assets as A
from more.sim import render as R

OPTS = R.RenderOptions(supersample=2)


@dataclass
class Scene:
    asset: str
    views: dict[str, View]
    masks: dict[str, np.ndarray]
    """True object masks (bool) per camera."""
    surface: np.ndarray
    """(S, 3) points sampled on the true surface, world frame."""

    def frameset(self, index: int = 0) -> FrameSet:
        return FrameSet(
            index,
            {
                s: CameraFrame(v.colour, v.depth, index / 30, index / 30)
                for s, v in self.views.items()
            },
        )


def rig(seed: int = 0) -> tuple[dict[str, CameraInfo], dict[str, np.ndarray]]:
    rng = np.random.default_rng([seed, 0])
    serials = [f"cam{k}" for k in range(4)]
    cams = {s: R.d455_camera("848x480", "inverse_brown_conrady", rng) for s in serials}
    return cams, dict(zip(serials, R.sample_camera_poses(4, rng), strict=True))


def rig_json(cams: dict[str, CameraInfo], poses: dict[str, np.ndarray]) -> dict:
    return {"world": "sim", "cameras": {s: {**c.to_json(), "T_world_cam": poses[s].tolist()}
                                        for s, c in cams.items()}}  # fmt: skip


def surface_of(asset: str) -> trimesh.Trimesh:
    if asset.startswith("deform/"):
        m = A.load_deform(asset).surface
        return trimesh.Trimesh(m.vertices - np.array([0, 0, m.vertices[:, 2].min()]), m.faces)
    a = A.load_rigid(asset)
    return trimesh.Trimesh(a.surface.vertices + np.array([0, 0, a.half_height]), a.surface.faces)


def render(
    assets: list[tuple[str, tuple[float, float], float]],
    cams: dict[str, CameraInfo],
    poses: dict[str, np.ndarray],
    seed: int,
) -> Scene:
    """``assets``: (asset id, (x, y) on the table, yaw) each; label k + 1 = asset k."""
    rng = np.random.default_rng([seed, 1])
    client = bc.BulletClient(connection_mode=p.DIRECT)
    try:
        table = client.createVisualShape(
            p.GEOM_BOX, halfExtents=[1.0, 1.0, 0.025], rgbaColor=[0.55, 0.5, 0.45, 1]
        )
        client.createMultiBody(0, -1, table, basePosition=[0.0, 0.0, -0.025])
        labels, surfaces = {}, []
        for k, (asset, (x, y), yaw) in enumerate(assets):
            mesh = surface_of(asset)
            c, s = np.cos(yaw), np.sin(yaw)
            Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            verts = mesh.vertices @ Rz.T + [x, y, 0.0]
            vis = client.createVisualShape(
                p.GEOM_MESH, vertices=verts.tolist(), indices=mesh.faces.reshape(-1).tolist(),
                rgbaColor=[*rng.uniform(0.2, 0.9, 3).tolist(), 1.0],
            )  # fmt: skip
            labels[client.createMultiBody(0, -1, vis)] = k + 1
            surfaces.append(trimesh.Trimesh(verts, mesh.faces).sample(20000))
        views, masks = {}, {}
        for s, cam in cams.items():
            colour, depth, label = R.render_pybullet_view(client, cam, poses[s], labels, OPTS, rng)
            views[s] = View(cam, poses[s], colour, depth)
            masks[s] = label == 1
    finally:
        client.disconnect()
    return Scene(
        assets[0][0] if assets else "", views, masks, surfaces[0] if surfaces else np.zeros((0, 3))
    )


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))

"""The object and tool in a physics scene: what ``more sim generate`` and ``SimDriver`` share.

Both simulate the same bodies the same way: the object placed on the table
(:func:`add_object`), its material points read back each frame
(:func:`material_points`), the tool's surface samples carried by its parts
(:func:`tool_points_world`), a firm grasp modelled by anchoring the pinched FEM
nodes (:func:`anchor_pinched_nodes`), and the same stability limits
(:func:`instability`). Keeping them here keeps the dataset and the simulated
robot physically identical.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from more.core.errors import MoreError
from more.core.geometry_np import transform_points_np
from more.sim import assets as A
from more.sim.scene import Scene, SoftParams

RIGID_PHYSICS_DT = 1.0 / 240.0
SOFT_PHYSICS_DT = 1.0 / 240.0
"""FEM step. 1/120 s let flat-bottomed meshes sink through the table under a push."""
SETTLE_S = 0.4
TOOL_FRICTION = 0.8
"""Friction of every tool surface (recorded in each episode's params)."""

# Stability limits: an episode beyond any of them is discarded with its reason.
MAX_POINT_SPEED_MPS = 2.0
MAX_BBOX_GROWTH = 1.6
MIN_Z_M = -0.02
MAX_DRIFT_M = 0.5
MAX_RADIUS_STEP = 0.1
"""Largest change of the points' RMS radius between two frames, as a share of frame 0's."""
MIN_RADIUS_RATIO = 0.6
"""Smallest RMS radius allowed, as a share of frame 0's."""
PINCH_DISTANCE_M = 0.004
"""FEM nodes this close to a closed finger are anchored to it."""


def check_control_hz(hz: float) -> None:
    """Refuse a control rate whose period is not a whole number of physics steps (the
    frames would lie ``round(240 / hz)`` steps apart while ``dt`` said ``1 / hz``: 25 Hz
    frames 41.7 ms apart recorded as 40 ms), in one line naming the rates that are."""
    for dt in (RIGID_PHYSICS_DT, SOFT_PHYSICS_DT):
        steps = 1.0 / (hz * dt) if np.isfinite(hz) and hz > 0 else 0.0
        if not 1 <= steps <= round(1.0 / dt) or abs(steps - round(steps)) > 1e-9:
            rate = round(1.0 / dt)
            ok = ", ".join(str(rate // k) for k in range(1, 13) if rate % k == 0)
            raise MoreError(f"--control-hz {hz:g}: the physics steps at {rate} Hz, so the "
                            f"control rate must divide it ({ok}, ... 1)")  # fmt: skip


@dataclass
class Body:
    """The object in the scene and how to read its material points."""

    handle: int
    rigid: bool
    local_points: np.ndarray  # rigid: (N, 3) body frame; deformable: unused
    faces: np.ndarray  # deformable: (N, 3) node indices of each point's triangle
    bary: np.ndarray  # deformable: (N, 3) barycentric weights
    surface_faces: np.ndarray  # triangles of the surface (rigid: body-frame mesh faces)
    surface_vertices: np.ndarray  # rigid: body-frame vertices
    info: dict[str, object] = field(default_factory=dict)


def add_object(
    scene: Scene,
    object_id: str,
    params: dict[str, float],
    x: float,
    y: float,
    yaw: float,
    perm: np.ndarray,
    n: int,
) -> Body:
    """Place ``object_id`` at ``(x, y)``, yawed by ``yaw``, resting just above the table.

    ``perm`` orders the ``n`` shared material points (the dataset shuffles them per
    episode; the simulated robot keeps the library's order).
    """
    samples = A.canonical_samples(object_id, n)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    if object_id.startswith("rigid/"):
        asset = A.load_rigid(object_id)
        T[:3, 3] = [x, y, asset.half_height + 0.002]
        handle = scene.add_rigid(asset, T, params["mass"], params["friction"])
        return Body(
            handle,
            True,
            samples.points[perm],
            np.empty((0, 3), np.int64),
            np.empty((0, 3)),
            np.asarray(asset.surface.faces),
            np.asarray(asset.surface.vertices),
            {"object_size": asset.size},
        )
    deform = A.load_deform(object_id)
    T[:3, 3] = [x, y, -deform.nodes[:, 2].min() + 0.002]
    soft = SoftParams(
        params["youngs_modulus"],
        params["poisson_ratio"],
        params["damping"],
        params["mass"],
        params["friction"],
    )
    handle = scene.add_soft(deform, T, soft)
    faces = deform.surface_faces[samples.face_index[perm]]
    return Body(
        handle,
        False,
        np.empty((0, 3)),
        faces,
        samples.bary[perm],
        deform.surface_faces,
        deform.nodes,
        {"object_size": deform.size, "fem_nodes": len(deform.nodes)},
    )


def material_points(scene: Scene, body: Body) -> np.ndarray:
    """The object's material points now, world frame, (N, 3) float64."""
    if body.rigid:
        T = scene.rigid_pose(body.handle)
        return transform_points_np(T, body.local_points)
    nodes = scene.soft_nodes(body.handle)
    return np.einsum("nk,nkd->nd", body.bary, nodes[body.faces])


def surface_mesh(scene: Scene, body: Body) -> tuple[np.ndarray, np.ndarray]:
    """The object's current surface mesh (vertices, faces) in the world frame."""
    if body.rigid:
        T = scene.rigid_pose(body.handle)
        return transform_points_np(T, body.surface_vertices), body.surface_faces
    return scene.soft_nodes(body.handle), body.surface_faces


def anchor_pinched_nodes(
    scene: Scene, body: Body, tool: A.ToolAsset, parts: list[int], part_T: list[np.ndarray]
) -> list[int]:
    """Once the fingers have closed, attach the nodes they pinch to them.

    pybullet's FEM contact alone lets a squeezed body squirt out between two
    kinematic fingers when they lift (every grasp of a first trial slipped or blew
    up); anchoring the nodes within :data:`PINCH_DISTANCE_M` of a finger's inner
    face is the usual way to model a firm grip in pybullet.
    """
    nodes = scene.soft_nodes(body.handle)
    anchors: list[int] = []
    for h, part, T in zip(parts, tool.parts, part_T, strict=True):
        local = (nodes - T[:3, 3]) @ T[:3, :3]
        half = np.asarray(part.size)
        near = np.all(np.abs(local) <= half + PINCH_DISTANCE_M, axis=1)
        anchors += scene.anchor_soft(body.handle, np.flatnonzero(near), h)
    return anchors


def tool_points_world(
    part_T: list[np.ndarray] | list[list[np.ndarray]], local: np.ndarray, owner: np.ndarray
) -> np.ndarray:
    """Tool surface samples ``local`` (each in its part's frame, part ``owner``) in the world.

    ``part_T``: the parts' poses, (parts, 4, 4), or several frames of them,
    (F, parts, 4, 4), which gives (F, M, 3) at once.
    """
    T = np.asarray(part_T)[..., owner, :, :]  # (..., M, 4, 4)
    return np.einsum("...nij,nj->...ni", T[..., :3, :3], local) + T[..., :3, 3]


def instability(
    now: np.ndarray, before: np.ndarray, first: np.ndarray, extent0: float, dt: float,
    rigid: bool = False,
) -> str:  # fmt: skip
    """The first stability limit that ``now`` breaks (a discard reason), or ``""``.

    ``rigid``: the points move as one rigid body, whose RMS radius cannot change, so
    the fold-in check (a third of a rigid frame's pipeline time) is left out.
    """
    # Written for (512, 3) arrays, where numpy's per-call cost dominates: the points
    # go to the last axis first (numpy reduces a contiguous last axis several times
    # faster than the 3-wide rows of (N, 3)), one min and one max serve both the box
    # and the floor checks, and squared distances spare the square roots. Sums and
    # means may differ from the plain form's in the last bits, which moves a verdict
    # only at an exact tie with a limit (tests/sim/test_scene_fast_paths.py checks
    # the verdicts against the plain form).
    x = np.ascontiguousarray(now.T)  # (3, N)
    if not np.isfinite(x).all():
        return "non_finite"
    d = x - np.ascontiguousarray(before.T)
    if (d * d).sum(0).max() > (MAX_POINT_SPEED_MPS * dt) ** 2:
        return "velocity"
    lo, hi = x.min(1), x.max(1)
    if float((hi - lo).max()) > MAX_BBOX_GROWTH * extent0:
        return "bbox_growth"
    if lo[2] < MIN_Z_M:
        return "fell_through"
    drift = x.mean(1) - np.ascontiguousarray(first.T).mean(1)
    if float(drift @ drift) > MAX_DRIFT_M**2:
        return "escaped"
    # Pybullet's NeoHookean bodies sometimes fold in on themselves under a push: the
    # RMS radius about the centroid drops by a third or more within one frame, and
    # the body then rebounds. Rigid motion leaves the radius unchanged, and honest
    # pushes and squeezes change it by a few percent per frame.
    if rigid:
        return ""
    r0, r_now, r_before = (rms_radius(p) for p in (first, now, before))
    if abs(r_now - r_before) > MAX_RADIUS_STEP * r0 or r_now < MIN_RADIUS_RATIO * r0:
        return "collapsed"
    return ""


def rms_radius(points: np.ndarray) -> float:
    """Root-mean-square distance of ``points`` (N, 3) from their centroid."""
    return float(np.sqrt(((points - points.mean(0)) ** 2).sum(-1).mean()))

"""``SimDriver``: the :class:`~more.plan.driver.Driver` protocol on a pybullet scene.

A trial's scene is a pure function of ``(task, seed)``: the object, its physics
(drawn like the dataset's, :func:`more.sim.interactions.sample_physics`), its
placement and the tool's home pose. So the goal of a trial can be made on a fresh
scene of the same seed (:mod:`more.sim.tasks`), and it is reachable by construction.

The tool is the dataset's kinematic tool (a stiff constraint drives it), moved
through the physics substeps of each control period like ``more sim generate``
does. Perception:

- ``ground-truth``: the object's tracked material points (the dataset's points);
- ``rendered``: the rig of a rendered capture renders the scene (its *true*
  poses), and the views are fused through the *calibrated* rig file
  (:func:`more.calib.fusion.fuse`: masks, back-projection, outlier removal, FPS
  to N points), then tracked (:class:`more.calib.fusion.Track`)
  so point i stays one material point. This is the real robot's perception path.

:class:`SimOracle` is the simulator itself behind the planner's ``Predictor``
interface: it saves the physics state, plays each candidate, and restores it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from more.core.errors import MoreError
from more.core.io import quiet_stdout
from more.plan.driver import (
    Executed,
    Limits,
    Observation,
    PerceptionLost,
    SceneFault,
    Trajectory,
    clip_waypoints,
)
from more.plan.mpc import Candidates
from more.sim import assets as A
from more.sim import bodies as B
from more.sim import interactions as I
from more.sim.scene import PybulletScene, pose_to_pos_quat
from more.sim.tasks import Task

if TYPE_CHECKING:
    from more.calib.fusion import Track
    from more.core.capture import CameraInfo

PERCEPTION = ("ground-truth", "rendered")
HOME_XY_OFFSET = (-0.13, 0.0)
"""Where a pusher waits, relative to the object (towards the robot base)."""
HOME_HEIGHT_M = 0.12
GRASP_SQUEEZE = 0.1
"""A grasp closes the fingers to (1 - this) of the object's width across them."""
GRASP_FRAMES = 12
OUTLIER_GATE_M = 0.02
WORKSPACE_CROP = (0.2, 0.8, -0.4, 0.4, 0.002, 0.5)
"""World box the fused views are cropped to (drops the table plane and the far room)."""


@dataclass(frozen=True)
class SimDriverConfig:
    task: Task
    seed: int = 0
    perception: str = "ground-truth"
    rig: Path | None = None
    """Calibrated rig file (``more calib rig --world robot``), for ``rendered``."""
    rig_capture: Path | None = None
    """The rendered capture that rig was calibrated from: its true camera poses render."""
    object_points: int = 512
    tool_points: int = 100
    control_hz: float = 20.0
    limits: Limits = field(default_factory=Limits)

    def __post_init__(self) -> None:
        if self.perception not in PERCEPTION:
            raise MoreError(
                f"unknown perception {self.perception!r}; choose one of {', '.join(PERCEPTION)}"
            )
        if self.perception == "rendered" and (self.rig is None or self.rig_capture is None):
            raise MoreError("rendered perception needs --rig RIG.json and --rig-capture CAPTURE")
        B.check_control_hz(self.control_hz)


class SimDriver:
    """See the module docstring. Use as a context manager, or call :meth:`close`."""

    def __init__(self, cfg: SimDriverConfig) -> None:
        task = cfg.task
        self.cfg = cfg
        self.task = task
        self.control_dt = 1.0 / cfg.control_hz
        self.object_points = cfg.object_points
        self.tool_points = cfg.tool_points
        self.prehensile = task.prehensile
        self.perception = RigPerception(cfg) if cfg.perception == "rendered" else None
        try:
            self._build(cfg)
        except BaseException:
            if self.perception is not None:  # its rendered rig's pybullet client too
                self.perception.close()
            raise

    def _build(self, cfg: SimDriverConfig) -> None:
        """The scene: physics draws, table, object, tool, settled (closed on a failure)."""
        task = self.task
        rng = np.random.default_rng([cfg.seed, task.code])
        self.params = I.sample_physics(task.regime, rng)
        self.params["tool_friction"] = B.TOOL_FRICTION
        if task.youngs_modulus is not None:
            self.params["youngs_modulus"] = float(rng.uniform(*task.youngs_modulus))
        x, y, yaw = I.sample_placement(rng)
        rigid = task.regime == "rigid_np"
        self.dt_phys = B.RIGID_PHYSICS_DT if rigid else B.SOFT_PHYSICS_DT
        self.substeps = max(1, round(self.control_dt / self.dt_phys))
        self.tool = A.load_tool(task.tool_id)
        self._local, self._owner = A.tool_samples(self.tool.id, cfg.tool_points)
        # The tool origin may not go lower than keeps the tool's bottom off the table.
        bottom = -float(self.tool_points_at(np.eye(4), 0.0)[:, 2].min())
        lo = list(cfg.limits.workspace_min)
        lo[2] = max(lo[2], bottom + I.TOOL_CLEARANCE_M)
        self.limits = dataclasses.replace(cfg.limits, workspace_min=tuple(lo))
        self.scene = PybulletScene(self.dt_phys)
        self._anchors: list[int] = []
        try:
            self.scene.add_table(self.params["table_friction"])
            self.body = B.add_object(
                self.scene, task.object_id, self.params, x, y, yaw,
                np.arange(cfg.object_points), cfg.object_points,
            )  # fmt: skip
            self.pose = np.eye(4)
            if task.prehensile:
                self.width = self.limits.max_width
                self.pose[:3, 3] = [x, y, HOME_HEIGHT_M + 0.05]
            else:
                self.width = 0.0
                self.pose[:3, 3] = [x + HOME_XY_OFFSET[0], y + HOME_XY_OFFSET[1], HOME_HEIGHT_M]
            self.parts = [
                self.scene.add_kinematic(p, T, B.TOOL_FRICTION)
                for p, T in zip(self.tool.parts, self.tool.part_poses(self.pose, self.width),
                                strict=True)
            ]  # fmt: skip
            self.steps = 0
            for _ in range(round(B.SETTLE_S / self.dt_phys)):
                self._step()
            self._extent0 = float(np.ptp(self._points(), axis=0).max())
            self._first = self._points()
        except BaseException:
            self.scene.close()
            raise

    # ------------------------------------------------------------------ protocol

    def observe(self) -> Observation:
        tool = self.tool_points_at(self.pose, self.width)
        pts = self._points() if self.perception is None else self.seen_by(self.perception)
        return Observation(pts.astype(np.float32), tool.astype(np.float32), self.pose.copy(),
                           float(self.width), self.steps * self.dt_phys)  # fmt: skip

    def seen_by(self, perception: RigPerception) -> np.ndarray:
        """The object cloud a rendered rig sees in this state."""
        verts, faces = B.surface_mesh(self.scene, self.body)
        part_T = self.tool.part_poses(self.pose, self.width)
        return perception.observe(verts, faces, self.tool, part_T, self.steps)

    def tool_points_at(self, pose: np.ndarray, width: float | None = None) -> np.ndarray:
        w = self.width if width is None else width
        return B.tool_points_world(self.tool.part_poses(pose, w), self._local, self._owner)

    def execute(self, trajectory: Trajectory) -> Executed:
        ex = clip_waypoints(self.pose, trajectory, self.limits, self.control_dt, self.width)
        for T, w in zip(ex.poses, ex.widths, strict=True):
            self._drive_to(T, float(w))
        return ex

    def grasp(self) -> None:
        if not self.task.prehensile:
            raise MoreError(f"task {self.task.name} has no gripper")
        pts = self._points()
        across = self.pose[:3, 1]
        half = float(np.abs((pts - pts.mean(axis=0)) @ across).max())
        closed = 2.0 * (half * (1.0 - GRASP_SQUEEZE) + A.FINGER_HALF[1])
        for w in np.linspace(self.width, closed, GRASP_FRAMES + 1)[1:]:
            self._drive_to(self.pose, float(w))
        part_T = self.tool.part_poses(self.pose, self.width)
        self._anchors = B.anchor_pinched_nodes(self.scene, self.body, self.tool, self.parts, part_T)

    def release(self) -> None:
        self.scene.remove_anchors(self._anchors)
        self._anchors = []
        for w in np.linspace(self.width, self.limits.max_width, GRASP_FRAMES + 1)[1:]:
            self._drive_to(self.pose, float(w))

    def close(self) -> None:
        if self.perception is not None:
            self.perception.close()
        self.scene.close()

    def __enter__(self) -> SimDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _step(self) -> None:
        self.scene.step()
        self.steps += 1

    def _points(self) -> np.ndarray:
        return B.material_points(self.scene, self.body)

    def _set_parts(self, pose: np.ndarray, width: float, teleport: bool = False) -> None:
        """Drive (or, with ``teleport``, place) every tool part at the tool ``pose``."""
        for h, PT in zip(self.parts, self.tool.part_poses(pose, width), strict=True):
            pos, quat = pose_to_pos_quat(PT)
            self.scene.drive_kinematic(h, pos, quat, teleport=teleport)

    def _drive_to(self, T: np.ndarray, width: float) -> None:
        """One control period: interpolate position and opening over the substeps."""
        a = np.arange(1, self.substeps + 1) / self.substeps
        p0, p1 = self.pose[:3, 3], T[:3, 3]
        before = self._points()
        for s in a:
            pose = T.copy()
            pose[:3, 3] = p0 + s * (p1 - p0)
            self._set_parts(pose, self.width + s * (width - self.width))
            self._step()
        self.pose = T.copy()
        self.width = width
        now = self._points()
        reason = B.instability(now, before, self._first, self._extent0, self.control_dt)
        if reason:
            raise SceneFault(f"simulation unstable ({reason}) at step {self.steps}")


def true_cameras(
    capture: Path, rig: dict[str, Any], where: str
) -> tuple[dict[str, CameraInfo], dict[str, np.ndarray]]:
    """The cameras of rendered rig capture ``capture`` and their true poses
    (``ground_truth.json``), for a rig file ``rig`` (named ``where``) calibrated from it:
    what a simulated scene is rendered through, while perception uses the calibration."""
    from more.calib.rig import check_rig_matches
    from more.core.capture import open_capture

    cap = open_capture(capture, check_images=False)
    check_rig_matches(cap, rig, where)
    truth = cap.ground_truth()
    if truth is None or "cameras" not in truth:
        raise MoreError(f"{capture}: no ground_truth.json (the true camera poses); render it "
                        "with more sim render-rig")  # fmt: skip
    poses = {s: np.asarray(truth["cameras"][s]["T_world_cam"], float) for s in cap.cameras}
    return dict(cap.cameras), poses


def check_oracle_task(task: Task) -> None:
    """Refuse a deformable task for the oracle (:class:`SimOracle` replays rigid scenes)."""
    if task.regime != "rigid_np":
        raise MoreError(f"the oracle replays rigid scenes only; task {task.name} is deformable")


class SimOracle:
    """The simulator as the world model: each candidate is played from a saved state.

    pybullet's ``saveState`` does not cover FEM nodes, so the oracle serves rigid tasks.
    """

    def __init__(self, driver: SimDriver) -> None:
        check_oracle_task(driver.task)
        self.d = driver
        self.route: int | None = None

    def gate(self, obj_hist: np.ndarray, tool_hist: np.ndarray) -> np.ndarray | None:
        return None

    def predict(self, obj_hist: np.ndarray, cands: Candidates) -> np.ndarray:
        d = self.d
        c = d.scene.client
        out = np.empty((len(cands.start), cands.poses.shape[1], d.object_points, 3))
        saved_pose, saved_width, saved_steps = d.pose.copy(), d.width, d.steps
        state = c.saveState()
        try:
            for b in range(len(cands.start)):
                c.restoreState(stateId=state)
                d.pose, d.width = cands.start[b].copy(), float(cands.widths[b, 0])
                d._set_parts(d.pose, d.width, teleport=True)
                for k in range(cands.poses.shape[1]):
                    try:
                        d._drive_to(cands.poses[b, k], float(cands.widths[b, k]))
                    except SceneFault:
                        out[b, k:] = np.nan
                        break
                    out[b, k] = d._points()
        finally:
            c.restoreState(stateId=state)
            c.removeState(state)
            d.pose, d.width, d.steps = saved_pose, saved_width, saved_steps
            d._set_parts(d.pose, d.width, teleport=True)
        return np.nan_to_num(out, nan=1e3)


def visual_world(
    c: Any, verts: np.ndarray, faces: np.ndarray, tool: A.ToolAsset, part_T: list[np.ndarray]
) -> int:
    """Reset pybullet client ``c`` to a visual copy of a scene (the physics bodies have no
    visual shapes): the table, the object's current mesh and the tool's parts at
    ``part_T``. Returns the object's body id."""
    import pybullet as p

    c.resetSimulation()
    table = c.createVisualShape(p.GEOM_BOX, halfExtents=[1.0, 1.0, 0.025],
                                rgbaColor=[0.55, 0.5, 0.45, 1])  # fmt: skip
    c.createMultiBody(0, -1, table, basePosition=[0.0, 0.0, -0.025])
    vis = c.createVisualShape(p.GEOM_MESH, vertices=verts.tolist(),
                              indices=np.asarray(faces).reshape(-1).tolist(),
                              rgbaColor=[0.8, 0.4, 0.2, 1])  # fmt: skip
    obj = int(c.createMultiBody(0, -1, vis))
    for part, T in zip(tool.parts, part_T, strict=True):
        m = part.mesh()
        m.apply_transform(np.linalg.inv(np.asarray(part.T_tool_part)))
        v = c.createVisualShape(p.GEOM_MESH, vertices=m.vertices.tolist(),
                                indices=m.faces.reshape(-1).tolist(),
                                rgbaColor=[0.3, 0.3, 0.8, 1])  # fmt: skip
        pos, quat = pose_to_pos_quat(T)
        c.createMultiBody(0, -1, v, basePosition=pos, baseOrientation=quat)
    return obj


class RigPerception:
    """Render the calibrated rig's cameras at their true poses, fuse through the rig file."""

    def __init__(self, cfg: SimDriverConfig) -> None:
        import pybullet as p
        import pybullet_utils.bullet_client as bc

        from more.calib.rig import read_rig, rig_cameras

        assert cfg.rig is not None and cfg.rig_capture is not None
        rig = read_rig(cfg.rig)
        if rig.get("world") != "robot":
            raise MoreError(
                f"{cfg.rig}: world is {rig.get('world')!r}; rendered perception needs a rig "
                "calibrated in the robot's frame (more calib rig --world robot)"
            )
        self.true_cams, self.true_poses = true_cameras(cfg.rig_capture, rig, str(cfg.rig))
        self.cams, self.poses = rig_cameras(rig, str(cfg.rig))
        self.points = cfg.object_points
        self.seed = cfg.seed
        with quiet_stdout():  # pybullet prints its argv on connecting
            self.client: Any = bc.BulletClient(connection_mode=p.DIRECT)
        self.track: Track | None = None

    def observe(
        self, verts: np.ndarray, faces: np.ndarray, tool: A.ToolAsset, part_T: list[np.ndarray],
        step: int,
    ) -> np.ndarray:  # fmt: skip
        from more.calib.fusion import FuseOptions, Track, fuse
        from more.sim import render as R

        c = self.client
        obj = visual_world(c, verts, faces, tool, part_T)
        opts = R.RenderOptions(supersample=1)
        rng = np.random.default_rng([self.seed, 11, step])
        views = []
        for s, cam in self.true_cams.items():
            _, depth, label = R.render_pybullet_view(
                c, cam, self.true_poses[s], {obj: 1}, opts, rng
            )
            views.append((self.cams[s], self.poses[s], depth, label == 1))
        try:
            fused = fuse(views, FuseOptions(points=self.points, workspace=WORKSPACE_CROP))
        except MoreError as exc:
            raise PerceptionLost(f"perception lost: {exc}") from None
        prev = self.track
        self.track = Track.start(fused.points) if prev is None else prev.follow(fused.points)
        return self.track.points

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None

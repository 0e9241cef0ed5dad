"""``more sim render-rig``: render a camera rig's capture folder with its ground truth.

Scenes:

- ``board``: a ChArUco board at random poses on and above the table; frame i is
  board pose i, seen by every camera (a camera may not see the board in a frame);
- ``board-on-robot``: the board mounted on the flange of pybullet_data's Franka
  Panda (base at the world origin), at random reachable arm configurations; the
  flange pose of each frame is written to ``frames.jsonl`` (``T_base_flange``)
  and the true ``T_flange_board`` to the ground truth;
- ``object``: one to three rigid objects from the sim library on the table,
  a new random arrangement per frame, with per-object masks (label k = object k).

Outputs (see docs/calibration.md): the capture folder of :mod:`more.core.capture`,
``ground_truth.json`` (``{"world": "sim", "cameras": {SERIAL: {"T_world_cam"}},
"board_poses": [...], "objects": {...}}``) and, for board scenes, the
``board.yaml`` used. Frame i depends only on (seed, i), so a crashed run resumes
where it stopped and gives the same images.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from more.calib.board import (
    BOARD_NAME,
    BoardSpec,
    board_image,
    flange_to_board,
    load_spec,
    save_spec,
)
from more.core.capture import CameraInfo, CaptureWriter, read_cameras
from more.core.errors import MoreError
from more.core.folders import check_folder, claim_folder
from more.core.geometry_np import rotation_z
from more.core.io import quiet_stdout, read_json, write_json_atomic
from more.sim import render as R

SCENES = ("board", "board-on-robot", "object")
ROBOT_URDF = "franka_panda/panda.urdf"
FLANGE_LINK = 7
"""panda_link8, the Franka's flange."""


@dataclass
class RenderRigConfig:
    """``more sim render-rig``: render a multi-camera RGB-D capture with ground truth."""

    scene: str
    """board (ChArUco board poses), board-on-robot (the board on a Franka's flange) or
    object (rigid objects on the table)."""
    out: Path
    """Capture folder; created, or resumed if it holds the same rig."""
    cameras: int = 4
    poses: int = 20
    """Frames: board poses, or object arrangements."""
    resolution: str = "1280x720"
    """1280x720 or 848x480 (D455 colour modes)."""
    distortion: str = "inverse_brown_conrady"
    """none, brown_conrady or inverse_brown_conrady (a D455's colour stream)."""
    seed: int = 0
    board: Path | None = None
    """Board spec (YAML) for board scenes; without it the default 8x6 board of 45 mm squares
    (``more calib board`` prints it on A3)."""
    supersample: int = 2
    """Rays per pixel per axis for the colour image (anti-aliasing)."""
    depth_noise: bool = True
    holes: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        if self.scene not in SCENES:
            raise MoreError(f"unknown scene {self.scene!r}; choose one of {', '.join(SCENES)}")
        if self.cameras < 1 or self.poses < 1:
            raise MoreError("--cameras and --poses must be >= 1")
        if self.resolution not in R.D455_INTRINSICS:
            raise MoreError(f"unknown resolution {self.resolution!r}; choose 1280x720 or 848x480")
        if self.distortion not in ("none", "brown_conrady", "inverse_brown_conrady"):
            raise MoreError(f"unknown distortion model {self.distortion!r}")
        if self.supersample < 1:
            raise MoreError("--supersample must be >= 1")


def _rig(cfg: RenderRigConfig) -> tuple[dict[str, CameraInfo], dict[str, np.ndarray]]:
    """The cameras: the same for board and object scenes of one seed; a robot-held board
    is watched from an arc in front of the arm, looking at where the arm holds it."""
    rng = np.random.default_rng([cfg.seed, 0])
    serials = [f"sim{k:03d}" for k in range(cfg.cameras)]
    cams = {s: R.d455_camera(cfg.resolution, cfg.distortion, rng) for s in serials}
    if cfg.scene == "board-on-robot":
        layout = R.sample_camera_poses(
            cfg.cameras, rng, (0.5, 0.0, 0.2), (0.6, 0.75), (0.35, 0.5), np.radians(200)
        )
    else:
        layout = R.sample_camera_poses(cfg.cameras, rng)
    poses = dict(zip(serials, layout, strict=True))
    return cams, poses


MAX_DRAWS = 20
"""Objects drawn for one place before a mesh that does not load is an error (a
pybullet_data without the meshes would draw for ever)."""
SETTINGS_NAME = "render_rig.json"
"""A rendered capture's settings, beside its frames (see :func:`render_rig`)."""


def render_rig(cfg: RenderRigConfig) -> Path:
    cams, T_world_cam = _rig(cfg)
    board = cfg.scene in ("board", "board-on-robot")
    spec = load_spec(cfg.board) if board and cfg.board is not None else BoardSpec()
    check_folder(cfg.out, "capture")
    if (cfg.out / "cameras.json").is_file() and read_cameras(cfg.out).keys() != cams.keys():
        raise MoreError(f"{cfg.out} holds a capture of other cameras; choose another --out")
    # What the frames were rendered with (all but --poses, which a resume may raise): a
    # resume with another scene, board or render option would mix two captures in one.
    made = {"scene": cfg.scene, "seed": cfg.seed, "cameras": cfg.cameras,
            "resolution": cfg.resolution, "distortion": cfg.distortion,
            "board": spec.to_json() if board else None, "supersample": cfg.supersample,
            "depth_noise": cfg.depth_noise, "holes": cfg.holes}  # fmt: skip
    record = cfg.out / SETTINGS_NAME
    if record.is_file():
        before = read_json(record, "a rendered capture's settings")
        differ = sorted(k for k in made if before.get(k) != made[k])
        if differ:
            raise MoreError(
                f"{cfg.out} was rendered with other settings ({', '.join(differ)} differ); "
                "rerun with those to add frames, or choose another --out"
            )
    elif (cfg.out / "cameras.json").is_file():  # rendered before settings were kept
        old = read_json(cfg.out / "ground_truth.json", "ground truth") if (
            cfg.out / "ground_truth.json").is_file() else {}  # fmt: skip
        if isinstance(old, dict) and old.get("scene", cfg.scene) != cfg.scene:
            raise MoreError(f"{cfg.out} holds a {old['scene']} capture; choose another --out")
    writer = CaptureWriter(claim_folder(cfg.out, "capture"), cams)
    write_json_atomic(record, made)
    opts = R.RenderOptions(cfg.supersample, cfg.depth_noise, cfg.holes)
    truth: dict[str, Any] = {
        "world": "sim",
        "scene": cfg.scene,
        "cameras": {s: {"T_world_cam": T.tolist()} for s, T in T_world_cam.items()},
    }
    todo = range(writer.next_index, cfg.poses)
    bar = tqdm(total=cfg.poses, initial=writer.next_index, desc=f"render {cfg.scene}",
               unit="frame", disable=not cfg.progress)  # fmt: skip
    if cfg.scene == "board":
        save_spec(spec, cfg.out / BOARD_NAME)
        boards = R.sample_board_poses(cfg.poses, spec, np.random.default_rng([cfg.seed, 1]))
        truth["board_poses"] = [T.tolist() for T in boards]
        truth["board"] = spec.to_json()
        writer.write_ground_truth(truth)
        tex = board_image(spec, R.TEXTURE_PX_PER_M)
        rays = {s: R.camera_rays(c, cfg.supersample) for s, c in cams.items()}
        for i in todo:
            rng = np.random.default_rng([cfg.seed, 2, i])
            color, depth, masks = {}, {}, {}
            for s, cam in cams.items():
                color[s], depth[s], masks[s] = R.render_board_view(
                    cam, T_world_cam[s], spec, boards[i], opts, rng, tex, rays[s]
                )
            writer.write_frame(i, color, depth, masks, stamps=_stamps(cams, i))
            bar.update(1)
    elif cfg.scene == "board-on-robot":
        save_spec(spec, cfg.out / BOARD_NAME)
        truth["board"] = spec.to_json()
        truth.update(_render_robot(cfg, cams, T_world_cam, writer, opts, todo, bar, spec))
        writer.write_ground_truth(truth)
    else:
        truth["objects"] = _render_objects(cfg, cams, T_world_cam, writer, opts, todo, bar)
        writer.write_ground_truth(truth)
    bar.close()
    return cfg.out


def _stamps(cams: dict[str, CameraInfo], i: int) -> dict[str, tuple[float, float]]:
    return {s: (i / 30.0, i / 30.0) for s in cams}


def _render_objects(
    cfg: RenderRigConfig,
    cams: dict[str, CameraInfo],
    T_world_cam: dict[str, np.ndarray],
    writer: CaptureWriter,
    opts: R.RenderOptions,
    todo: range,
    bar: tqdm,
) -> dict[str, Any]:
    import pybullet as p
    import pybullet_utils.bullet_client as bc

    from more.sim import assets as A
    from more.sim.scene import pose_to_pos_quat

    frames: dict[str, Any] = {}
    ids = A.object_ids("rigid", "all")
    with quiet_stdout():  # pybullet echoes its argv on connecting
        client = bc.BulletClient(connection_mode=p.DIRECT)
    try:
        for i in range(cfg.poses):  # every frame's truth, rendered or not (resume)
            rng = np.random.default_rng([cfg.seed, 3, i])
            client.resetSimulation()
            table = client.createVisualShape(
                p.GEOM_BOX, halfExtents=[1.0, 1.0, 0.025], rgbaColor=[0.55, 0.5, 0.45, 1]
            )
            client.createMultiBody(0, -1, table, basePosition=[0.0, 0.0, -0.025])
            labels, objs = {}, {}
            n = int(rng.integers(1, 4))
            spots = [np.array([0.5, 0.0])] + [
                np.array([0.5, 0.0]) + rng.uniform(-0.15, 0.15, 2) for _ in range(n - 1)
            ]
            for k in range(n):
                for tries in range(MAX_DRAWS):  # a mesh that does not load: draw again
                    try:
                        asset = A.load_rigid(str(rng.choice(ids)))
                        break
                    except MoreError:  # (random_urdfs/168 is all NaN vertices)
                        if tries == MAX_DRAWS - 1:
                            raise
                yaw = rng.uniform(-np.pi, np.pi)
                T = np.eye(4)
                T[:3, :3] = rotation_z(yaw)
                T[:3, 3] = [*spots[k], asset.half_height]
                mesh = asset.surface
                colour = [*rng.uniform(0.2, 0.9, 3).tolist(), 1.0]
                vis = client.createVisualShape(
                    p.GEOM_MESH,
                    vertices=mesh.vertices.tolist(),
                    indices=mesh.faces.reshape(-1).tolist(),
                    rgbaColor=colour,
                )
                pos, quat = pose_to_pos_quat(T)
                body = client.createMultiBody(0, -1, vis, basePosition=pos, baseOrientation=quat)
                labels[body] = k + 1
                objs[f"obj{k + 1}"] = {"id": asset.id, "label": k + 1, "T_world_obj": T.tolist()}
            frames[str(i)] = objs
            if i not in todo:
                continue
            color, depth, masks = {}, {}, {}
            for s, cam in cams.items():
                color[s], depth[s], masks[s] = R.render_pybullet_view(
                    client, cam, T_world_cam[s], labels, opts, rng
                )
            writer.write_frame(i, color, depth, masks, stamps=_stamps(cams, i))
            bar.update(1)
    finally:
        client.disconnect()
    return {"frames": frames}


def board_on_arm_view(
    client: Any, cam: CameraInfo, T_world_cam: np.ndarray, spec: BoardSpec,
    T_world_board: np.ndarray, supersample: int, tex: np.ndarray, rays: Any,
    opts: R.RenderOptions, rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """One view of the ray-cast table and board with the arm of pybullet ``client`` in
    front where it is nearer: ``(rgb, depth mm, board mask)``."""
    grey, d_board, lab = R.board_raw(cam, T_world_cam, spec, T_world_board, supersample, tex,
                                     rays)  # fmt: skip
    arm_rgb, d_arm, _ = R.pybullet_raw(client, cam, T_world_cam, supersample, ids=False)
    arm = d_arm < d_board
    rgb = np.where(arm[..., None], arm_rgb, R.grey_to_rgb(grey))
    return R.finish(rgb, np.where(arm, d_arm, d_board), np.where(arm, 0, lab), opts, rng)


def _render_robot(
    cfg: RenderRigConfig,
    cams: dict[str, CameraInfo],
    T_world_cam: dict[str, np.ndarray],
    writer: CaptureWriter,
    opts: R.RenderOptions,
    todo: range,
    bar: tqdm,
    spec: BoardSpec,
) -> dict[str, Any]:
    import pybullet as p
    import pybullet_data
    import pybullet_utils.bullet_client as bc

    T_fb = flange_to_board(spec)
    tex = board_image(spec, R.TEXTURE_PX_PER_M)
    rays = {s: R.camera_rays(c, cfg.supersample) for s, c in cams.items()}
    with quiet_stdout():  # pybullet echoes its argv on connecting
        client = bc.BulletClient(connection_mode=p.DIRECT)
    boards, flanges = [], []
    try:
        robot = client.loadURDF(
            str(Path(pybullet_data.getDataPath()) / ROBOT_URDF), useFixedBase=True
        )
        joints = [j for j in range(client.getNumJoints(robot))
                  if client.getJointInfo(robot, j)[2] == p.JOINT_REVOLUTE]  # fmt: skip
        for i in range(cfg.poses):
            rng = np.random.default_rng([cfg.seed, 4, i])
            lo, hi = np.array([-0.08, -0.12, -0.05]), np.array([0.08, 0.12, 0.08])
            target = np.array([0.5, 0.0, 0.4]) + rng.uniform(lo, hi)
            # The board faces one of the cameras, give or take 25 degrees: the flange's z
            # (the printed side's normal) points from the board towards that camera.
            eye = T_world_cam[str(rng.choice(list(cams)))][:3, 3]
            towards = R.look_at(target, eye)[:3, :3]
            quat = _quat_xyzw(towards @ R.random_rotation(rng, np.radians(25.0)))
            q = client.calculateInverseKinematics(
                robot, FLANGE_LINK, target.tolist(), quat, maxNumIterations=200
            )
            for j, angle in zip(joints, q, strict=False):
                client.resetJointState(robot, j, angle)
            st = client.getLinkState(robot, FLANGE_LINK, computeForwardKinematics=True)
            T_bf = np.eye(4)
            T_bf[:3, :3] = np.asarray(client.getMatrixFromQuaternion(st[5])).reshape(3, 3)
            T_bf[:3, 3] = st[4]
            flanges.append(T_bf)
            boards.append(T_bf @ T_fb)
            if i not in todo:
                continue
            color, depth, masks = {}, {}, {}
            for s, cam in cams.items():
                color[s], depth[s], masks[s] = board_on_arm_view(
                    client, cam, T_world_cam[s], spec, boards[-1], cfg.supersample, tex, rays[s],
                    opts, rng,
                )  # fmt: skip
            writer.write_frame(i, color, depth, masks, _stamps(cams, i), T_base_flange=T_bf)
            bar.update(1)
    finally:
        client.disconnect()
    return {
        "robot": ROBOT_URDF,
        "T_flange_board": T_fb.tolist(),
        "board_poses": [T.tolist() for T in boards],
        "T_base_flange": [T.tolist() for T in flanges],
    }


def _quat_xyzw(rot: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return [float(v) for v in Rotation.from_matrix(rot).as_quat()]

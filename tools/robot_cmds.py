"""``more run --driver real``: the trials on the xArm, or on its twin.

more run --driver real --robot xarm://192.168.1.200 --rig rig.json --task push-box \
    --ckpt RUN --dry-run --out runs/dry
more run --driver real --robot xarm://192.168.1.200 --rig rig.json --task push-box \
    --ckpt RUN --goal goal.ply --trials 5 --out runs/real
more run --driver real --twin --task push-box --baseline heuristic --trials 2 --out runs/twin

This is where the real driver meets the rest: ``real/`` gets an SDK-shaped arm
(``XArmAPI``, or the twin of ``sim/twin.py``), a frame source (live RealSense
cameras, or the virtual rig the twin renders) and the task's tool geometry (from
the asset library); ``real/`` and ``sim/`` import nothing of each other.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from more.core.errors import MoreError
from more.plan.trials import Factories, RunConfig, run_trials
from more.tools.args import parse

TWIN_CAMERAS = 4
TWIN_FPS = 30
TWIN_WIDTH = 640
"""The default twin rig's D455 mode (640x360): fewer pixels to render each period than
848x480; at 424x240 the fused box fell below 512 points in one of two trials."""


@dataclass
class RealRunConfig(RunConfig):
    """``more run --driver real``: the trials on an xArm with RealSense cameras."""

    robot: str | None = None
    """The arm: xarm://IP (its controller's address)."""
    twin: bool = False
    """Run against the arm's twin (a pybullet world behind the SDK's interface) and its
    rendered cameras instead of hardware."""
    dry_run: bool = False
    """Plan and log every step; never command motion (one trial: --trials is set to 1)."""
    tool_mount_m: float = 0.05
    """The task tool's origin, this far out along the flange's axis, metres (T_flange_tool)."""
    segmenter: str = "geometric"
    """How the object is found in each view (real/segment.py)."""
    keep_frames: bool = False
    """Keep every observed frame set as a capture folder, DIR/<task>/frames/trial_NNNN
    (frame i is the trial log's observation i)."""
    clear_error: bool = False
    """Clear an error the arm's controller already reports (a person has checked the
    cell); without it the run is refused, naming the error."""
    sync: bool = False
    """The rig's cameras are hardware-synced (the first camera of the rig is master; needs
    the sync cables). Without it they run free and each frame set takes every camera's
    next frame, up to a period apart (real/realsense.py, match_tolerance)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.driver != "real":
            raise MoreError(f"--driver real and --driver {self.driver}: give --driver once")
        if self.twin == (self.robot is not None):
            raise MoreError("give the arm: --robot xarm://IP, or --twin (no hardware)")
        if self.robot is not None:
            from more.real.arm import parse_address

            parse_address(self.robot)
            if self.rig is None:
                raise MoreError("a real robot needs --rig RIG.json (more calib rig --world robot)")
            if self.goal is None:  # a dry run plans towards one too
                raise MoreError("a real robot needs --goal cloud.ply (there are no hidden actions)")
        from more.real.segment import check_segmenter

        check_segmenter(self.segmenter)  # before anything is connected
        if not 0.0 <= self.tool_mount_m <= 0.3:
            raise MoreError(f"--tool-mount-m {self.tool_mount_m} is outside 0..0.3 m")
        if self.perception != "ground-truth":
            raise MoreError("--perception is the simulator's; the real driver sees through --rig")


def _scaled(cam: Any, width: int) -> Any:
    """A D455's smaller mode (640x360, 424x240): the 848x480 intrinsics scaled, pixel
    centres kept. The twin renders every control period, so its default rig renders
    fewer pixels."""
    f = width / cam.width
    K = cam.K.copy()
    K[:2, :2] *= f
    K[:2, 2] = (K[:2, 2] + 0.5) * f - 0.5
    return dataclasses.replace(cam, width=width, height=round(cam.height * f), K=K)


def _rig(cfg: RealRunConfig) -> tuple[dict[str, Any], dict[str, tuple[Any, np.ndarray]]]:
    """The rig perception uses, and the cameras (true poses) a twin renders."""
    from more.calib.rig import read_rig, rig_cameras

    if cfg.rig_capture is not None and cfg.rig is None:
        raise MoreError("--rig-capture needs --rig, the rig file calibrated from that capture")
    if cfg.rig is None:  # a twin without a calibrated rig: an ideal one
        from more.sim import render as R

        rng = np.random.default_rng([cfg.seed, 21])
        serials = [f"twin{k}" for k in range(TWIN_CAMERAS)]
        poses = R.sample_camera_poses(TWIN_CAMERAS, rng)
        cams = {s: _scaled(R.d455_camera("848x480", "inverse_brown_conrady", rng), TWIN_WIDTH)
                for s in serials}  # fmt: skip
        entries = {s: {**cams[s].to_json(), "T_world_cam": P.tolist()}
                   for s, P in zip(serials, poses, strict=True)}  # fmt: skip
        rig = {"world": "robot", "cameras": entries}
    else:
        rig = read_rig(cfg.rig)
    if rig.get("world") != "robot":
        raise MoreError(
            f"{cfg.rig}: world is {rig.get('world')!r}; the robot needs a rig calibrated in "
            "its base frame (more calib rig --world robot)"
        )
    cams, poses = rig_cameras(rig, str(cfg.rig))
    if cfg.rig_capture is not None and not cfg.twin:
        raise MoreError("--rig-capture gives the twin its cameras' true poses; a real robot's "
                        "cameras are where they are (drop it)")  # fmt: skip
    if cfg.twin and cfg.rig_capture is not None:
        # render at the true poses, perceive at the calibrated
        from more.sim.driver import true_cameras

        _, poses = true_cameras(cfg.rig_capture, rig, str(cfg.rig))
    return rig, {s: (cams[s], poses[s]) for s in cams}


def real_factories(cfg: RealRunConfig) -> Factories:
    from more.real.arm import XArm, XArmConfig, mount, open_xarm
    from more.real.driver import RealDriver, RealDriverConfig
    from more.real.perception import Perception, PerceptionOptions
    from more.real.safety import MAX_GRIPPER_WIDTH_M
    from more.real.segment import make_segmenter
    from more.sim import assets as A
    from more.sim import bodies as B
    from more.sim.tasks import get_task

    task = get_task(cfg.task, cfg.object, cfg.tool)
    tool = A.load_tool(task.tool_id)
    local, owner = A.tool_samples(tool.id, cfg.tool_points)

    def tool_points(T: np.ndarray, width: float) -> np.ndarray:
        return B.tool_points_world(tool.part_poses(T, width), local, owner)

    rig, cameras = _rig(cfg)
    # The tool's extreme points (its meshes' vertices, not the model's sparse samples) at
    # every opening it may use, for the safety layer's table floor.
    openings = (0.0, MAX_GRIPPER_WIDTH_M) if task.prehensile else (0.0,)
    shape = np.concatenate([tool.vertices(w) for w in openings])
    arm_cfg = XArmConfig(T_flange_tool=mount(cfg.tool_mount_m), gripper=task.prehensile,
                         realtime=not cfg.twin, tool_points=shape,
                         clear_error=cfg.clear_error, motion=not cfg.dry_run)  # fmt: skip

    def driver(seed: int) -> RealDriver:
        keep = cfg.out / cfg.task / "frames" / f"trial_{seed:04d}" if cfg.keep_frames else None
        drv_cfg = RealDriverConfig(cfg.object_points, cfg.tool_points, task.prehensile,
                                   cfg.dry_run, lockstep=cfg.twin, frames_out=keep)  # fmt: skip
        seg = make_segmenter(cfg.segmenter)  # a model that fails to load: before the arm
        stack = contextlib.ExitStack()
        try:
            if cfg.twin:
                from more.real.realsense import VirtualSource
                from more.sim.twin import TwinArm

                twin = stack.enter_context(TwinArm(task, seed, arm_cfg.T_flange_tool))
                for s, (cam, T) in cameras.items():
                    twin.add_camera(s, cam, T)
                sdk: Any = twin
                frames: Any = VirtualSource({s: c for s, (c, _) in cameras.items()},
                                            twin.render, fps=TWIN_FPS)  # fmt: skip
            else:
                from more.real.realsense import LiveSource, StreamSettings

                assert cfg.robot is not None
                sdk = open_xarm(cfg.robot)
                frames = LiveSource(list(cameras), StreamSettings(sync=cfg.sync))
            stack.callback(frames.close)
            arm = stack.enter_context(XArm(sdk, arm_cfg, log=print if cfg.progress else None))
            opts = PerceptionOptions(points=cfg.object_points, follow=True)
            perception = Perception(rig, seg, opts)
            return RealDriver(arm, frames, perception.observe, tool_points, drv_cfg,
                              resources=stack)  # fmt: skip
        except BaseException:
            stack.close()
            raise

    def goal(seed: int) -> np.ndarray:
        if not cfg.twin:
            raise MoreError("a real robot needs --goal cloud.ply (there are no hidden actions)")
        from more.sim.driver import SimDriverConfig
        from more.sim.tasks import make_goal

        return make_goal(SimDriverConfig(task, seed, object_points=cfg.object_points,
                                         tool_points=cfg.tool_points))  # fmt: skip

    return Factories(driver, goal, None)


def run_real(argv: list[str]) -> int:
    cfg = parse(RealRunConfig, argv, "more run --driver real")
    if cfg.dry_run:
        cfg = dataclasses.replace(cfg, trials=1)
    if cfg.goal is not None:  # before any arm or camera is touched
        from more.plan.trials import read_goal
        from more.real.safety import SafetyLimits

        SafetyLimits().check_goal(read_goal(cfg.goal), f"--goal {cfg.goal}")
    res = run_trials(cfg, real_factories(cfg))
    where = "twin" if cfg.twin else cfg.robot
    print(
        f"{cfg.task} on {where}: {res['trials']} trials, "
        f"success {res['success_rate'] * 100:.0f} %, "
        f"final CD mean {res['final_cd_mean'] * 1e3:.1f} mm; logs in {cfg.out / cfg.task}"
    )
    return 0


HAND_EYE_CAMERAS = 4
LIVE_SETTLE_SETS = 3
"""Live cameras: frame sets read at each pose, the last one written (0.1 s at 30 fps;
the camera's queue still holds frames of the move)."""


def hand_eye_twin_rig(seed: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The twin's cameras for a hand-eye session (848x480 D455s): on an arc on the
    table's far side, facing the robot, where ``BoardPoses`` turns the board."""
    from more.sim import render as R

    rng = np.random.default_rng([seed, 22])
    serials = [f"twin{k}" for k in range(HAND_EYE_CAMERAS)]
    cams = {s: R.d455_camera("848x480", "inverse_brown_conrady", rng) for s in serials}
    layout = R.sample_camera_poses(HAND_EYE_CAMERAS, rng, (0.5, 0.0, 0.2), (0.6, 0.75),
                                   (0.35, 0.5), np.radians(200))  # fmt: skip
    return cams, dict(zip(serials, layout, strict=True))


def record_hand_eye(cfg: Any) -> Any:
    """``more real record --robot xarm://IP | --twin --board-on-flange``: the arm (or its
    twin, with its rendered cameras) takes the board through the session's poses. The
    twin's capture also holds ``board.yaml`` and its true rig (``ground_truth.json``)."""
    from more.real.arm import XArm, XArmConfig, mount, open_xarm
    from more.real.handeye import BoardPoses, board_tool_points
    from more.real.handeye import record_hand_eye as record
    from more.real.record import check_kept_recordings, check_out, kept_recordings

    # Every input first: enabling the arm (and --clear-error) is the last step before
    # it moves, never a step before a refusal.
    check_out(cfg)
    poses = BoardPoses(n=cfg.poses, seed=cfg.seed)
    # The board is the arm's tool here: its corners are speed-limited and kept off the table.
    board = board_tool_points(mount())
    arm_cfg = XArmConfig(realtime=not cfg.twin, clear_error=cfg.clear_error, tool_points=board)
    if not cfg.twin:
        from more.real.realsense import LiveSource, check_serials

        check_kept_recordings(cfg)
        check_serials(list(cfg.serials), cfg.settings)
        keep = kept_recordings(cfg)  # made before the arm: nothing fails after it is enabled
        sdk = open_xarm(cfg.robot)  # within 5 s, one line, when nothing answers
        with XArm(sdk, arm_cfg) as arm:
            with LiveSource(list(cfg.serials), cfg.settings, record_to=keep) as src:
                return record(src, arm, cfg, poses, LIVE_SETTLE_SETS)
    from more.calib.board import BoardSpec, flange_to_board, save_spec
    from more.core.io import write_json_atomic
    from more.real.realsense import VirtualSource
    from more.sim.twin import TwinArm

    spec = BoardSpec()
    T_fb = flange_to_board(spec)
    cams, true_poses = hand_eye_twin_rig(cfg.seed)
    with TwinArm(T_flange_tool=arm_cfg.T_flange_tool) as twin, XArm(twin, arm_cfg) as arm:
        for s, cam in cams.items():
            twin.add_camera(s, cam, true_poses[s])
        twin.add_board(spec, T_fb)
        with VirtualSource(cams, twin.render, fps=cfg.fps) as src:
            res = record(src, arm, cfg, poses)
    save_spec(spec, cfg.out / "board.yaml")
    write_json_atomic(cfg.out / "ground_truth.json", {
        "world": "sim", "T_flange_board": T_fb.tolist(),
        "cameras": {s: {"T_world_cam": T.tolist()} for s, T in true_poses.items()},
    })  # fmt: skip
    return res

"""RealDriver against the twin: fuzzed plans, perception loss, faults, dry run."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from more.core.errors import MoreError
from more.plan.driver import DriverFault, Observation, PerceptionLost, Trajectory
from more.real import arm as A
from more.real.driver import RealDriver, RealDriverConfig
from more.real.realsense import FrameSet
from more.real.safety import SafetyLimits
from more.sim.twin import ERROR_KINEMATIC, TwinArm
from tests.real.timing import stamp_servo_commands

FUZZ_PLANS = 10_000


class Ticks:
    """A frame source that always has a complete (empty) frame set: the fuzz is about
    the arm's boundary, and perception is not called by ``execute``."""

    def __init__(self) -> None:
        self.i = 0
        self.cameras: dict[str, object] = {}

    def next(self) -> FrameSet:
        self.i += 1
        return FrameSet(self.i, {}, ())

    def close(self) -> None:
        pass


def _tool(T: np.ndarray, width: float) -> np.ndarray:
    return np.repeat(np.asarray(T)[None, :3, 3], 100, axis=0)


def _no_perception(fs: object) -> np.ndarray:
    raise AssertionError("the fuzz must not observe")


def hostile_plans(
    rng: np.random.Generator, start: np.ndarray, n: int
) -> Iterator[tuple[str, object, object]]:
    """``(kind, poses, widths)``: random walks, jumps, far outside the box, too fast,
    non-finite, wrong shapes, non-rotations, bad widths."""
    kinds = ["walk", "walk", "fast", "jump", "outside", "nan", "inf", "shape", "rotation",
             "widths", "empty", "scalar"]  # fmt: skip
    for i in range(n):
        kind = kinds[i % len(kinds)]
        k = int(rng.integers(1, 5))
        P = np.repeat(start[None], k, axis=0)
        R = Rotation.from_rotvec(rng.normal(0, 0.1, (k, 3))).as_matrix()
        P[:, :3, :3] = R @ start[:3, :3]
        step = {"walk": 0.004, "fast": 0.05, "jump": 0.5, "outside": 0.0}.get(kind, 0.004)
        P[:, :3, 3] = start[:3, 3] + np.cumsum(rng.normal(0, step, (k, 3)), axis=0)
        W: object = None
        if kind == "outside":
            P[:, :3, 3] += rng.choice([-1.0, 1.0], 3) * rng.uniform(0.5, 5.0, 3)
        elif kind in ("nan", "inf"):
            P[int(rng.integers(k)), int(rng.integers(3)), int(rng.integers(4))] = (
                np.nan if kind == "nan" else rng.choice([np.inf, -np.inf])
            )
        elif kind == "shape":
            yield kind, P[:, :3, :], W
            continue
        elif kind == "rotation":
            P[0, :3, :3] *= rng.uniform(1.1, 3.0)
        elif kind == "widths":
            W = rng.choice([-1.0, 0.5, np.nan, 1e9], k)
        elif kind == "empty":
            yield kind, np.empty((0, 4, 4)), W
            continue
        elif kind == "scalar":
            yield kind, float(rng.normal()), W
            continue
        yield kind, P, W


def check_sdk_calls(twin: TwinArm, T_flange_tool: np.ndarray, lim: SafetyLimits) -> int:
    """Every servo command the twin received: finite, in the box, under the speed,
    acceleration and rotation-speed limits. Returns how many there were."""
    servo = [c for c in twin.calls if c.name == "set_servo_cartesian" and c.code == 0]
    mv = np.asarray([c.args[0] for c in servo], dtype=np.float64)
    assert np.isfinite(mv).all()
    T = np.stack([A.pose_from_sdk(v) @ T_flange_tool for v in mv])
    x = T[:, :3, 3]
    assert np.all(x >= np.asarray(lim.workspace_min) - 1e-6)
    assert np.all(x <= np.asarray(lim.workspace_max) + 1e-6)
    dt = twin.dt
    t = np.asarray([c.t for c in servo])
    # One command per period; a gap is a command the twin refused (a kinematic stop),
    # after which the arm starts again from rest.
    for seg in np.split(np.arange(len(servo)), np.flatnonzero(np.diff(t) > 1.5 * dt) + 1):
        if len(seg) < 2:
            continue
        v = np.diff(x[seg], axis=0) / dt
        assert np.linalg.norm(v, axis=1).max() <= lim.max_speed * (1 + 1e-6)
        if len(seg) > 2:
            acc = np.linalg.norm(np.diff(v, axis=0), axis=1) / dt
            assert acc.max() <= lim.max_acc * (1 + 1e-4)  # 1e-4: the SDK's mm and degrees
        rot = Rotation.from_matrix(T[seg, :3, :3])
        turn = (rot[:-1].inv() * rot[1:]).magnitude()
        assert turn.max() <= lim.max_rot_speed * dt * (1 + 1e-4)
    # Every gripper command within the gripper's range (the hostile widths included).
    grip = [A.width_from_sdk(c.args[0]) for c in twin.calls
            if c.name == "set_gripper_position" and c.code == 0]  # fmt: skip
    assert all(0.0 <= w <= lim.max_width + 1e-9 for w in grip)
    return len(servo)


@pytest.mark.parametrize(
    "plans", [1_000, pytest.param(FUZZ_PLANS, marks=pytest.mark.slow)], ids=["1k", "10k"]
)
def test_fuzzed_plans_never_reach_the_sdk_unsafe(plans: int) -> None:
    """``plans`` (10,000 in CI) random or hostile plans through RealDriver.execute against the twin
    (arm only: nothing refused steps physics). Then the same kinds straight into the
    backend's stream, past the planner's clip, so the safety layer stands alone."""
    t0 = time.perf_counter()
    # The fuzz is about what reaches the SDK, not the watchdog (its own test times it):
    # an unpaced twin on shared cores may stall a few periods of wall time.
    cfg = A.XArmConfig(realtime=False, watchdog_periods=40, gripper=True)
    with TwinArm(T_flange_tool=cfg.T_flange_tool) as twin, A.XArm(twin, cfg) as arm:
        driver = RealDriver(arm, Ticks(), _no_perception, _tool, RealDriverConfig(lockstep=True))
        rng = np.random.default_rng(22)
        refused: dict[str, int] = {}
        stops = 0
        for i, (kind, P, W) in enumerate(hostile_plans(rng, driver.pose, plans)):
            target = arm if i % 5 == 4 else None  # every fifth straight into the backend
            try:
                if target is None:
                    driver.execute(Trajectory(P, W))
                else:
                    arm.stream(P, W)
                    driver.pose = arm.tool_pose()
            except MoreError:
                if arm.stopped is not None:
                    # Only the arm's own reach may stop it (a tilted tool near the base
                    # asks for a wrist flip); never the controller's box or speed limits.
                    assert twin.error_code == ERROR_KINEMATIC, arm.stopped
                    stops += 1
                    arm.recover()
                    driver.pose = arm.tool_pose()
                else:
                    refused[kind] = refused.get(kind, 0) + 1
        sent = check_sdk_calls(twin, cfg.T_flange_tool, cfg.safety)
        assert stops < plans // 20  # the reach is the exception, not the rule
    hostile = {"nan", "inf", "shape", "rotation", "empty", "scalar"}
    # Bad widths are refused where one is not a number, else clipped (checked above).
    assert set(refused) - {"widths"} == hostile
    assert sent > plans  # the accepted plans did move the arm
    # The widths did reach the gripper, the hostile ones clipped to both ends of its range.
    grips = [A.width_from_sdk(c.args[0]) for c in twin.calls if c.name == "set_gripper_position"]
    assert len(grips) > plans // 100
    assert min(grips) == pytest.approx(0.0) and max(grips) == pytest.approx(cfg.safety.max_width)
    took = time.perf_counter() - t0
    print(f"fuzz: {plans} plans, {sent} servo commands, {stops} kinematic stops, {took:.1f} s")


def test_closing_holds_the_arm_first_whatever_the_cameras_do() -> None:
    """Closing the cameras raises: the arm was already held (state 4) and the driver's
    resources (the arm's own exit) still closed."""

    class BrokenCameras(Ticks):
        def close(self) -> None:
            states.append(twin.state)
            raise RuntimeError("the camera thread is wedged")

    states: list[int] = []
    cfg = A.XArmConfig(realtime=False)
    closed: list[str] = []
    with TwinArm(T_flange_tool=cfg.T_flange_tool) as twin:
        arm = A.XArm(twin, cfg).__enter__()
        stack = contextlib.ExitStack()
        stack.callback(closed.append, "resources")
        stack.push(arm)
        driver = RealDriver(arm, BrokenCameras(), _no_perception, _tool,
                            RealDriverConfig(lockstep=True), resources=stack)  # fmt: skip
        assert twin.state != A.STATE_STOP
        with pytest.raises(RuntimeError, match="wedged"):
            driver.close()
        assert states == [A.STATE_STOP] and closed == ["resources"] and not twin.connected


def test_a_failing_sdk_stop_still_asks_for_state_4() -> None:
    cfg = A.XArmConfig(realtime=False)
    with TwinArm(T_flange_tool=cfg.T_flange_tool) as twin, A.XArm(twin, cfg) as arm:

        def broken() -> None:
            raise OSError("socket closed")

        twin.emergency_stop = broken
        arm.stop("a test")
        assert twin.state == A.STATE_STOP
        assert any("emergency_stop raised OSError" in e for e in arm.events)


# ------------------------------------------------------------------ perception


@contextlib.contextmanager
def twin_rig(cameras: int, **driver: object) -> Iterator[tuple[TwinArm, RealDriver]]:
    """push-box on the twin, seen by ``cameras`` rendered D455s through the camera code
    (VirtualSource: pyrealsense2 software devices), segmented and fused by Perception."""
    from more.real.perception import Perception
    from more.real.realsense import VirtualSource
    from more.real.segment import GeometricSegmenter
    from more.sim.tasks import get_task

    from .scenes import rig, rig_json

    cams, poses = rig(0)
    cams = dict(list(cams.items())[:cameras])
    rig_file = {**rig_json(cams, poses), "world": "robot"}  # the twin's true camera poses
    cfg = A.XArmConfig(realtime=False, watchdog_periods=10)  # unpaced: see the fuzz
    with TwinArm(get_task("push-box"), seed=0, T_flange_tool=cfg.T_flange_tool) as twin:
        for s in cams:
            twin.add_camera(s, cams[s], poses[s])
        with A.XArm(twin, cfg) as arm, VirtualSource(cams, twin.render, fps=30) as src:
            perception = Perception(rig_file, GeometricSegmenter())
            rd = RealDriver(arm, src, perception.observe, _tool,
                            RealDriverConfig(lockstep=True, **driver))  # fmt: skip
            yield twin, rd


def _surface_rms(twin: TwinArm, points: np.ndarray) -> float:
    import trimesh
    from scipy.spatial import cKDTree

    from more.sim import bodies as B

    verts, faces = B.surface_mesh(twin.driver.scene, twin.driver.body)
    surface = trimesh.Trimesh(verts, faces).sample(40_000)
    d = cKDTree(surface).query(points)[0]
    return float(np.sqrt(np.mean(d**2)))


def _push(driver: RealDriver, n: int) -> Trajectory:
    P = np.repeat(driver.pose[None], n, axis=0)
    P[:, 0, 3] += np.linspace(0.005, 0.005 * n, n)
    return Trajectory(P, None)


@pytest.mark.slow
def test_twin_perception_and_a_camera_dropped_mid_trajectory() -> None:
    """The fused cloud lies on the twin's true object surface (RMS under 3 mm); then a
    camera goes silent mid-trajectory and the arm stops in that same control period."""
    with twin_rig(4) as (twin, driver):
        obs = driver.observe()
        assert obs.object_points.shape == (512, 3)
        assert _surface_rms(twin, obs.object_points) < 0.003
        n0 = twin.servo_count
        twin.misbehave(dropped={"cam1"}, drop_after=n0 + 3)
        with pytest.raises(PerceptionLost, match="cam1"):
            driver.execute(_push(driver, 8))
        ok = [c for c in twin.calls if c.name == "set_servo_cartesian" and c.code == 0]
        assert len(ok) == n0 + 3  # not one command after the period the camera went silent
        assert [c.name for c in twin.calls[-2:]] == ["emergency_stop", "get_state"]


@pytest.mark.slow
def test_object_vanishing_stops_the_arm() -> None:
    with twin_rig(2) as (twin, driver):
        driver.observe()
        driver.execute(_push(driver, 2))
        d = twin.driver
        d.scene.client.resetBasePositionAndOrientation(d.body.handle, [2.0, 2.0, 0.1], [0, 0, 0, 1])
        n = len(twin.calls)
        with pytest.raises(PerceptionLost):
            driver.observe()
        assert [c.name for c in twin.calls[n:]] == ["emergency_stop", "get_state"]
        with pytest.raises(DriverFault, match="stopped"):
            driver.execute(_push(driver, 2))


def test_cameras_going_silent_stop_a_streaming_arm_within_a_period() -> None:
    """Live mode: a reader thread takes frame sets at 60 Hz from software devices; they
    stop coming while the arm streams at 20 Hz in real time. The camera watchdog stops
    the arm one control period after the next frame set was due: at most two commands
    go out after the last frame set."""
    from more.real.realsense import VirtualSource
    from more.sim.render import d455_camera

    cam = d455_camera("848x480", "none")
    colour = np.full((cam.height, cam.width, 3), 128, np.uint8)
    depth = np.full((cam.height, cam.width), 800, np.uint16)
    release = threading.Event()
    delivered: list[float] = []

    def render(i: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        if i >= 40:  # the cable comes out: nothing more, ever
            release.wait(5.0)
            return {}
        time.sleep(1 / 60)
        delivered.append(time.monotonic())
        return {"cam0": (colour, depth)}

    cfg = A.XArmConfig(realtime=True)
    with TwinArm(T_flange_tool=cfg.T_flange_tool) as twin, A.XArm(twin, cfg) as arm:
        sent = stamp_servo_commands(twin)
        real_stop = twin.emergency_stop
        stopped: list[float] = []

        def timed_stop() -> None:
            stopped.append(time.monotonic())
            real_stop()

        twin.emergency_stop = timed_stop
        src = VirtualSource({"cam0": cam}, render, fps=60)
        arrived: list[float] = []

        def next_set() -> FrameSet:
            fs = real_next()
            arrived.append(time.monotonic())
            return fs

        real_next, src.next = src.next, next_set
        driver = RealDriver(arm, src, _no_perception, _tool, RealDriverConfig())
        try:
            while len(delivered) < 3:  # the first frame sets arrive
                time.sleep(0.01)
            with pytest.raises(DriverFault, match=r"cameras silent|no frame set"):
                driver.execute(_push(driver, 40))  # 2 s of motion
        finally:
            release.set()
            driver.close()
    last = arrived[-1]  # when the last frame set reached the driver
    assert len([t for t in sent if t <= last]) >= 10  # it was streaming when they stopped
    assert len(stopped) == 1
    late = stopped[0] - last
    # By construction within dt + 1/60 s (watchdog timeout + poll), computed here from
    # the rule, not read from the driver; 20 % of a period for the scheduling of three
    # threads on two loaded cores.
    assert driver.camera_timeout == pytest.approx(arm.dt + 1 / 60)
    bound = arm.dt + 1 / 60 + 0.2 * arm.dt
    assert late <= bound, f"stopped {late * 1e3:.0f} ms after the last frame set"
    assert len([t for t in sent if t > last]) <= 2


@pytest.mark.slow
def test_dry_run_plans_and_logs_but_never_moves(tmp_path: Path) -> None:
    """Also keeps the observed frame sets as a capture folder (frame i = observation i)."""
    from more.core.capture import open_capture

    with twin_rig(2, dry_run=True, frames_out=tmp_path / "frames") as (twin, driver):
        before = twin.true_object_points()
        obs = driver.observe()
        ex = driver.execute(_push(driver, 6))
        assert np.allclose(driver.pose[:3, 3], ex.poses[-1, :3, 3])
        assert driver.pose[0, 3] - obs.tool_pose[0, 3] == pytest.approx(0.03, abs=1e-3)
        assert any("none sent" in line for line in driver.log)
        assert driver.observe().tool_pose[0, 3] == pytest.approx(driver.pose[0, 3])
        sdk = {c.name for c in twin.calls}
        assert not sdk & {"set_servo_cartesian", "set_gripper_position", "emergency_stop"}
        assert np.array_equal(twin.true_object_points(), before)
    cap = open_capture(tmp_path / "frames")
    assert [f.index for f in cap.frames] == [0, 1] and sorted(cap.serials) == ["cam0", "cam1"]
    assert cap.frames[0].T_base_flange is not None
    assert cap.color("cam0", 1).shape == (480, 848, 3)


# ------------------------------------------------------------------ more run --driver real


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--robot", "xarm://1.2.3"], "not an IPv4 address"),
        (["--robot", "192.168.1.200"], "xarm://IP"),
        (["--twin", "--robot", "xarm://10.0.0.2"], "--robot xarm://IP, or --twin"),
        ([], "--robot xarm://IP, or --twin"),
        (["--robot", "xarm://10.0.0.2"], "needs --rig"),
        (["--twin", "--perception", "rendered"], "sees through --rig"),
    ],
)
def test_bad_real_run_lines_are_one_line(argv: list[str], says: str, tmp_path: Path) -> None:
    from more.tools.plan_cmds import run_cmd

    base = ["--driver", "real", "--task", "push-box", "--baseline", "heuristic", "--out"]
    with pytest.raises(MoreError, match=re.escape(says)) as err:
        run_cmd([*base, str(tmp_path / "out"), *argv])
    assert "\n" not in str(err.value)


def test_a_rig_in_the_board_frame_is_refused(tmp_path: Path) -> None:
    from more.tools.plan_cmds import run_cmd

    from .scenes import rig, rig_json

    cams, poses = rig(0)
    (tmp_path / "rig.json").write_text(json.dumps({**rig_json(cams, poses), "world": "board"}))
    argv = ["--driver", "real", "--twin", "--task", "push-box", "--baseline", "heuristic",
            "--rig", str(tmp_path / "rig.json"), "--out", str(tmp_path / "out")]  # fmt: skip
    with pytest.raises(MoreError, match="world is 'board'"):
        run_cmd(argv)
    assert not (tmp_path / "out").exists()


def test_a_goal_the_arm_cannot_reach_is_refused_before_anything_starts(tmp_path: Path) -> None:
    """The twin's own push-box goals pass the reach check; the same goal 1.5 m away stops
    the run with one line, before an arm, a camera or the output folder is touched."""
    from more.sim.driver import SimDriverConfig
    from more.sim.tasks import get_task, make_goal
    from more.tools.plan_cmds import run_cmd

    task = get_task("push-box")
    goals = [make_goal(SimDriverConfig(task, seed)) for seed in range(3)]
    for g in goals:
        SafetyLimits().check_goal(g, "push-box goal")
    far = tmp_path / "far.npy"
    np.save(far, (goals[0] + np.array([1.5, 0.0, 0.0])).astype(np.float32))
    argv = ["--driver", "real", "--twin", "--task", "push-box", "--baseline", "heuristic",
            "--goal", str(far), "--out", str(tmp_path / "out")]  # fmt: skip
    with pytest.raises(MoreError, match="goal points lie outside the arm's workspace box") as err:
        run_cmd(argv)
    assert "\n" not in str(err.value)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_an_sdk_error_mid_episode_keeps_the_log_and_names_the_code(tmp_path: Path) -> None:
    """Through the trial loop on the twin: controller error 31 after a few commands stops
    the arm; the trial's log and summary are written; the fault names code and meaning."""
    import h5py
    from xarm.core.config.x_code import ControllerError

    from more.plan.trials import Factories, run_trials
    from more.tools.robot_cmds import RealRunConfig, real_factories

    cfg = RealRunConfig(task="push-box", out=tmp_path / "out", baseline="heuristic",
                        driver="real", twin=True, trials=1, progress=False)  # fmt: skip
    fac = real_factories(cfg)

    def faulty(seed: int) -> RealDriver:
        d = fac.driver(seed)
        d.arm.sdk.misbehave(error_after=d.arm.sdk.servo_count + 4, error_code=31)
        return d

    with pytest.raises(DriverFault) as err:
        run_trials(cfg, Factories(faulty, fac.goal, None))
    msg = str(err.value)
    assert "code 1" in msg and ControllerError(31).title["en"] in msg and "trial_0000.h5" in msg
    trial = tmp_path / "out" / "push-box" / "heuristic" / "trial_0000"
    summary = json.loads(trial.with_suffix(".json").read_text())
    assert summary["status"] == "fault" and ControllerError(31).title["en"] in summary["message"]
    with h5py.File(trial.with_suffix(".h5")) as f:
        assert len(f["frames/object_points"]) >= 1 and "fault" in f.attrs["summary"]


@pytest.mark.slow
def test_a_heuristic_trial_end_to_end_on_the_twin(tmp_path: Path) -> None:
    """more run --driver real --twin: a trial completes with its whole log, and every fused
    observation lies on the twin's true object surface (RMS under 3 mm). One trial: the
    twin renders its four cameras every control period (about 0.6 s), 120 periods a trial;
    the loop over trials and seeds is the sim driver's (tests/plan)."""
    from more.plan.trials import Factories, run_trials
    from more.tools.robot_cmds import RealRunConfig, real_factories

    argv = dict(task="push-box", out=tmp_path / "out", baseline="heuristic", driver="real",
                twin=True, trials=1, progress=False)  # fmt: skip
    cfg = RealRunConfig(**argv)
    cfg.episode = dataclasses.replace(cfg.episode, probes=1, max_steps=1)
    fac = real_factories(cfg)
    rms: list[float] = []

    def checked(seed: int) -> RealDriver:
        d = fac.driver(seed)
        observe = d.observe

        def observe_and_compare() -> Observation:
            obs = observe()
            rms.append(_surface_rms(d.arm.sdk, obs.object_points))
            return obs

        d.observe = observe_and_compare
        return d

    res = run_trials(cfg, Factories(checked, fac.goal, None))
    assert res["trials"] == 1
    folder = tmp_path / "out" / "push-box" / "heuristic"
    summary = json.loads((folder / "trial_0000.json").read_text())
    assert summary["status"] in ("success", "max_steps") and len(summary["cd_per_step"]) == 2
    assert (folder / "trial_0000.h5").is_file() and (folder / "trial_0000.rrd").is_file()
    assert len(rms) > 10 and max(rms) < 0.003, (
        f"RMS to the true surface: max {max(rms) * 1e3:.2f} mm"
    )
    # The twin's trials as dataset episodes (more data import-runs).
    from more.core.episode import read_shard
    from more.plan.import_runs import ImportConfig, import_runs
    from tests.plan.test_import_runs import assert_episode_is_log

    data = tmp_path / "data"
    assert import_runs(ImportConfig((cfg.out,), "rigid_np", data, progress=False)).episodes == 1
    episodes = read_shard(data / "shard-00000.h5")
    for seed, ep in enumerate(episodes):
        assert ep.simulator == "twin" and ep.seed == seed
        assert_episode_is_log(ep, folder / f"trial_{seed:04d}.h5")


def test_an_observation_after_a_grasp_sees_frames_taken_after_it() -> None:
    """A grasp, like a stream, is a command: the next observation waits for a frame set
    that arrived after the fingers stopped, not the last one before (which showed the
    gripper open)."""
    cfg = A.XArmConfig(realtime=False, gripper=True)
    with TwinArm(T_flange_tool=cfg.T_flange_tool) as twin, A.XArm(twin, cfg) as arm:
        arrived: list[float] = []

        class Stream(Ticks):
            fps = 50

            def next(self) -> FrameSet:
                time.sleep(1 / self.fps)
                arrived.append(time.monotonic())
                return super().next()

        seen: list[int] = []

        def perceive(fs: FrameSet) -> np.ndarray:
            seen.append(fs.index)
            return np.zeros((512, 3))

        real_grip = twin.set_gripper_position

        def slow_grip(pos: float, wait: bool = False, **kw: object) -> int:
            time.sleep(0.3)  # the fingers take their time
            return real_grip(pos, wait=wait, **kw)

        twin.set_gripper_position = slow_grip
        driver = RealDriver(arm, Stream(), perceive, _tool, RealDriverConfig(prehensile=True))
        try:
            while len(arrived) < 3:
                time.sleep(0.01)
            driver.grasp()
            done = time.monotonic()
            driver.observe()
        finally:
            driver.close()
    assert arrived[seen[-1] - 1] > done  # frame set i (from 1) arrived after the grasp


def test_a_rig_capture_without_true_poses_or_rig_is_refused(tmp_path: Path) -> None:
    """--rig-capture gives the twin the true camera poses: a capture without them, one
    without --rig, and one given to a real robot are refused in one line (they were a
    KeyError traceback, a line naming 'None', and silently ignored)."""
    from more.core.capture import CaptureWriter
    from more.tools.plan_cmds import run_cmd

    from .scenes import rig, rig_json

    cams, poses = rig(0)
    (tmp_path / "rig.json").write_text(json.dumps({**rig_json(cams, poses), "world": "robot"}))
    cap = tmp_path / "cap"
    colour = {s: np.zeros((c.height, c.width, 3), np.uint8) for s, c in cams.items()}
    depth = {s: np.zeros((c.height, c.width), np.uint16) for s, c in cams.items()}
    CaptureWriter(cap, cams).write_frame(0, colour, depth)
    base = ["--driver", "real", "--task", "push-box", "--baseline", "heuristic",
            "--out", str(tmp_path / "out")]  # fmt: skip
    rigged = ["--rig", str(tmp_path / "rig.json"), "--rig-capture", str(cap)]
    for argv, says in (
        ([*base, "--twin", *rigged], "no ground_truth.json"),
        ([*base, "--twin", "--rig-capture", str(cap)], "--rig-capture needs --rig"),
        (
            [*base, "--robot", "xarm://10.0.0.9", "--goal", str(_goal(tmp_path)), *rigged],
            "a real robot's cameras are where they are",
        ),
    ):
        with pytest.raises(MoreError, match=re.escape(says)) as err:
            run_cmd(argv)
        assert "\n" not in str(err.value)
    assert not (tmp_path / "out").exists()


def _goal(tmp_path: Path) -> Path:
    """The twin's push-box goal of seed 0, as a file."""
    from more.sim.driver import SimDriverConfig
    from more.sim.tasks import get_task, make_goal

    path = tmp_path / "goal.npy"
    np.save(path, make_goal(SimDriverConfig(get_task("push-box"), 0)).astype(np.float32))
    return path

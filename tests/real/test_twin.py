"""The twin at the SDK boundary: XArmAPI's signatures and units, physics, misbehaviour."""

from __future__ import annotations

import inspect
from pathlib import Path

import numpy as np
import pytest
from xarm.wrapper import XArmAPI

from more.real import arm as A
from more.sim.tasks import get_task
from more.sim.twin import TwinArm

SDK_METHODS = [
    "get_err_warn_code", "clean_error", "clean_warn", "motion_enable", "set_mode", "set_state",
    "set_reduced_tcp_boundary", "set_reduced_max_tcp_speed", "set_reduced_mode", "set_fence_mode",
    "register_error_warn_changed_callback", "release_error_warn_changed_callback",
    "emergency_stop", "get_state", "get_servo_angle", "get_position", "set_servo_cartesian",
    "set_gripper_mode", "set_gripper_enable", "set_gripper_position", "get_gripper_position",
    "disconnect",
]  # fmt: skip


@pytest.mark.parametrize("name", SDK_METHODS)
def test_twin_has_the_sdk_signature(name: str) -> None:
    sdk = inspect.signature(getattr(XArmAPI, name))
    twin = inspect.signature(getattr(TwinArm, name))
    strip = [(p.name, p.kind, p.default) for p in sdk.parameters.values()]
    assert [(p.name, p.kind, p.default) for p in twin.parameters.values()] == strip


def test_backend_calls_only_what_the_twin_has() -> None:
    """Every SDK method the backend names exists on the real XArmAPI and on the twin."""
    import re

    src = inspect.getsource(A)
    called = set(re.findall(r'_call\(\s*"(\w+)"', src)) | set(
        re.findall(r"self\.sdk\.(\w+)\(", src)
    )
    assert called <= set(SDK_METHODS)
    for name in called:
        assert hasattr(XArmAPI, name) and hasattr(TwinArm, name)


def test_twin_speaks_mm_and_degrees() -> None:
    with TwinArm() as twin:
        twin.set_mode(1)
        twin.set_state(0)
        target = [400.0, 50.0, 200.0, 180.0, 0.0, 30.0]
        assert twin.set_servo_cartesian(target, is_radian=False) == 0
        code, pose = twin.get_position(is_radian=False)
        assert code == 0
        got = A.pose_from_sdk(pose)
        assert np.allclose(got, A.pose_from_sdk(target), atol=1e-3)
        code, rad = twin.get_position(is_radian=True)
        assert np.allclose(np.degrees(rad[3:]), pose[3:], atol=1e-9)
        code, q = twin.get_servo_angle(is_radian=False)
        assert code == 0 and len(q) == 7
        # Our FK of the twin's joints is the twin's own flange pose.
        assert np.allclose(A.Kinematics().flange(A.joints_from_sdk(q)), got, atol=1e-6)


def test_twin_refuses_like_a_controller_in_reduced_mode() -> None:
    with TwinArm() as twin:
        twin.set_reduced_tcp_boundary([600, 200, 300, -300, 400, 0])
        twin.set_reduced_max_tcp_speed(300)
        twin.set_reduced_mode(True)
        assert twin.set_servo_cartesian([300.0, 0.0, 300.0, 180.0, 0.0, 0.0]) == -2  # not ready
        twin.set_mode(1)
        twin.set_state(0)
        _, pose = twin.get_position()
        # The boundary is the safety fence's: without fence mode the controller lets a
        # command past it (and this one is slow enough for the reduced speed).
        past = [pose[0] + 10.0, 0.0, pose[2], 180.0, 0.0, 0.0]
        twin.set_reduced_tcp_boundary([round(pose[0]) + 5, 200, 300, -300, 400, 0])
        assert twin.set_servo_cartesian(past) == 0 and twin.error_code == 0
        assert twin.set_fence_mode(True) == [0]
        twin.set_reduced_tcp_boundary([600, 200, 300, -300, 400, 0])
        far = [700.0, 0.0, pose[2], 180.0, 0.0, 0.0]
        assert twin.set_servo_cartesian(far) == 1 and twin.error_code == 35 and twin.state == 4
        twin.clean_error()
        twin.set_state(0)
        fast = [pose[0] + 30.0, pose[1], pose[2], 180.0, 0.0, 0.0]  # 30 mm in 50 ms
        assert twin.set_servo_cartesian(fast) == 1 and twin.error_code == 24


def test_twin_unreachable_and_dropped_camera_flags() -> None:
    with TwinArm() as twin:
        twin.misbehave(unreachable=True)
        assert twin.get_position() == (-1, None) and twin.set_mode(1) == -1
        with pytest.raises(Exception, match="no misbehaviour"):
            twin.misbehave(explode=True)


def test_tool_welded_to_the_flange_pushes_the_object() -> None:
    """Through the backend: stream the tool into the box; the box moves with it and the
    tool stays at the flange by T_flange_tool."""
    task = get_task("push-box")
    cfg = A.XArmConfig(realtime=False)
    with TwinArm(task, seed=0, T_flange_tool=cfg.T_flange_tool) as twin:
        before = twin.true_object_points().mean(axis=0)
        with A.XArm(twin, cfg) as arm:
            start = arm.tool_pose()
            assert np.allclose(start, twin.driver.pose, atol=1e-3)
            down = np.repeat(start[None], 10, axis=0)
            down[:, 2, 3] = np.linspace(start[2, 3], 0.03, 10)  # the pusher's foot near the table
            arm.stream(down, None)
            P = np.repeat(down[-1:], 20, axis=0)
            P[:, 0, 3] += np.linspace(0.01, 0.2, 20)  # 20 cm towards +x, through the box
            sent = arm.stream(P, None)
            assert np.allclose(twin.flange() @ cfg.T_flange_tool, twin.driver.pose, atol=1e-6)
            assert np.allclose(twin.driver.pose[:3, 3], sent.poses[-1, :3, 3], atol=1e-3)
        after = twin.true_object_points().mean(axis=0)
    assert after[0] - before[0] > 0.03 and abs(after[2] - before[2]) < 0.01


def test_the_same_push_on_the_sim_driver_and_the_twin_ends_alike() -> None:
    """One scene, one push (down, then 8 cm along +x through the box) through the xArm
    backend on the twin (safety layer, SDK units, IK, tool welded to the flange); then
    SimDriver drives its tool directly along the very poses the backend sent.

    A round pusher on a box is chaotic: moving the tool's path sideways by 0.1-0.2 mm
    (the twin's IK tolerance) moves the box's end by up to about 1 cm. So the tolerance
    is measured, not chosen: the twin's box ends no farther from the sim's than the
    sim's own box does under those shifts, plus 2 mm."""
    from more.plan.driver import Trajectory
    from more.sim.driver import SimDriver, SimDriverConfig

    task = get_task("push-box")
    cfg = A.XArmConfig(realtime=False)
    with TwinArm(task, seed=3, T_flange_tool=cfg.T_flange_tool) as twin:
        start = twin.true_object_points()
        with A.XArm(twin, cfg) as arm:
            T0 = arm.tool_pose()
            down = np.repeat(T0[None], 12, axis=0)
            down[:, 2, 3] = np.linspace(T0[2, 3], 0.03, 12)
            along = np.repeat(down[-1:], 21, axis=0)
            along[:, 0, 3] += np.linspace(0.01, 0.21, 21)  # 13 cm to contact, 8 cm past
            sent = [arm.stream(P, None).poses for P in (down, along)]
        end_twin = twin.true_object_points().mean(axis=0)

    def sim_end(dy: float) -> np.ndarray:
        with SimDriver(SimDriverConfig(task, seed=3)) as sim:
            assert np.array_equal(sim._points(), start)  # the same scene
            for P in sent:
                Q = P.copy()
                Q[:, 1, 3] += dy
                assert sim.execute(Trajectory(Q, None)).clipped == []  # the same tool path
            return sim._points().mean(axis=0)

    end_sim = sim_end(0.0)
    assert np.linalg.norm(end_sim - start.mean(axis=0)) > 0.04  # the push did push
    spread = max(np.linalg.norm(sim_end(dy) - end_sim) for dy in (-2e-4, -1e-4, 1e-4, 2e-4))
    assert np.linalg.norm(end_twin - end_sim) <= spread + 0.002


@pytest.mark.slow
def test_hand_eye_session_on_the_twin_recovers_the_cameras(tmp_path: Path) -> None:
    """A board on the twin's flange, moved through the xArm backend (safety layer, SDK
    units) to 20 poses facing the cameras; each frame set recorded by the camera code
    (real.record.record_from over a VirtualSource) with the arm's measured flange pose;
    ``more calib rig --world robot``'s solver recovers every T_base_cam within 1 mm and
    0.1 degrees of the twin's truth."""
    from more.calib.board import BoardSpec, flange_to_board, save_spec
    from more.calib.rig import RigConfig, run_rig
    from more.core.io import write_json_atomic
    from more.real.realsense import VirtualSource
    from more.real.record import RecordConfig, record_from
    from more.sim import render as R

    rng = np.random.default_rng([5, 0])
    serials = [f"cam{k}" for k in range(3)]
    cams = {s: R.d455_camera("848x480", "inverse_brown_conrady", rng) for s in serials}
    layout = R.sample_camera_poses(3, rng, (0.5, 0.0, 0.2), (0.6, 0.75), (0.35, 0.5),
                                   np.radians(200))  # fmt: skip
    poses = dict(zip(serials, layout, strict=True))
    spec = BoardSpec()
    T_fb = flange_to_board(spec)
    cfg = A.XArmConfig(realtime=False, watchdog_periods=10)
    n = 20
    cap = tmp_path / "cap"
    with TwinArm(T_flange_tool=cfg.T_flange_tool) as twin, A.XArm(twin, cfg) as arm:
        for s in serials:
            twin.add_camera(s, cams[s], poses[s])
        twin.add_board(spec, T_fb)

        def move_and_render(i: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
            if i >= n:
                return {}
            r = np.random.default_rng([5, 4, i])
            target = np.array([0.45, 0.0, 0.25]) + r.uniform(
                [-0.06, -0.1, -0.03], [0.06, 0.1, 0.03]
            )
            eye = poses[str(r.choice(serials))][:3, 3]
            T_bf = R.look_at(target, eye)  # the flange's z (the print's normal) to a camera
            T_bf[:3, :3] = T_bf[:3, :3] @ R.random_rotation(r, np.radians(20.0))
            T_bf[:3, 3] = target
            arm.stream((T_bf @ arm.T_flange_tool)[None], None)
            return twin.render(i)

        with VirtualSource(cams, move_and_render, fps=30) as src:
            rec = RecordConfig(out=cap, serials=tuple(serials), progress=False)
            record_from(src, rec, flange=lambda fs: arm.read().T_base_flange)
    save_spec(spec, cap / "board.yaml")
    write_json_atomic(cap / "ground_truth.json", {
        "world": "sim", "cameras": {s: {"T_world_cam": poses[s].tolist()} for s in serials},
        "T_flange_board": T_fb.tolist(),
    })  # fmt: skip
    out = tmp_path / "rig.json"
    rig = run_rig(RigConfig(cap, cap / "board.yaml", out, world="robot", report=False))
    assert rig["world"] == "robot"
    _assert_recovers_the_rig(cap, out)


def _assert_recovers_the_rig(cap: Path, rig: Path) -> None:
    """Every calibrated T_base_cam within 1 mm and 0.1 degrees of the capture's truth."""
    from more.calib.rig import CheckConfig, check_rig

    absolute = check_rig(CheckConfig(cap, rig))["ground_truth"]["T_base_cam"]
    worst = max(e["position_m"] for e in absolute.values()) * 1e3
    print(f"hand-eye on the twin: worst camera {worst:.2f} mm, "
          f"{max(e['rotation_deg'] for e in absolute.values()):.3f} deg")  # fmt: skip
    assert all(e["position_m"] < 1e-3 and e["rotation_deg"] < 0.1 for e in absolute.values()), (
        absolute
    )


@pytest.mark.slow
def test_hand_eye_through_the_cli_on_the_twin(tmp_path: Path) -> None:
    """``more real record --twin --board-on-flange`` then ``more calib rig --world robot``,
    in process: every T_base_cam of the twin's true rig within 1 mm and 0.1 degrees, and
    every frame holds the arm's measured T_base_flange."""
    from more.core.capture import read_frames
    from more.core.io import read_json
    from more.tools.cli import main
    from more.tools.robot_cmds import hand_eye_twin_rig

    cap, rig = tmp_path / "cap", tmp_path / "rig.json"
    argv = ["real", "record", "--twin", "--board-on-flange", "--poses", "20", "--out", str(cap)]
    assert main([*argv, "--no-progress"]) == 0
    frames = read_frames(cap)
    assert len(frames) == 20 and all(f.T_base_flange is not None for f in frames)
    # The truth the check reads is the twin's rig, not what the recorder says it was.
    _, truth = hand_eye_twin_rig(0)
    stored = read_json(cap / "ground_truth.json", "truth")["cameras"]
    assert all(np.allclose(stored[s]["T_world_cam"], T) for s, T in truth.items())
    calib = ["calib", "rig", str(cap), "--board", str(cap / "board.yaml"), "--world", "robot"]
    assert main([*calib, "--out", str(rig), "--no-report"]) == 0
    _assert_recovers_the_rig(cap, rig)


@pytest.mark.slow
def test_a_stopped_hand_eye_session_resumes_at_its_next_pose(tmp_path: Path) -> None:
    """Stopped after 2 of 4 poses (--frames 2), then --resume: 4 frames, each at its own
    pose of the session (the measured flange within 1 mm and 0.1 degrees of it)."""
    from more.core.capture import read_frames
    from more.real.handeye import BoardPoses
    from more.tools.cli import main

    cap = tmp_path / "cap"
    argv = ["real", "record", "--twin", "--board-on-flange", "--poses", "4", "--out", str(cap),
            "--no-progress"]  # fmt: skip
    assert main([*argv, "--frames", "2"]) == 0
    assert len(read_frames(cap)) == 2
    assert main([*argv, "--resume"]) == 0
    frames = read_frames(cap)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    for f, T in zip(frames, BoardPoses(n=4).poses(), strict=True):
        assert f.T_base_flange is not None
        assert np.linalg.norm(f.T_base_flange[:3, 3] - T[:3, 3]) < 1e-3
        cos = (np.trace(f.T_base_flange[:3, :3].T @ T[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(min(cos, 1.0))) < 0.1


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--serials", "1", "--robot", "xarm://1.2.3", "--board-on-flange"], "not an IPv4"),
        (["--serials", "1", "--robot", "192.168.1.200", "--board-on-flange"], "xarm://IP"),
        # the cameras are checked before the arm is opened (tests/real/test_arm.py has the
        # address where nothing answers)
        (
            ["--serials", "1", "--robot", "xarm://127.0.0.1", "--board-on-flange"],
            "camera 1 is not connected",
        ),
        (["--serials", "1", "--robot", "xarm://127.0.0.1"], "--board-on-flange"),
        (["--twin"], "--board-on-flange"),
        # the twin renders its own cameras: serials were ignored
        (["--twin", "--serials", "1", "--board-on-flange"], "leave out --serials"),
        (["--robot", "xarm://127.0.0.1", "--board-on-flange"], "one source"),
    ],
)
def test_bad_hand_eye_lines_exit_2_with_one_line(
    argv: list[str], says: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Malformed addresses, and one where nothing answers (within the connect timeout)."""
    import time

    from more.tools.cli import main

    t0 = time.monotonic()
    assert main(["real", "record", *argv, "--out", str(tmp_path / "cap")]) == 2
    assert time.monotonic() - t0 < A.CONNECT_TIMEOUT_S
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("more: error:") and says in err[0], err


def test_a_hand_eye_session_checks_its_inputs_before_it_opens_the_arm(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A full --out or a camera that is not connected is refused before the arm (or its
    twin) is opened: connecting enables the motors and, with --clear-error, clears the
    controller's error, which a refused session must not do."""
    from more.core.capture import read_frames
    from more.real import arm as arm_module
    from more.sim import twin as twin_module
    from more.tools.cli import main

    cap = tmp_path / "cap"
    argv = ["real", "record", "--twin", "--board-on-flange", "--poses", "3", "--out", str(cap),
            "--no-progress"]  # fmt: skip
    assert main(argv) == 0 and len(read_frames(cap)) == 3

    def opened(*args: object, **kw: object) -> None:
        raise AssertionError("the arm was opened before the inputs were checked")

    monkeypatch.setattr(twin_module.TwinArm, "__init__", opened)
    monkeypatch.setattr(arm_module, "open_xarm", opened)
    capsys.readouterr()
    assert main(argv) == 2
    assert "already holds a capture" in capsys.readouterr().err
    live = ["real", "record", "--robot", "xarm://10.0.0.9", "--serials", "S1",
            "--board-on-flange", "--clear-error", "--out", str(tmp_path / "live")]  # fmt: skip
    assert main(live) == 2
    assert "camera S1 is not connected" in capsys.readouterr().err
    assert not (tmp_path / "live").exists()
    # --keep-recording is the session's too (it was ignored): a recording already there
    # is refused before the cameras and the arm, as a plain recording's is.
    from more.core.folders import claim_folder

    kept = tmp_path / "kept"  # a capture folder whose session stopped before its first set
    claim_folder(kept, "capture")
    (kept / "recordings").mkdir()
    (kept / "recordings" / "S1.db3").write_bytes(b"an earlier session's recording")
    live[-1] = str(kept)
    assert main([*live, "--keep-recording"]) == 2
    assert "S1.db3 exists; choose another --out" in capsys.readouterr().err
    assert (kept / "recordings" / "S1.db3").read_bytes() == b"an earlier session's recording"


def test_a_live_hand_eye_session_keeps_its_recordings(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--robot xarm://IP --keep-recording``: the cameras are handed OUT/recordings (the
    option was ignored in a hand-eye session). The arm is its twin behind the SDK's
    interface, the connected cameras software devices fed by its renders: no camera or
    arm is plugged into a CI machine."""
    from more.calib.board import BoardSpec, flange_to_board
    from more.core.capture import read_frames
    from more.real import arm as arm_module
    from more.real import realsense as rs_module
    from more.real.realsense import VirtualSource
    from more.tools.cli import main
    from more.tools.robot_cmds import hand_eye_twin_rig

    Config = arm_module.XArmConfig
    cams, true_poses = hand_eye_twin_rig(0)
    handed: list[Path | None] = []
    with TwinArm(T_flange_tool=Config().T_flange_tool) as twin:
        for s, cam in cams.items():
            twin.add_camera(s, cam, true_poses[s])
        twin.add_board(BoardSpec(), flange_to_board(BoardSpec()))

        class Cameras(VirtualSource):
            def __init__(self, serials: list[str], settings: object,
                         record_to: Path | None = None) -> None:  # fmt: skip
                handed.append(record_to)
                super().__init__(cams, twin.render, fps=30)

        monkeypatch.setattr(arm_module, "open_xarm", lambda address: twin)
        monkeypatch.setattr(arm_module, "XArmConfig",
                            lambda **kw: Config(**{**kw, "realtime": False}))  # fmt: skip
        monkeypatch.setattr(rs_module, "check_serials", lambda *a: None)
        monkeypatch.setattr(rs_module, "LiveSource", Cameras)
        out = tmp_path / "live"
        argv = ["real", "record", "--robot", "xarm://10.0.0.9", "--serials", *cams,
                "--board-on-flange", "--poses", "3", "--keep-recording", "--out", str(out),
                "--no-progress"]  # fmt: skip
        assert main(argv) == 0
    assert handed == [out / "recordings"] and (out / "recordings").is_dir()
    assert len(read_frames(out)) == 3


def test_the_twin_and_the_arms_kinematics_print_nothing(capfd: pytest.CaptureFixture[str]) -> None:
    """pybullet echoes ``argv[0]=`` on fd 1 when a client connects: the twin's and the
    arm's forward-kinematics clients connect quietly (the line ran into the commands'
    own output)."""
    with TwinArm() as twin, A.XArm(twin, A.XArmConfig(realtime=False)):
        pass
    assert "argv" not in capfd.readouterr().out

"""The xArm backend: units, codes, connecting, the safety layer, faults (against the twin)."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from more.core.errors import MoreError
from more.plan.driver import DriverFault
from more.real import arm as A
from more.real.safety import (
    ROTATION_SPEED_SHARE,
    SETTLE_TOL_RAD,
    SafetyLayer,
    SafetyLimits,
    Watchdog,
)
from more.sim.twin import TwinArm
from tests.real.timing import stamp_servo_commands


def _pose(xyz: tuple[float, float, float], rpy_deg: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = xyz
    return T


def test_units_cross_in_one_place() -> None:
    # The xArm6 manual's zero pose: flange at (207, 0, 112) mm, pointing down (roll 180).
    flange0 = A.Kinematics().flange(np.zeros(6))
    assert A.pose_to_sdk(flange0) == pytest.approx([207.0, 0.0, 112.0, 180.0, 0.0, 0.0], abs=1e-3)
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = _pose(tuple(rng.uniform(-0.5, 0.5, 3)), tuple(rng.uniform(-80, 80, 3)))
        assert np.allclose(A.pose_from_sdk(A.pose_to_sdk(T)), T, atol=1e-9)
    # scipy's fixed-axis xyz Euler angles, a second implementation of the SDK's convention.
    for _ in range(50):
        rpy = rng.uniform(-170, 170, 3) * [1, 0.5, 1]
        R = Rotation.from_euler("xyz", rpy, degrees=True).as_matrix()
        assert np.allclose(A.pose_from_sdk([0, 0, 0, *rpy])[:3, :3], R, atol=1e-12)
        assert np.allclose(A.pose_to_sdk(_pose((0, 0, 0), tuple(rpy)))[3:], rpy, atol=1e-9)
    # A yaw of 90 degrees turns x onto y (fixed-axis roll-pitch-yaw, as the SDK reads it).
    T = A.pose_from_sdk([100.0, 0.0, 0.0, 0.0, 0.0, 90.0])
    assert np.allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert T[0, 3] == pytest.approx(0.1)
    assert A.width_from_sdk(850) == pytest.approx(0.085)


def test_code_meanings_come_from_the_sdk_tables() -> None:
    from xarm.core.config.x_code import ControllerError
    from xarm.x3.code import APIState

    assert "not connected" in A.code_meaning(APIState.NOT_CONNECTED)
    text = A.code_meaning(APIState.HAS_ERROR, 35)
    assert "has error" in text and ControllerError(35).title["en"] in text
    assert A.code_meaning(APIState.RES_TIMEOUT) == "res timeout"


@pytest.mark.parametrize(
    "address", ["192.168.1.200", "xarm://", "xarm://robot.lab", "xarm://1.2.3"]
)
def test_malformed_addresses_are_one_line(address: str) -> None:
    with pytest.raises(MoreError, match="robot address") as err:
        A.open_xarm(address)
    assert "\n" not in str(err.value)


def _serve(host: str, port: int, send: bytes | None, stop: threading.Event) -> socket.socket:
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind((host, port))
    srv.listen(4)
    srv.settimeout(0.1)

    def run() -> None:
        held = []
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except OSError:
                continue
            if send:
                conn.sendall(send)
            held.append(conn)
        for c in held:
            c.close()
        srv.close()

    threading.Thread(target=run, daemon=True).start()
    return srv


@pytest.mark.parametrize("case", ["closed", "silent", "no-control-port"])
def test_unreachable_fails_fast_and_restores_the_socket_default(case: str) -> None:
    """Nothing listening; a listener that never reports; reports but no command port
    (the SDK itself fails, and sets the process default timeout to 1 s)."""
    host = {"closed": "127.0.0.1", "silent": "127.0.0.7", "no-control-port": "127.0.0.8"}[case]
    stop = threading.Event()
    if case != "closed":
        _serve(host, A.XARM_REPORT_PORT, b"x" if case == "no-control-port" else None, stop)
    before = socket.getdefaulttimeout()
    t0 = time.monotonic()
    try:
        with pytest.raises(MoreError) as err:
            A.open_xarm(f"xarm://{host}", timeout_s=A.CONNECT_TIMEOUT_S)
    finally:
        stop.set()
    assert time.monotonic() - t0 < A.CONNECT_TIMEOUT_S
    assert "\n" not in str(err.value) and host in str(err.value)
    assert socket.getdefaulttimeout() == before


# ------------------------------------------------------------------ the safety layer


@pytest.mark.parametrize("shape", [None, "pusher"])
def test_safety_layer_invariants_on_random_plans(shape: str | None) -> None:
    """Whatever comes in, what goes out stays in the box, under the step, speed,
    acceleration and rotation limits, and ends at rest; with the tool's shape (whose
    floor rises as plans tilt it) too."""
    lim = SafetyLimits()
    dt = 0.05
    layer = SafetyLayer(lim, dt, None if shape is None else _cylinder(0.03, 0.06))
    rng = np.random.default_rng(1)
    start = _pose((0.5, 0.0, 0.2), (0, 0, 0))
    lo, hi = np.asarray(lim.workspace_min), np.asarray(lim.workspace_max)
    for trial in range(300):
        n = int(rng.integers(1, 12))
        scale = [0.005, 0.05, 1.0][trial % 3]
        pos = start[:3, 3] + np.cumsum(rng.normal(0, scale, (n, 3)), axis=0)
        P = np.stack([_pose(tuple(p), tuple(rng.uniform(-40, 40, 3))) for p in pos])
        widths = rng.uniform(-0.05, 0.2, n)
        try:
            f = layer.filter(start, P, widths, 0.0)
        except DriverFault as exc:  # resting low, and the plan tilts the tool lower
            assert shape is not None and "lift the tool first" in str(exc), exc
            start = start.copy()
            start[2, 3] += 0.1
            continue
        if shape is not None:  # the pusher's lowest point (analytic) over the table
            c = f.poses[:, 2, 2]
            low = f.poses[:, 2, 3] - 0.06 * np.abs(c) - 0.03 * np.sqrt(1.0 - c**2)
            assert low.min() >= 0.002 - 2e-3 * 0.03, low.min()
        x = np.concatenate([start[None, :3, 3], f.poses[:, :3, 3], f.poses[-1:, :3, 3]])
        v = np.diff(x, axis=0) / dt
        assert np.all(x >= lo - 1e-9) and np.all(x <= hi + 1e-9)
        assert np.linalg.norm(v, axis=1).max() <= lim.max_speed + 1e-9
        assert np.linalg.norm(np.diff(v, axis=0), axis=1).max() <= lim.max_acc * dt * (1 + 1e-9)
        R = Rotation.from_matrix(np.concatenate([start[None, :3, :3], f.poses[:, :3, :3]]))
        assert (R[:-1].inv() * R[1:]).magnitude().max() <= lim.max_rot_speed * dt + 1e-9
        # The turn rate (base frame) ramps: from rest, to rest at the end, by at most the
        # angular acceleration limit a period (the last 1e-4 rad may be snapped to).
        dw = _largest_turn_rate_change(start, f.poses, dt)
        assert dw <= lim.max_rot_acc * dt + 2 * SETTLE_TOL_RAD / dt, dw
        assert np.all((f.widths >= 0) & (f.widths <= lim.max_width))
        start = f.poses[-1]


def _cylinder(radius: float, half: float, n: int = 64) -> np.ndarray:
    """A pusher's surface points, its own frame: both rims and the two discs' centres."""
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    rim = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)], axis=1)
    ends = [rim + np.array([0.0, 0.0, z]) for z in (-half, half)]
    return np.concatenate([*ends, [[0.0, 0.0, -half], [0.0, 0.0, half]]])


def test_no_point_of_the_tool_comes_near_the_table() -> None:
    """Plans that dive under the table and tilt the tool: every commanded pose keeps the
    pusher's lowest point (a cylinder's, analytically: h cos(tilt) + r sin(tilt) below its
    centre) TABLE_CLEARANCE_M above the table top; the clip is reported."""
    from more.real.safety import TABLE_CLEARANCE_M

    r, h = 0.01, 0.025
    lim, dt = SafetyLimits(), 0.05
    layer = SafetyLayer(lim, dt, _cylinder(r, h))
    # Without the shape, but as far-reaching (the same speed caps when the tool turns).
    bare = SafetyLayer(lim, dt, flange=np.array([0.0, 0.0, np.hypot(r, h)]))
    rng = np.random.default_rng(5)
    start = _pose((0.45, 0.0, 0.1), (0, 0, 0))
    lowest = dips = np.inf
    for trial in range(60):
        n = int(rng.integers(2, 10))
        pos = np.column_stack([rng.uniform(0.3, 0.55, n), rng.uniform(-0.2, 0.2, n),
                               rng.uniform(-0.05, 0.06, n)])  # fmt: skip
        tilt = rng.uniform(-40, 40, (n, 2))
        P = np.stack([_pose(tuple(p), (a, b, rng.uniform(-90, 90)))
                      for p, (a, b) in zip(pos, tilt, strict=True)])  # fmt: skip
        f = layer.filter(start, P, None, 0.0)
        cos_t = f.poses[:, 2, 2]  # the tool axis's vertical component
        below = h * cos_t + r * np.sqrt(1.0 - cos_t**2)
        gap = f.poses[:, 2, 3] - below - lim.table_z
        assert gap.min() >= TABLE_CLEARANCE_M - 1e-4, (trial, gap.min())
        lowest = min(lowest, float(gap.min()))
        if pos[:, 2].min() < 0.0:
            assert any("outside the workspace box" in c for c in f.clipped)
        # Without the tool's shape the box bounds the centre only: the pusher dips in.
        b = bare.filter(start, P, None, 0.0).poses
        dips = min(dips, float((b[:, 2, 3] - h * b[:, 2, 2]).min()))
        start = f.poses[-1]
    assert lowest < TABLE_CLEARANCE_M + 0.002  # the plans did press down to the floor
    assert dips < -0.02
    # Far above the table the floor does not bite: the same plan as without the shape.
    high = np.stack([_pose((0.5, 0.1, 0.2), (20, 0, 0)), _pose((0.4, 0.0, 0.15), (0, 0, 0))])
    start = _pose((0.45, 0.0, 0.2), (0, 0, 0))
    assert np.array_equal(layer.filter(start, high, None, 0.0).poses,
                          bare.filter(start, high, None, 0.0).poses)  # fmt: skip


def _speeds(start: np.ndarray, poses: np.ndarray, points: np.ndarray, dt: float) -> np.ndarray:
    """Each period's speed of every point ``(M, 3)`` (tool frame) along the commands."""
    T = np.concatenate([start[None], poses])
    world = np.einsum("tij,mj->tmi", T[:, :3, :3], points) + T[:, None, :3, 3]
    return np.linalg.norm(np.diff(world, axis=0), axis=2) / dt


def _largest_turn_rate_change(start: np.ndarray, poses: np.ndarray, dt: float) -> float:
    """The largest change of the turn rate (rad/s, base frame, from scipy's rotations)
    between two periods of commands that start and end at rest."""
    R = Rotation.from_matrix(np.concatenate([start[None, :3, :3], poses[:, :3, :3]]))
    w = np.concatenate([[[0.0] * 3], (R[1:] * R[:-1].inv()).as_rotvec() / dt, [[0.0] * 3]])
    return float(np.linalg.norm(np.diff(w, axis=0), axis=1).max())


def _accelerations(
    start: np.ndarray, poses: np.ndarray, points: np.ndarray, dt: float
) -> np.ndarray:
    """Each period's acceleration of every point along commands that start and end at
    rest (the start and the last pose held for a period)."""
    T = np.concatenate([start[None], start[None], poses, poses[-1:]])
    world = np.einsum("tij,mj->tmi", T[:, :3, :3], points) + T[:, None, :3, 3]
    return np.linalg.norm(np.diff(world, 2, axis=0), axis=2) / dt**2


@pytest.mark.parametrize("mount_m", [0.05, 0.2, 0.3])
def test_no_point_of_the_tool_or_the_flange_outruns_the_speed_limit(mount_m: float) -> None:
    """Plans that move and turn at once: the flange (``mount_m`` out from the tool centre)
    and every point of the tool move at most ``max_speed``, not only the centre: a point
    r from the centre gains w r when the tool turns at w (a layer told of neither lets
    the flange reach 0.45 m/s on a 0.2 m mount)."""
    lim, dt = SafetyLimits(), 0.05
    flange = np.linalg.inv(A.mount(mount_m))[:3, 3]
    tool = _cylinder(0.03, 0.06)
    points = np.concatenate([tool, flange[None], [[0.0, 0.0, 0.0]]])
    layer = SafetyLayer(lim, dt, tool, flange)
    blind = SafetyLayer(lim, dt)
    reach = float(np.linalg.norm(points, axis=1).max())
    w_cap = min(lim.max_rot_speed, ROTATION_SPEED_SHARE * lim.max_speed / reach)
    a_cap = min(lim.max_rot_acc, ROTATION_SPEED_SHARE * lim.max_acc / reach)
    rng = np.random.default_rng(3)
    start = _pose((0.42, -0.2, 0.25), (0, 0, 0))
    fastest = blind_fastest = steepest = 0.0
    for _ in range(40):
        n = int(rng.integers(1, 5))
        pos = np.column_stack([rng.uniform(0.3, 0.55, n), rng.uniform(-0.25, 0.25, n),
                               rng.uniform(0.2, 0.3, n)])  # fmt: skip
        P = np.stack([_pose(tuple(p), tuple(rng.uniform(-170, 170, 3) * [1, 0.3, 1]))
                      for p in pos])  # fmt: skip
        f = layer.filter(start, P, None, 0.0)
        speed = _speeds(start, f.poses, points, dt)
        assert speed.max() <= lim.max_speed * (1 + 1e-9), speed.max()
        # Turning ramps too: a point r out gains at most the turn's share of the
        # acceleration limit, and w^2 r towards the centre (the turn rate stepped to its
        # cap in one period before: 2.5 m/s^2 more at a 0.2 m mount's flange).
        acc = _accelerations(start, f.poses, points, dt).max()
        # ... its angular acceleration within the share's cap for this reach (base frame).
        dw = _largest_turn_rate_change(start, f.poses, dt) / dt
        assert dw <= a_cap + 2 * SETTLE_TOL_RAD / dt**2, (dw, a_cap)
        assert acc <= (1 + ROTATION_SPEED_SHARE) * lim.max_acc + w_cap**2 * reach + 0.05, acc
        steepest = max(steepest, float(acc))
        fastest = max(fastest, float(speed.max()))
        blind_fastest = max(
            blind_fastest,
            float(_speeds(start, blind.filter(start, P, None, 0.0).poses, points, dt).max()),
        )
        start = f.poses[-1]
    assert fastest > 0.9 * lim.max_speed  # the plans did ask for the limit
    assert steepest > 0.6 * lim.max_acc  # and the plans did accelerate (the centre: half)
    assert blind_fastest > 1.15 * lim.max_speed  # and would have broken it unchecked


def test_a_long_mount_moving_and_turning_stays_under_the_controllers_speed() -> None:
    """The twin enforces the controller's reduced TCP speed on the flange (error 24 stops
    the arm, as the real controller does): a 0.2 m mount's stream that moves 0.2 m and
    turns 50 degrees at once reaches its goal without it, in each of the four senses (one
    of which tripped it before the layer knew of the flange)."""
    T_ft = A.mount(0.2)
    cfg = A.XArmConfig(realtime=False, T_flange_tool=T_ft)
    for move, turn in [(1, 1), (1, -1), (-1, 1), (-1, -1)]:
        with TwinArm(T_flange_tool=T_ft) as twin, A.XArm(twin, cfg) as arm:
            arm.home()
            s = arm.tool_pose()
            g = s.copy()
            g[:3, 3] += [0.0, 0.2 * move, 0.0]
            g[:3, :3] = s[:3, :3] @ Rotation.from_euler("x", 50 * turn, degrees=True).as_matrix()
            arm.stream(np.stack([s, g]), None)
            assert np.allclose(arm.tool_pose(), g, atol=1e-3)
            assert arm.stopped is None


def test_a_tool_resting_below_the_clearance_is_refused_before_any_motion() -> None:
    layer = SafetyLayer(SafetyLimits(), 0.05, _cylinder(0.01, 0.025))
    start = _pose((0.45, 0.0, 0.02), (0, 0, 0))  # the pusher's bottom 5 mm into the table
    with pytest.raises(DriverFault, match="over the table"):
        layer.filter(start, start[None], None, 0.0)


def test_watchdog_trips_once_when_starved() -> None:
    trips: list[str] = []
    dog = Watchdog(0.05, trips.append)
    dog.arm()
    for _ in range(10):
        time.sleep(0.01)
        dog.feed()
    assert trips == []
    time.sleep(0.2)
    dog.close()
    assert len(trips) == 1 and "watchdog" in trips[0]


# ------------------------------------------------------------------ against the twin


def _arm(twin: TwinArm, **kw: object) -> A.XArm:
    return A.XArm(twin, A.XArmConfig(realtime=False, **kw))


def test_connect_sets_reduced_mode_before_servo_mode() -> None:
    with TwinArm() as twin, _arm(twin):
        names = [c.name for c in twin.calls]
        assert twin.reduced and twin.fence and twin.mode == A.MODE_SERVO
        assert twin.state == A.STATE_READY
        assert names.index("set_reduced_mode") < names.index("set_mode")
        assert names.index("set_reduced_tcp_boundary") < names.index("set_fence_mode")
        assert names.index("set_fence_mode") < names.index("set_mode")
        box = np.asarray(twin._boundary, float).reshape(3, 2)  # (max, min) per axis, mm
        lim = SafetyLimits()
        assert np.all(box[:, 0] > np.asarray(lim.workspace_max) * 1e3)
        assert np.all(box[:2, 1] < np.asarray(lim.workspace_min[:2]) * 1e3)
        # The flange's floor: an upright tool at the box's floor puts the flange 50 mm
        # (the default mount) over it, and the margin leaves 20 mm of that for a tilt.
        mount = A.TOOL_MOUNT_M * 1e3
        assert box[2, 1] == pytest.approx(lim.workspace_min[2] * 1e3 + mount - 20.0)
        assert twin._max_speed == pytest.approx(lim.max_speed * A.REDUCED_SPEED_FACTOR * 1e3)


def test_an_error_the_controller_already_reports_is_not_cleared_behind_anyones_back() -> None:
    from xarm.core.config.x_code import ControllerError

    with TwinArm() as twin:
        twin.error_code = 22  # left by the last session: a self-collision stop, say
        with pytest.raises(MoreError, match="--clear-error") as err:
            _arm(twin).__enter__()
        assert ControllerError(22).title["en"] in str(err.value)
        names = [c.name for c in twin.calls]
        assert "clean_error" not in names and "motion_enable" not in names
        assert twin.error_code == 22
    with TwinArm() as twin:  # the rerun, after a person has checked the cell
        twin.error_code = 22
        with _arm(twin, clear_error=True) as arm:
            assert twin.error_code == 0 and twin.mode == A.MODE_SERVO
            assert any("clearing the controller's error 22" in e for e in arm.events)


def test_a_dry_run_arm_is_never_enabled_and_refuses_motion() -> None:
    with TwinArm() as twin, _arm(twin, motion=False, gripper=True) as arm:
        names = [c.name for c in twin.calls]
        assert "set_reduced_mode" in names and "set_fence_mode" in names  # limits still set
        assert not {"motion_enable", "set_mode", "set_state", "set_gripper_enable"} & set(names)
        assert twin.mode != A.MODE_SERVO and any("not enabled" in e for e in arm.events)
        T = arm.tool_pose()  # reading works
        with pytest.raises(DriverFault, match="dry run, not enabled"):
            arm.stream(T[None], None)
        with pytest.raises(DriverFault, match="dry run, not enabled"):
            arm.gripper(0.02)
        assert not any(c.name in ("set_servo_cartesian", "set_gripper_position")
                       for c in twin.calls)  # fmt: skip


def test_a_late_period_is_not_made_up_with_a_burst() -> None:
    """One period runs 120 ms late (a slow perception check, say): every later command
    still waits a whole period after the one before it."""
    cfg = A.XArmConfig(realtime=True, watchdog_periods=10)
    with TwinArm(T_flange_tool=cfg.T_flange_tool) as twin, A.XArm(twin, cfg) as arm:
        sent = stamp_servo_commands(twin)
        start = arm.tool_pose()
        P = np.repeat(start[None], 12, axis=0)
        P[:, 0, 3] += np.linspace(0.002, 0.024, 12)
        periods = [0]

        def slow_third() -> None:
            periods[0] += 1
            if periods[0] == 3:
                time.sleep(0.12)

        arm.stream(P, None, on_period=slow_third)
    gaps = np.diff(sent)
    assert len(gaps) >= 11 and gaps[2] > 0.11  # the late one
    assert gaps.min() >= arm.dt - A.LATE_S - 1e-3, np.round(gaps * 1e3).tolist()


def test_the_twin_pusher_stops_over_the_table() -> None:
    """A plan that drives the tool centre 2 cm under the table top: the twin's own flange
    (not our commands) leaves the pusher's lowest point over the table."""
    from more.real.safety import TABLE_CLEARANCE_M

    pts = _cylinder(0.01, 0.025)
    with TwinArm() as twin, _arm(twin, tool_points=pts) as arm:
        arm.home()
        start = arm.tool_pose()
        P = np.repeat(start[None], 25, axis=0)
        P[:, 2, 3] = np.linspace(start[2, 3], -0.02, 25)
        sent = arm.stream(P, None)
        assert any("outside the workspace box" in c for c in sent.clipped)
        T = twin.flange() @ arm.T_flange_tool
        bottom = float((pts @ T[:3, :3].T)[:, 2].min() + T[2, 3])
        assert TABLE_CLEARANCE_M - 1e-3 <= bottom <= TABLE_CLEARANCE_M + 2e-3


def test_home_reaches_home_and_tool_pose_is_measured() -> None:
    with TwinArm() as twin, _arm(twin) as arm:
        arm.home()
        T = twin.flange() @ arm.T_flange_tool  # the twin's true flange, not our FK
        assert np.allclose(T, np.asarray(A.HOME_T_BASE_TOOL), atol=2e-3)
        assert np.allclose(arm.tool_pose(), T, atol=1e-6)


def test_sdk_error_mid_trajectory_stops_and_names_the_code() -> None:
    with TwinArm() as twin, _arm(twin) as arm:
        twin.misbehave(error_after=3, error_code=31)
        start = arm.tool_pose()
        P = np.repeat(start[None], 10, axis=0)
        P[:, 0, 3] += np.linspace(0.005, 0.05, 10)
        with pytest.raises(DriverFault) as err:
            arm.stream(P, None)
        from xarm.core.config.x_code import ControllerError

        msg = str(err.value)
        assert "code 1" in msg and ControllerError(31).title["en"] in msg
        servo = [c for c in twin.calls if c.name == "set_servo_cartesian"]
        assert [c.code for c in servo] == [0, 0, 0, 1]
        assert [c.name for c in twin.calls].count("emergency_stop") == 1
        assert any("STOP" in e for e in arm.events)
        n = len(twin.calls)
        with pytest.raises(DriverFault, match="stopped"):
            arm.stream(P, None)
        assert len(twin.calls) == n  # nothing more reaches the SDK after a stop


def test_error_callback_stops_the_arm() -> None:
    with TwinArm() as twin, _arm(twin) as arm:
        twin._raise_error(A_ERROR := 24)
        assert arm.stopped is not None and str(A_ERROR) in arm.stopped
        assert [c.name for c in twin.calls[-2:]] == ["emergency_stop", "get_state"]
        assert arm.events[-1] == f"STOP: {arm.stopped}"  # state 4 reached: nothing added


def test_a_fault_raised_while_enabling_stops_the_arm() -> None:
    """The error callback is registered once the arm is enabled; a fault the controller
    raised in between is read back then, and stops the arm."""
    with TwinArm() as twin:
        real_set_state = twin.set_state

        def faulty_set_state(state: int = 0) -> int:
            code = real_set_state(state)  # enabling's last call succeeds, then a fault
            twin._raise_error(22)  # a self-collision, say
            return code

        twin.set_state = faulty_set_state
        with _arm(twin) as arm:
            assert arm.stopped is not None and "22" in arm.stopped


def test_ctrl_c_during_a_gripper_move_stops_the_arm() -> None:
    """Ctrl-C while the SDK waits on the fingers (up to its timeout) is a stop, logged as
    one, like Ctrl-C during a stream."""
    with TwinArm() as twin, _arm(twin, gripper=True) as arm:

        def interrupted(*args: object, **kwargs: object) -> int:
            raise KeyboardInterrupt

        twin.set_gripper_position = interrupted
        with pytest.raises(KeyboardInterrupt):
            arm.gripper(0.02)
        assert arm.stopped == "gripper move interrupted (KeyboardInterrupt)"
        assert "emergency_stop" in [c.name for c in twin.calls[-3:]] and twin.state == 4
        assert arm.events[-1] == "STOP: gripper move interrupted (KeyboardInterrupt)"


def test_a_stop_the_controller_does_not_take_is_said_so() -> None:
    """The SDK's emergency_stop returns nothing, even when its retries gave up: the state
    is read back, state 4 asked for once more, and a controller still not stopping is
    named in the STOP line."""
    with TwinArm() as twin, _arm(twin) as arm:
        twin.emergency_stop = lambda: None
        twin.set_state = lambda state=0: 1
        arm.stop("test")
        assert arm.events[-1].startswith("STOP: test (the controller then reported state 0")
    with TwinArm() as twin, _arm(twin) as arm:
        twin.emergency_stop = lambda: None
        arm.stop("test")  # state 4 taken at the second ask: a plain STOP line
        assert twin.state == 4 and arm.events[-1] == "STOP: test"


def test_arm_that_stops_reporting_is_stopped_by_the_watchdog() -> None:
    """The controller goes quiet mid-stream: the watchdog stops the arm while the
    blocked command still waits, within its timeout (3 periods) plus one poll."""
    from more.sim.twin import SILENT_REPLY_S

    with TwinArm() as twin, _arm(twin) as arm:
        start = arm.tool_pose()
        P = np.repeat(start[None], 6, axis=0)
        P[:, 1, 3] += np.linspace(0.005, 0.03, 6)
        twin.misbehave(silent_after=twin.servo_count + 2)
        stopped_at: list[float] = []
        real_stop = twin.emergency_stop

        def timed_stop() -> None:
            stopped_at.append(time.monotonic())
            real_stop()

        twin.emergency_stop = timed_stop
        sent: list[float] = []
        with pytest.raises(DriverFault) as err:
            arm.stream(P, None, on_period=lambda: sent.append(time.monotonic()))
        assert len(sent) == 2 and len(stopped_at) == 1
        late = stopped_at[0] - sent[-1]
        timeout = arm.watchdog.timeout_s
        assert timeout <= late < timeout * 1.25 + 0.05 < SILENT_REPLY_S
        names = [c.name for c in twin.calls]
        assert names.index("emergency_stop") < len(names) - 1  # before the blocked call returned
        assert twin.calls[-1].code == 3 and "watchdog" in str(err.value)


def test_unreachable_twin_fails_connect_with_the_sdk_meaning() -> None:
    with TwinArm() as twin:
        twin.misbehave(unreachable=True)
        with pytest.raises(DriverFault, match="not connected"):
            _arm(twin).__enter__()


def test_gripper_width_crosses_in_pulses_and_is_clipped() -> None:
    with TwinArm() as twin, _arm(twin, gripper=True) as arm:
        arm.gripper(0.04)
        call = [c for c in twin.calls if c.name == "set_gripper_position"][-1]
        assert call.args[0] == pytest.approx(400.0) and call.kwargs["wait"] is True
        assert arm.read().width == pytest.approx(0.04)
        arm.gripper(0.5)  # wider than the gripper opens
        assert arm.read().width == pytest.approx(SafetyLimits().max_width)
    with TwinArm() as twin, _arm(twin) as arm, pytest.raises(MoreError, match="no gripper"):
        arm.gripper(0.04)


def test_a_stream_stops_on_its_target_without_overshoot() -> None:
    """From rest to a waypoint 10 cm below: the tool comes down at the speed limit,
    brakes in time, and never passes the target (a push's floor target stays a floor)."""
    layer = SafetyLayer(SafetyLimits(), 0.05)
    start = _pose((0.45, 0.0, 0.13), (0, 0, 0))
    target = _pose((0.45, 0.0, 0.03), (0, 0, 0))
    f = layer.filter(start, target[None], None, 0.0)
    z = f.poses[:, 2, 3]
    assert z.min() >= 0.03 - 1e-9 and z[-1] == pytest.approx(0.03, abs=1e-4)
    assert np.all(np.diff(z) <= 1e-12)  # monotone: no bounce


def test_ctrl_c_mid_stream_stops_the_arm_first() -> None:
    with TwinArm() as twin:
        arm = _arm(twin).__enter__()
        P = np.repeat(arm.tool_pose()[None], 8, axis=0)
        P[:, 0, 3] += np.linspace(0.004, 0.032, 8)
        sent = 0

        def interrupt() -> None:
            nonlocal sent
            sent += 1
            if sent == 3:
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            arm.stream(P, None, on_period=interrupt)
        names = [c.name for c in twin.calls]
        assert names[-2:] == ["emergency_stop", "get_state"]  # the stop, then its check
        assert names.count("set_servo_cartesian") == 3
        assert arm.stopped is not None and "KeyboardInterrupt" in arm.stopped
        arm.__exit__(KeyboardInterrupt, KeyboardInterrupt(), None)
        assert twin.state == A.STATE_STOP and not twin.connected


def test_closing_leaves_the_arm_stopped() -> None:
    with TwinArm() as twin:
        with _arm(twin) as arm:
            arm.home()
        assert twin.state == A.STATE_STOP
        assert [c.name for c in twin.calls][-2:] == ["set_state", "disconnect"]

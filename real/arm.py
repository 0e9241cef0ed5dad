"""The robot arm: the ``Arm`` protocol and its xArm backend (``xarm-python-sdk``).

Data flow of one stream: plan waypoints (``T_base_tool``, metres) -> the safety layer
(:mod:`more.real.safety`: refuse or clip) -> ``T_base_flange = T_base_tool @
T_tool_flange`` -> SDK units (:func:`pose_to_sdk`: mm and degrees) ->
``set_servo_cartesian`` once per control period, each return code checked.

Units cross the boundary in one place, :func:`pose_to_sdk` and :func:`pose_from_sdk`:
the SDK speaks millimetres and degrees, roll-pitch-yaw about the fixed x, y, z axes;
the toolkit speaks metres, radians and 4x4 transforms. The gripper speaks pulses
(:data:`GRIPPER_PULSES_PER_M`).

Every SDK call goes through :meth:`XArm._call`: a non-zero code stops the arm and
raises :class:`~more.plan.driver.DriverFault` with the code and its meaning, read
from the SDK's own code tables at run time (:func:`code_meaning`). The backend
takes an SDK-shaped object: ``XArmAPI`` from :func:`open_xarm`, or any object with
the same methods (the twin the CLI wires in for tests and rehearsals).

Forward kinematics (:class:`Kinematics`) runs pybullet on the xArm6 URDF that
pybullet_data ships (end effector ``link6``, the flange), so tool points come
from the measured joints, not from the command.
"""

from __future__ import annotations

import contextlib
import ipaddress
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
from scipy.spatial.transform import Rotation

from more.core.errors import MoreError
from more.plan.driver import DriverFault
from more.real.safety import Filtered, SafetyLayer, SafetyLimits, Watchdog

XARM_CONTROL_PORT = 502
"""The controller's command port (Modbus-TCP framing)."""
XARM_REPORT_PORT = 30001
"""The controller's report port: it pushes the arm's state as soon as one connects."""
CONNECT_TIMEOUT_S = 5.0
"""An unreachable address fails within this long."""
PROBE_SHARE = 0.5
"""The share of the connect timeout the report-port probe may take."""
MODE_SERVO = 1
STATE_READY = 0
STATE_STOP = 4
GRIPPER_PULSES_PER_M = 850 / 0.085
"""The xArm Gripper: 850 pulses fully open at 85 mm."""
GRIPPER_DEADBAND_M = 0.001
"""Gripper commands closer than this to the last one are not resent."""
REDUCED_MARGIN_M = 0.02
"""The controller's reduced-mode box is the flange's reach of our box plus this."""
REDUCED_SPEED_FACTOR = 1.2
"""The controller's reduced-mode TCP speed: our tool speed limit times this (the flange
moves a little faster than the tool tip while the tool turns)."""
TRACKING_TOL = 0.005
"""A measured tool pose this close (metres, and rotation-matrix entries) to the last
command is the servo still tracking it: the next stream continues from the command."""
FK_AGREE_M = 0.002
"""The controller's own flange pose and our FK of its joints must agree this well."""
XARM6_URDF = "xarm/xarm6_robot.urdf"
FLANGE_LINK = 6
ARM_JOINTS = (1, 2, 3, 4, 5, 6)
HOME_T_BASE_TOOL = ((1.0, 0.0, 0.0, 0.45), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.25),
                    (0.0, 0.0, 0.0, 1.0))  # fmt: skip
"""Where :meth:`XArm.home` takes the tool: above the middle of the workspace, upright."""


# ------------------------------------------------------------------ units, in one place


def pose_to_sdk(T_base_flange: np.ndarray) -> list[float]:
    """4x4 metres -> ``[x, y, z, roll, pitch, yaw]`` in mm and degrees.

    The SDK's angles are fixed-axis x, y, z: ``R = Rz(yaw) Ry(pitch) Rx(roll)``. Closed
    form in numpy (scipy's Rotation costs 0.1 ms a call, once per control period).
    """
    T = np.asarray(T_base_flange, dtype=np.float64)
    R = T[:3, :3]
    pitch = -np.arcsin(np.clip(R[2, 0], -1.0, 1.0))
    if abs(R[2, 0]) < 1.0 - 1e-12:
        roll = np.arctan2(R[2, 1], R[2, 2])
        yaw = np.arctan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: pitch at +-90 degrees, put it all in yaw
        roll, yaw = 0.0, np.arctan2(-R[0, 1], R[1, 1])
    return [*(T[:3, 3] * 1000.0).tolist(), *np.degrees([roll, pitch, yaw]).tolist()]


def pose_from_sdk(pose: Any) -> np.ndarray:
    """``[x, y, z, roll, pitch, yaw]`` in mm and degrees -> 4x4 in metres."""
    v = np.asarray(pose, dtype=np.float64)[:6]
    r, p, y = np.radians(v[3:6])
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    T = np.eye(4)
    T[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    T[:3, 3] = v[:3] / 1000.0
    return T


def joints_from_sdk(angles: Any) -> np.ndarray:
    """The SDK's joint list (degrees, 7 slots on a 6-axis arm) -> 6 radians."""
    return np.radians(np.asarray(angles, dtype=np.float64)[: len(ARM_JOINTS)])


def width_to_sdk(width_m: float) -> float:
    return float(width_m) * GRIPPER_PULSES_PER_M


def width_from_sdk(pulses: float) -> float:
    return float(pulses) / GRIPPER_PULSES_PER_M


# ------------------------------------------------------------------ codes


def code_meaning(code: int, error_code: int = 0) -> str:
    """The SDK's name for a return code, and the controller's title for its error.

    Read from the installed SDK's tables (``xarm.x3.code.APIState``, the controller
    error and warning maps in ``xarm.core.config.x_code``), not copied.
    """
    from xarm.core.config import x_code
    from xarm.x3.code import APIState

    names = {v: k for k, v in vars(APIState).items() if isinstance(v, int) and k.isupper()}
    text = names.get(code, "unknown code").lower().replace("_", " ")
    if error_code:
        title = x_code.ControllerError(error_code).title["en"]
        text += f"; controller error {error_code}: {title}"
    return text


def controller_message(error_code: int, warn_code: int) -> str:
    from xarm.core.config import x_code

    parts = []
    if error_code:
        parts.append(f"error {error_code}: {x_code.ControllerError(error_code).title['en']}")
    if warn_code:
        parts.append(f"warning {warn_code}: {x_code.ControllerWarn(warn_code).title['en']}")
    return "; ".join(parts)


# ------------------------------------------------------------------ connecting


def parse_address(address: str) -> str:
    """``xarm://192.168.1.200`` -> the controller's IPv4 address (one line if malformed)."""
    prefix = "xarm://"
    if not address.startswith(prefix):
        raise MoreError(
            f"robot address {address!r}: write it as xarm://IP, e.g. xarm://192.168.1.200"
        )
    host = address[len(prefix) :].rstrip("/")
    try:
        return str(ipaddress.IPv4Address(host))
    except ValueError:
        raise MoreError(f"robot address {address!r}: {host!r} is not an IPv4 address") from None


@contextlib.contextmanager
def _restore_socket_timeout() -> Iterator[None]:
    """The SDK sets the process-wide default socket timeout to 1 s; put it back."""
    before = socket.getdefaulttimeout()
    try:
        yield
    finally:
        socket.setdefaulttimeout(before)


def _probe(ip: str, deadline: float) -> None:
    """Connect to the report port and wait for the first report bytes, by ``deadline``."""
    left = max(0.1, deadline - time.monotonic())
    try:
        with socket.create_connection((ip, XARM_REPORT_PORT), timeout=left) as s:
            s.settimeout(max(0.1, deadline - time.monotonic()))
            if not s.recv(1):
                raise OSError("the connection closed without a report")
    except OSError as exc:
        why = "timed out" if isinstance(exc, TimeoutError) else str(exc) or type(exc).__name__
        raise MoreError(
            f"xarm://{ip}: no xArm controller answers ({why}); check the cable, the "
            "controller's power and that this computer is on its subnet (docs/real.md)"
        ) from None


def open_xarm(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> Any:
    """An ``XArmAPI`` connected to ``xarm://IP``, or one ``MoreError`` line within
    ``timeout_s`` when nothing answers there. The SDK's socket default is undone."""
    ip = parse_address(address)
    t0 = time.monotonic()
    before = socket.getdefaulttimeout()
    with _restore_socket_timeout():
        _probe(ip, t0 + PROBE_SHARE * timeout_s)
    from xarm.wrapper import XArmAPI

    got: dict[str, Any] = {}

    def work() -> None:
        try:
            # forbid_uds: never talk to a controller process on this machine instead
            # of the address asked for.
            got["arm"] = XArmAPI(ip, is_radian=False, do_not_open=False, forbid_uds=True)
        except Exception as exc:  # the SDK raises a bare Exception on connect failures
            got["error"] = exc
        finally:
            socket.setdefaulttimeout(before)

    # The SDK's own connect can take 12 s on a device that accepts but never answers:
    # it runs in a thread, and is abandoned (and disconnected when it returns) at the
    # deadline.
    worker = threading.Thread(target=work, name="xarm-connect", daemon=True)
    worker.start()
    worker.join(max(0.0, t0 + timeout_s - 0.1 - time.monotonic()))
    if worker.is_alive():

        def reap() -> None:
            worker.join()
            if "arm" in got:
                with contextlib.suppress(Exception):
                    got["arm"].disconnect()

        threading.Thread(target=reap, daemon=True).start()
        raise MoreError(f"xarm://{ip}: the controller did not finish connecting in {timeout_s:g} s")
    if "error" in got:
        raise MoreError(f"xarm://{ip}: the SDK could not connect ({got['error']})")
    return got["arm"]


# ------------------------------------------------------------------ kinematics


class Kinematics:
    """Forward kinematics of the xArm6 flange, pybullet on pybullet_data's URDF."""

    def __init__(self) -> None:
        import pybullet as p
        import pybullet_data
        import pybullet_utils.bullet_client as bc

        urdf = Path(pybullet_data.getDataPath()) / XARM6_URDF
        if not urdf.exists():
            raise MoreError(f"the xArm6 URDF is missing from pybullet_data ({XARM6_URDF})")
        from more.core.io import quiet_stdout

        with quiet_stdout():  # pybullet echoes its argv on connecting
            self.client: Any = bc.BulletClient(connection_mode=p.DIRECT)
        self.body = self.client.loadURDF(str(urdf), useFixedBase=True)
        self._lock = threading.Lock()

    def flange(self, joints_rad: np.ndarray) -> np.ndarray:
        """``T_base_flange`` (4x4, metres) at six joint angles (radians)."""
        c = self.client
        with self._lock:
            for j, q in zip(ARM_JOINTS, joints_rad, strict=True):
                c.resetJointState(self.body, j, float(q))
            s = c.getLinkState(self.body, FLANGE_LINK, computeForwardKinematics=True)
        T = np.eye(4)
        T[:3, :3] = np.asarray(c.getMatrixFromQuaternion(s[5])).reshape(3, 3)
        T[:3, 3] = s[4]
        return T

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None


# ------------------------------------------------------------------ the protocol


class ArmState(NamedTuple):
    T_base_flange: np.ndarray
    """4x4, metres: forward kinematics of the measured joints."""
    joints: np.ndarray
    """``(6,)`` radians."""
    width: float
    """Gripper opening, metres (0 without a gripper)."""


class Streamed(NamedTuple):
    poses: np.ndarray
    """``(T', 4, 4)`` ``T_base_tool`` actually sent, after the safety layer."""
    widths: np.ndarray
    clipped: list[str]


@runtime_checkable
class Arm(Protocol):
    """A position-controlled arm with an optional gripper; a context manager."""

    dt: float
    """Control period, seconds."""
    T_flange_tool: np.ndarray
    safety: SafetyLimits

    def __enter__(self) -> Arm: ...
    def __exit__(self, *exc: object) -> None: ...
    def home(self) -> Streamed:
        """Move the tool to the home pose through the safety layer."""
        ...

    def stream(
        self, poses: np.ndarray, widths: np.ndarray | None, on_period: Callable[[], None] | None
    ) -> Streamed:
        """Send ``T_base_tool`` waypoints, one per control period (safety-filtered)."""
        ...

    def gripper(self, width: float) -> None:
        """Open or close the gripper to ``width`` metres and wait."""
        ...

    def read(self) -> ArmState: ...
    def tool_pose(self) -> np.ndarray:
        """``T_base_tool`` from the measured joints."""
        ...

    def stop(self, reason: str) -> None:
        """Stop now (safe from any thread); later commands raise ``DriverFault``."""
        ...

    def hold(self) -> None:
        """Hold where it is now (state 4), from any thread: what a closing driver does
        first. The controller refuses motion until the arm is enabled again."""
        ...


# ------------------------------------------------------------------ the xArm backend


TOOL_MOUNT_M = 0.05
"""The default mount: the tool's origin this far out along the flange's axis."""


def mount(offset_m: float = TOOL_MOUNT_M) -> np.ndarray:
    """``T_flange_tool`` of a tool mounted ``offset_m`` out along the flange's z axis, its
    z axis up when the flange points down (the toolkit's tools are upright in the world)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", np.pi).as_matrix()
    T[2, 3] = offset_m
    return T


def _default_T_flange_tool() -> np.ndarray:
    return mount()


@dataclass
class XArmConfig:
    """How the backend drives an xArm."""

    control_hz: float = 20.0
    """Servo rate, Hz: one waypoint per period."""
    T_flange_tool: np.ndarray = field(default_factory=_default_T_flange_tool)
    """4x4, metres: the tool frame in the flange frame (the task config's mount)."""
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    tool_points: np.ndarray | None = None
    """``(M, 3)`` metres: the tool's surface in its own frame, at every opening it may use.
    With them no point of the tool is commanded within ``TABLE_CLEARANCE_M`` of the table
    (:class:`~more.real.safety.SafetyLayer`); ``more run --driver real`` always passes
    its task's tool."""
    gripper: bool = False
    """The arm carries the xArm Gripper."""
    realtime: bool = True
    """Pace the stream to the wall clock (a twin steps its own clock instead)."""
    watchdog_periods: int = 3
    """The watchdog stops the arm after this many periods without news."""
    clear_error: bool = False
    """Clear an error the controller already reports at connect (a person has checked the
    cell). Without it such a connect is refused, naming the error: a collision stop is
    not cleared behind anyone's back."""
    motion: bool = True
    """Enable the arm for motion at connect. False (a dry run): the arm is never enabled
    and every motion command is refused; the connect still writes the controller's
    limits and fence (and clears its warnings), and a stop or close still holds it."""

    def __post_init__(self) -> None:
        T = np.asarray(self.T_flange_tool, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise MoreError(f"T_flange_tool must be a finite 4x4 transform, got {T.shape}")
        if not np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-6):
            raise MoreError("T_flange_tool's rotation is not a rotation")
        if not 1.0 <= self.control_hz <= 250.0:
            raise MoreError(f"control_hz must be within 1..250 Hz, got {self.control_hz}")
        if self.watchdog_periods < 1:
            raise MoreError("watchdog_periods must be at least 1")
        self.T_flange_tool = T


SPIN_S = 0.005
"""The pacer sleeps until this long before a period's start, then spins: a sleeping
thread wakes late by the OS's and the interpreter's scheduling, a spinning one does not."""


LATE_S = 0.002
"""A command sent more than this after its period's start restarts the period grid."""


def _wait_until(t: float) -> None:
    left = t - time.monotonic()
    if left > SPIN_S:
        time.sleep(left - SPIN_S)
    while time.monotonic() < t:
        pass


class XArm:
    """The xArm backend of :class:`Arm` on an SDK-shaped object (see the module docstring).

    ``with XArm(sdk, cfg) as arm:`` clears old errors, sets the controller's reduced
    mode (box and TCP speed, so it enforces them even if this process dies), enters
    servo mode and registers the error/warning callback; leaving stops the arm.
    """

    def __init__(self, sdk: Any, cfg: XArmConfig, log: Callable[[str], None] | None = None) -> None:
        self.sdk = sdk
        self.cfg = cfg
        self.dt = 1.0 / cfg.control_hz
        self.T_flange_tool = cfg.T_flange_tool
        self.T_tool_flange = np.linalg.inv(cfg.T_flange_tool)
        self.safety = cfg.safety
        # The flange's speed is limited as well as the tool's: the controller's own limit
        # (set_reduced_max_tcp_speed) is on the flange, our TCP.
        flange = self.T_tool_flange[:3, 3]
        self.layer = SafetyLayer(cfg.safety, self.dt, cfg.tool_points, flange)
        self.kin = Kinematics()
        self.log = log or (lambda line: None)
        self.events: list[str] = []
        self.stopped: str | None = None
        self._width_sent: float | None = None
        self._last_sent: np.ndarray | None = None
        self._lock = threading.RLock()
        self.watchdog = Watchdog(cfg.watchdog_periods * self.dt, self.stop)

    # -------------------------------------------------------------- SDK calls

    def _note(self, line: str) -> None:
        self.events.append(line)
        self.log(line)

    def _fault(self, what: str, code: int) -> DriverFault:
        err = int(getattr(self.sdk, "error_code", 0) or 0)
        message = f"xArm {what} returned code {code} ({code_meaning(code, err)})"
        self.stop(message)
        return DriverFault(message)

    def _call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        """One SDK call; refuses after a stop, checks the code, returns any value."""
        if self.stopped is not None:
            raise DriverFault(f"the arm is stopped: {self.stopped}")
        ret = getattr(self.sdk, name)(*args, **kwargs)
        # A bare code, (code, value), or (set_fence_mode) the command's reply list [code].
        if isinstance(ret, (tuple, list)):
            code, value = ret[0], (ret[1] if len(ret) > 1 else None)
        else:
            code, value = ret, None
        if self.stopped is not None:  # stopped by the watchdog or the callback meanwhile
            after = (
                f" ({name} then returned code {code}: {code_meaning(int(code))})" if code else ""
            )
            raise DriverFault(f"the arm is stopped: {self.stopped}{after}")
        if code != 0:
            raise self._fault(name, int(code))
        return value

    def _on_error_warn(self, data: dict[str, Any]) -> None:
        err, warn = int(data.get("error_code", 0) or 0), int(data.get("warn_code", 0) or 0)
        if err or warn:
            self.stop(f"controller reported {controller_message(err, warn)}")

    # -------------------------------------------------------------- protocol

    def __enter__(self) -> XArm:
        try:
            self.connect()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if exc[0] is not None and self.stopped is None:
            self.stop(f"stopped on {getattr(exc[0], '__name__', 'an exception')}")
        self.close()

    def recover(self) -> None:
        """After a stop, once a person has checked the cell: clear the controller's error,
        set the limits and servo mode again, and accept commands again."""
        with self._lock:
            self.stopped = None
            self.watchdog.tripped = None
            self._last_sent = None
        self._note("recover: clearing the stop")
        self._enable()

    def connect(self) -> None:
        err, warn = (int(c or 0) for c in self._call("get_err_warn_code"))
        if err and not self.cfg.clear_error:
            raise MoreError(
                f"xArm: the controller reports {controller_message(err, 0)}; check the cell "
                "(what stopped it?), then clear it in xArm Studio or rerun with --clear-error"
            )
        if err or warn:
            self._note(f"connect: clearing the controller's {controller_message(err, warn)}")
        self._enable()
        if self.sdk.register_error_warn_changed_callback(self._on_error_warn) is False:
            self.stop("the SDK refused the error callback")
            raise MoreError("xArm: the SDK refused the error callback; the arm is stopped")
        # Registered after enabling (clearing an error then a warning would report the
        # warning alone in between): so a fault raised while enabling is read here.
        err, warn = (int(c or 0) for c in self._call("get_err_warn_code"))
        if err or warn:
            self._on_error_warn({"error_code": err, "warn_code": warn})

    def _enable(self) -> None:
        s = self.cfg.safety
        lo = np.asarray(s.workspace_min)
        hi = np.asarray(s.workspace_max)
        reach = float(np.linalg.norm(self.T_flange_tool[:3, 3])) + REDUCED_MARGIN_M
        lo_flange = lo - reach
        # The flange's floor: the tool's, upright, plus the flange's height over the tool
        # centre then (less the margin, for a tool held a little tilted).
        upright = self.layer.floor(np.eye(3)) + float(self.T_tool_flange[2, 3])
        lo_flange[2] = max(lo_flange[2], upright - REDUCED_MARGIN_M)
        box = np.stack([hi + reach, lo_flange], axis=1).reshape(-1) * 1000.0  # xmax, xmin, ...
        self._call("clean_error")
        self._call("clean_warn")
        if self.cfg.motion:
            self._call("motion_enable", enable=True)
        self._call("set_reduced_tcp_boundary", [round(float(b)) for b in box])
        self._call("set_reduced_max_tcp_speed", round(s.max_speed * REDUCED_SPEED_FACTOR * 1000.0))
        self._call("set_reduced_mode", True)
        # The boundary is the safety fence's: enforced (error 35) only with fence mode on.
        self._call("set_fence_mode", True)
        if self.cfg.motion:
            self._call("set_mode", MODE_SERVO)
            self._call("set_state", STATE_READY)
            if self.cfg.gripper:
                self._call("set_gripper_mode", 0)
                self._call("set_gripper_enable", True)
        self._note(
            f"{'enabled' if self.cfg.motion else 'not enabled (dry run)'}: reduced mode and "
            f"fence, box {np.round(box).astype(int).tolist()} mm, "
            f"{s.max_speed * REDUCED_SPEED_FACTOR * 1000:.0f} mm/s"
        )

    def _may_move(self) -> None:
        if not self.cfg.motion:
            raise DriverFault("the arm was connected for a dry run, not enabled: it never moves")

    def read(self) -> ArmState:
        joints = joints_from_sdk(self._call("get_servo_angle", is_radian=False))
        T = self.kin.flange(joints)
        own = pose_from_sdk(self._call("get_position", is_radian=False))
        off = float(np.linalg.norm(own[:3, 3] - T[:3, 3]))
        if off > FK_AGREE_M:
            self.stop("forward kinematics disagree with the controller")
            raise DriverFault(
                f"xArm: the controller's flange is {off * 1e3:.1f} mm from our forward "
                "kinematics of its joints (another arm model, or a TCP offset set on it?)"
            )
        width = width_from_sdk(self._call("get_gripper_position")) if self.cfg.gripper else 0.0
        self.watchdog.feed()
        return ArmState(T, joints, width)

    def tool_pose(self) -> np.ndarray:
        T: np.ndarray = self.read().T_base_flange @ self.T_flange_tool
        return T

    def stream(
        self, poses: np.ndarray, widths: np.ndarray | None,
        on_period: Callable[[], None] | None = None,
    ) -> Streamed:  # fmt: skip
        """See :class:`Arm`. ``on_period`` runs after each command (perception checks)."""
        self._may_move()
        state = self.read()
        start = state.T_base_flange @ self.T_flange_tool
        last = self._last_sent
        if last is not None and np.abs(last - start).max() < TRACKING_TOL:
            # Continue from the last command, not from the measured pose: the commands
            # then stay continuous (the servo's tracking error is not a step).
            start = last
        f: Filtered = self.layer.filter(start, poses, widths, state.width)
        self.events.extend(f.clipped)  # the caller logs them with its episode
        self.watchdog.arm()
        t_next = time.monotonic()
        try:
            for T, w in zip(f.poses, f.widths, strict=True):
                sent = time.monotonic()  # the period's start as this command saw it
                self._send(T, float(w))
                if on_period is not None:
                    on_period()
                if self.cfg.realtime:
                    # A period that ran late moves the grid to its command: catching up
                    # would send the next steps back to back (a 10 mm step 1 ms after
                    # the last is 10 m/s), where each must wait a period.
                    t_next = (sent if sent - t_next > LATE_S else t_next) + self.dt
                    _wait_until(t_next)
        except BaseException as exc:  # Ctrl-C included: stop before anything else
            if self.stopped is None:
                self.stop(f"stream interrupted ({type(exc).__name__})")
            raise
        finally:
            self.watchdog.disarm()
        return Streamed(f.poses, f.widths, f.clipped)

    def _send(self, T_base_tool: np.ndarray, width: float) -> None:
        mvpose = pose_to_sdk(T_base_tool @ self.T_tool_flange)
        self._call("set_servo_cartesian", mvpose, is_radian=False)
        self._last_sent = T_base_tool.copy()
        self.watchdog.feed()
        if self.cfg.gripper and (
            self._width_sent is None or abs(width - self._width_sent) > GRIPPER_DEADBAND_M
        ):
            self._call("set_gripper_position", width_to_sdk(width), wait=False)
            self._width_sent = width

    def home(self) -> Streamed:
        T = np.asarray(HOME_T_BASE_TOOL, dtype=np.float64)
        return self.stream(T[None], None)

    def gripper(self, width: float) -> None:
        if not self.cfg.gripper:
            raise MoreError("this arm has no gripper configured")
        self._may_move()
        w = float(np.clip(width, 0.0, self.safety.max_width))
        try:
            self._call("set_gripper_position", width_to_sdk(w), wait=True)
        except BaseException as exc:  # Ctrl-C while the SDK waits on the fingers: stop first
            if self.stopped is None:
                self.stop(f"gripper move interrupted ({type(exc).__name__})")
            raise
        self._width_sent = w

    def stop(self, reason: str) -> None:
        with self._lock:
            first = self.stopped is None
            if first:
                self.stopped = reason
        if first:
            try:
                self.sdk.emergency_stop()  # returns None; state 4 stops all motion
            except Exception as exc:  # the SDK's own stop failed: ask for state 4 instead
                self._note(f"STOP: emergency_stop raised {type(exc).__name__}: {exc}")
                self.hold()
            # emergency_stop reports nothing (it gives up silently after its retries):
            # read the state back, and say so where the controller is not stopping.
            state = self._state()
            if state != STATE_STOP:
                self.hold()
                state = self._state()
            self._note(f"STOP: {reason}" + ("" if state == STATE_STOP else (
                f" (the controller then reported state {state}, not {STATE_STOP}: the arm "
                "may still move; use its emergency button)" if state is not None else
                " (the controller's state could not be read: check the arm)")))  # fmt: skip

    def _state(self) -> int | None:
        """The controller's state now (4: stopping), or None where it does not answer."""
        try:
            code, state = self.sdk.get_state()
        except Exception:
            return None
        return int(state) if code == 0 else None

    def hold(self) -> None:
        """State 4 now (the arm holds where it is), from any thread: what a driver does
        first when it closes. The controller refuses motion in state 4 until it is
        enabled again (a new connect, or :meth:`recover`)."""
        with contextlib.suppress(Exception):
            self.sdk.set_state(STATE_STOP)

    def close(self) -> None:
        """Stop (state 4: the arm holds, whatever ran before, a stop included) and
        disconnect."""
        self.hold()
        self.watchdog.close()
        with contextlib.suppress(Exception):
            self.sdk.release_error_warn_changed_callback(self._on_error_warn)
        with contextlib.suppress(Exception):
            self.sdk.disconnect()
        self.kin.close()

"""A twin of the xArm6 at its SDK boundary: a pybullet world behind ``XArmAPI``'s methods.

:class:`TwinArm` has the subset of ``xarm.wrapper.XArmAPI`` that the real backend
(``more.real.arm.XArm``) calls, with the same names, signatures, units (mm,
degrees, gripper pulses) and return codes (0 ok, negative on the SDK side,
positive from the controller; reads return ``(code, value)``). It knows nothing of
``more.real``: the CLI hands it to the backend as the SDK object.

The world is :class:`~more.sim.driver.SimDriver`'s (the task's table, object and
tool, seeded the same way), plus the xArm6 URDF of pybullet_data at the base
frame's origin. The arm is kinematic: each ``set_servo_cartesian`` solves IK for
the commanded flange pose, sets the joints, and drives the tool, welded to the
flange by ``T_flange_tool``, through one control period of physics, so pushed and
grasped objects move. Without a task (``task=None``) there is only the arm, and a
command costs an IK solve (fuzzing).

Like the controller in reduced mode, it refuses a servo target outside the reduced
TCP boundary or faster than the reduced TCP speed (controller errors 35 and 24:
the arm stops, state 4). Every call is recorded in :attr:`TwinArm.calls` with the
twin's clock. :meth:`TwinArm.misbehave` makes it fail the way hardware does.

:meth:`TwinArm.render` renders the world's cameras (:mod:`more.sim.render`):
``{serial: (colour uint8 (H, W, 3) RGB, depth uint16 (H, W) mm)}``, for a virtual
camera rig to feed on; a dropped camera is missing from the dict.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from more.core.camera import CameraInfo
from more.core.errors import MoreError

TWIN_URDF = "xarm/xarm6_robot.urdf"
FLANGE_LINK = 6
ARM_JOINTS = (1, 2, 3, 4, 5, 6)
IK_ITERATIONS = 100
IK_RESTARTS = 20
IK_RESIDUAL_M = 1e-5
IK_TOL_M = 1e-3
IK_TOL_RAD = 1e-2
"""An IK solution farther than these from the command is a kinematic error."""
IK_CLOSE_M = 2e-4
IK_CLOSE_RAD = 2e-3
"""Restarts stop once this close (what a servo tracks to)."""
HOLD_FORCE_N = 1e4
SILENT_REPLY_S = 0.5
"""How long a read blocks before timing out while the twin 'stops reporting'."""
CODE_NOT_CONNECTED = -1
CODE_NOT_READY = -2
CODE_HAS_ERROR = 1
CODE_TIMEOUT = 3
ERROR_KINEMATIC = 21
ERROR_SPEED = 24
ERROR_BOUNDARY = 35
GRIPPER_MAX_PULSES = 850.0
GRIPPER_M_PER_PULSE = 0.085 / 850.0
HOME_JOINTS_DEG = (0.0, -30.0, -30.0, 0.0, 60.0, 0.0)
"""Joints the twin starts in when it has no task (flange down, in front of the base)."""


class Call(NamedTuple):
    t: float
    """The twin's clock, seconds (one control period per servo command)."""
    name: str
    args: tuple[Any, ...]
    kwargs: dict[str, Any]
    code: int


@dataclass
class Misbehaviour:
    """How the twin fails (all off by default)."""

    error_after: int | None = None
    """After this many servo commands, raise controller error ``error_code``."""
    error_code: int = 31
    silent_after: int | None = None
    """After this many servo commands, every read and servo command blocks for
    ``SILENT_REPLY_S`` and times out (the controller stopped answering)."""
    unreachable: bool = False
    """Every call returns 'not connected'."""
    dropped: set[str] = field(default_factory=set)
    """Camera serials that render nothing ..."""
    drop_after: int = 0
    """... once this many servo commands were received."""


class TwinArm:
    """See the module docstring. ``T_flange_tool`` (4x4, metres) mounts the task's tool."""

    def __init__(
        self, task: Any = None, seed: int = 0, T_flange_tool: np.ndarray | None = None,
        control_hz: float = 20.0,
    ) -> None:  # fmt: skip
        import pybullet as p
        import pybullet_data

        self.dt = 1.0 / control_hz
        self.T_flange_tool = np.eye(4) if T_flange_tool is None else np.asarray(T_flange_tool)
        self.calls: list[Call] = []
        self.t = 0.0
        self.bad = Misbehaviour()
        self.servo_count = 0
        self.error_code = 0
        self.warn_code = 0
        self.state = 4
        self.mode = 0
        self.connected = True
        self.reduced = False
        self.fence = False
        self._boundary: list[int] | None = None
        self._max_speed: float | None = None
        self._callbacks: list[Callable[[dict[str, Any]], None]] = []
        self._gripper_pulses = GRIPPER_MAX_PULSES
        self._lock = threading.RLock()
        self.driver: Any = None
        self.cameras: dict[str, tuple[CameraInfo, np.ndarray]] = {}
        self._visual: Any = None
        self.board: tuple[Any, np.ndarray, np.ndarray] | None = None
        if task is not None:
            from more.sim.driver import SimDriver, SimDriverConfig

            self.driver = SimDriver(SimDriverConfig(task=task, seed=seed, control_hz=control_hz))
            self.client: Any = self.driver.scene.client
            self._gripper_pulses = self.driver.width / GRIPPER_M_PER_PULSE
        else:
            import pybullet_utils.bullet_client as bc

            from more.core.io import quiet_stdout

            with quiet_stdout():  # pybullet echoes its argv on connecting
                self.client = bc.BulletClient(connection_mode=p.DIRECT)
        urdf = Path(pybullet_data.getDataPath()) / TWIN_URDF
        self.body = self.client.loadURDF(str(urdf), useFixedBase=True)
        # The arm is kinematic and touches nothing; the welded tool does the contact.
        for link in range(-1, self.client.getNumJoints(self.body)):
            self.client.setCollisionFilterGroupMask(self.body, link, 0, 0)
        if self.driver is not None:
            start = self.driver.pose @ np.linalg.inv(self.T_flange_tool)
            self._set_joints(np.radians(HOME_JOINTS_DEG))
            if not self._solve(start):
                raise MoreError("twin: the task's start pose is out of the xArm6's reach")
        else:
            self._set_joints(np.radians(HOME_JOINTS_DEG))

    # ------------------------------------------------------------------ internals

    def _record(self, name: str, args: tuple[Any, ...], kwargs: dict[str, Any], code: int) -> int:
        self.calls.append(Call(self.t, name, args, dict(kwargs), code))
        return code

    def _gate(self, name: str, args: tuple[Any, ...], kwargs: dict[str, Any]) -> int | None:
        """The code a call fails with before it does anything, or None."""
        if self.bad.unreachable or not self.connected:
            return self._record(name, args, kwargs, CODE_NOT_CONNECTED)
        return None

    def _raise_error(self, code: int) -> None:
        self.error_code = code
        self.state = 4
        for cb in list(self._callbacks):
            cb({"error_code": self.error_code, "warn_code": self.warn_code})

    def _joints(self) -> np.ndarray:
        return self._q.copy()

    def _set_joints(self, q: np.ndarray) -> None:
        """Place the arm at joints ``q`` (radians) and hold it there through physics steps
        (the arm is kinematic: its motors hold the pose against gravity)."""
        import pybullet as p

        for j, v in zip(ARM_JOINTS, q, strict=True):
            self.client.resetJointState(self.body, j, float(v))
        self._q = np.asarray(q, dtype=np.float64).copy()
        if self.driver is None:
            return  # no physics steps: nothing to hold against
        self.client.setJointMotorControlArray(
            self.body, list(ARM_JOINTS), p.POSITION_CONTROL, targetPositions=[float(v) for v in q],
            forces=[HOLD_FORCE_N] * len(ARM_JOINTS),
        )  # fmt: skip

    def flange(self) -> np.ndarray:
        """The true ``T_base_flange`` (4x4, metres)."""
        s = self.client.getLinkState(self.body, FLANGE_LINK, computeForwardKinematics=True)
        T = np.eye(4)
        T[:3, :3] = np.asarray(self.client.getMatrixFromQuaternion(s[5])).reshape(3, 3)
        T[:3, 3] = s[4]
        return T

    def _solve(self, T_base_flange: np.ndarray, quat: list[float] | None = None) -> bool:
        """IK to a flange pose from the current joints; False (joints kept) if unreachable.

        pybullet's damped least squares creeps on long moves: it restarts from its own
        last solution until the pose is within tolerance (measured: 1 restart for a
        control period's step, 5-10 for a jump across the workspace)."""
        q0 = self._joints()
        quat = (
            Rotation.from_matrix(T_base_flange[:3, :3]).as_quat().tolist() if quat is None else quat
        )
        pos = T_base_flange[:3, 3]
        want = T_base_flange[:3, :3]
        for _ in range(IK_RESTARTS):
            q = self.client.calculateInverseKinematics(
                self.body, FLANGE_LINK, pos.tolist(), quat, maxNumIterations=IK_ITERATIONS,
                residualThreshold=IK_RESIDUAL_M,
            )  # fmt: skip
            self._set_joints(np.asarray(q[: len(ARM_JOINTS)]))
            T = self.flange()
            c = (float(np.trace(T[:3, :3].T @ want)) - 1.0) / 2.0
            turn = math.acos(min(1.0, max(-1.0, c)))  # the C library's on every CPU
            if np.linalg.norm(T[:3, 3] - pos) < IK_CLOSE_M and turn < IK_CLOSE_RAD:
                return True
        if np.linalg.norm(T[:3, 3] - pos) < IK_TOL_M and turn < IK_TOL_RAD:
            return True
        self._set_joints(q0)
        return False

    def true_object_points(self) -> np.ndarray:
        """The object's true material points, world frame ``(N, 3)``."""
        from more.sim import bodies as B

        return B.material_points(self.driver.scene, self.driver.body)

    # ------------------------------------------------------------------ misbehaving

    def misbehave(self, **how: Any) -> None:
        """Set fields of :class:`Misbehaviour` (e.g. ``error_after=5``)."""
        for k, v in how.items():
            if not hasattr(self.bad, k):
                raise MoreError(f"twin: no misbehaviour {k!r}")
            setattr(self.bad, k, v)

    def _silent(self) -> bool:
        return self.bad.silent_after is not None and self.servo_count >= self.bad.silent_after

    # ------------------------------------------------------------------ XArmAPI subset

    def disconnect(self) -> None:
        self._record("disconnect", (), {}, 0)
        self.connected = False

    def get_err_warn_code(self, show: bool = False, lang: str = "en") -> tuple[int, list[int]]:
        if (c := self._gate("get_err_warn_code", (), {})) is not None:
            return c, [0, 0]
        self._record("get_err_warn_code", (), {}, 0)
        return 0, [self.error_code, self.warn_code]

    def get_state(self) -> tuple[int, int]:
        if (c := self._gate("get_state", (), {})) is not None:
            return c, 0
        self._record("get_state", (), {}, 0)
        return 0, self.state

    def clean_error(self) -> int:
        if (c := self._gate("clean_error", (), {})) is not None:
            return c
        self.error_code = 0
        return self._record("clean_error", (), {}, 0)

    def clean_warn(self) -> int:
        if (c := self._gate("clean_warn", (), {})) is not None:
            return c
        self.warn_code = 0
        return self._record("clean_warn", (), {}, 0)

    def motion_enable(self, enable: bool = True, servo_id: int | None = None) -> int:
        kw = {"enable": enable, "servo_id": servo_id}
        if (c := self._gate("motion_enable", (), kw)) is not None:
            return c
        return self._record("motion_enable", (), kw, CODE_HAS_ERROR if self.error_code else 0)

    def set_mode(self, mode: int = 0, detection_param: int = 0) -> int:
        if (c := self._gate("set_mode", (mode,), {})) is not None:
            return c
        self.mode = int(mode)
        return self._record("set_mode", (mode,), {}, CODE_HAS_ERROR if self.error_code else 0)

    def set_state(self, state: int = 0) -> int:
        if (c := self._gate("set_state", (state,), {})) is not None:
            return c
        if self.error_code:
            return self._record("set_state", (state,), {}, CODE_HAS_ERROR)
        self.state = int(state)
        return self._record("set_state", (state,), {}, 0)

    def set_reduced_tcp_boundary(self, boundary: list[float]) -> int:
        if (c := self._gate("set_reduced_tcp_boundary", (boundary,), {})) is not None:
            return c
        self._boundary = [int(b) for b in boundary]
        return self._record("set_reduced_tcp_boundary", (list(boundary),), {}, 0)

    def set_reduced_max_tcp_speed(self, speed: float) -> int:
        if (c := self._gate("set_reduced_max_tcp_speed", (speed,), {})) is not None:
            return c
        self._max_speed = float(speed)
        return self._record("set_reduced_max_tcp_speed", (speed,), {}, 0)

    def set_reduced_mode(self, on: bool) -> int:
        if (c := self._gate("set_reduced_mode", (on,), {})) is not None:
            return c
        self.reduced = bool(on)
        return self._record("set_reduced_mode", (on,), {}, 0)

    def set_fence_mode(self, on: bool) -> list[int]:
        # The SDK returns this one's reply as the command's list, [code], not a bare code.
        if (c := self._gate("set_fence_mode", (on,), {})) is not None:
            return [c]
        self.fence = bool(on)
        return [self._record("set_fence_mode", (on,), {}, 0)]

    def register_error_warn_changed_callback(self, callback: Any = None) -> bool:
        self._callbacks.append(callback)
        self._record("register_error_warn_changed_callback", (), {}, 0)
        return True

    def release_error_warn_changed_callback(self, callback: Any = None) -> bool:
        if callback in self._callbacks:
            self._callbacks.remove(callback)
        return True

    def emergency_stop(self) -> None:
        self._record("emergency_stop", (), {}, 0)
        self.state = 4

    def get_servo_angle(
        self, servo_id: int | None = None, is_radian: bool | None = None, is_real: bool = False
    ) -> tuple[int, Any]:
        kw = {"servo_id": servo_id, "is_radian": is_radian}
        if (c := self._gate("get_servo_angle", (), kw)) is not None:
            return c, None
        if self._silent():
            time.sleep(SILENT_REPLY_S)
            return self._record("get_servo_angle", (), kw, CODE_TIMEOUT), None
        q = self._joints() if is_radian else np.degrees(self._joints())
        return self._record("get_servo_angle", (), kw, 0), [*q.tolist(), 0.0]

    def get_position(self, is_radian: bool | None = None) -> tuple[int, Any]:
        kw = {"is_radian": is_radian}
        if (c := self._gate("get_position", (), kw)) is not None:
            return c, None
        if self._silent():
            time.sleep(SILENT_REPLY_S)
            return self._record("get_position", (), kw, CODE_TIMEOUT), None
        s = self.client.getLinkState(self.body, FLANGE_LINK, computeForwardKinematics=True)
        rpy = np.asarray(self.client.getEulerFromQuaternion(s[5]))
        rpy = rpy if is_radian else np.degrees(rpy)
        return self._record("get_position", (), kw, 0), [*(np.asarray(s[4]) * 1e3).tolist(),
                                                         *rpy.tolist()]  # fmt: skip

    def set_servo_cartesian(
        self, mvpose: list[float], speed: float | None = None, mvacc: float | None = None,
        mvtime: float = 0, is_radian: bool | None = None, is_tool_coord: bool = False,
        **kwargs: Any,
    ) -> int:  # fmt: skip
        args = (list(mvpose),)
        kw = {"is_radian": is_radian}
        if (c := self._gate("set_servo_cartesian", args, kw)) is not None:
            return c
        if self._silent():
            time.sleep(SILENT_REPLY_S)
            return self._record("set_servo_cartesian", args, kw, CODE_TIMEOUT)
        if self.error_code:
            return self._record("set_servo_cartesian", args, kw, CODE_HAS_ERROR)
        if self.state != 0 or self.mode != 1:
            return self._record("set_servo_cartesian", args, kw, CODE_NOT_READY)
        self.servo_count += 1
        self.t += self.dt
        v = np.asarray(mvpose, dtype=np.float64)
        # pybullet's Euler angles are the SDK's: fixed axes x, y, z.
        quat = self.client.getQuaternionFromEuler(v[3:6] if is_radian else np.radians(v[3:6]))
        T = np.eye(4)
        T[:3, :3] = np.asarray(self.client.getMatrixFromQuaternion(quat)).reshape(3, 3)
        T[:3, 3] = v[:3] / 1000.0
        code = self._controller_checks(T)
        if (
            not code
            and self.bad.error_after is not None
            and self.servo_count > self.bad.error_after
        ):
            code = self.bad.error_code
        if code:
            self._raise_error(code)
            return self._record("set_servo_cartesian", args, kw, CODE_HAS_ERROR)
        with self._lock:  # the cameras may render from another thread
            if not self._solve(T, list(quat)):
                self._raise_error(ERROR_KINEMATIC)
                return self._record("set_servo_cartesian", args, kw, CODE_HAS_ERROR)
            if self.driver is not None:
                self._drive(float(self._gripper_pulses) * GRIPPER_M_PER_PULSE)
        return self._record("set_servo_cartesian", args, kw, 0)

    def _controller_checks(self, T: np.ndarray) -> int:
        """What the controller refuses: outside the boundary (mm) with fence mode on, over
        the TCP speed (mm/s) in reduced mode."""
        p = T[:3, 3] * 1000.0
        if self.fence and self._boundary is not None:
            xmax, xmin, ymax, ymin, zmax, zmin = self._boundary
            if not (xmin <= p[0] <= xmax and ymin <= p[1] <= ymax and zmin <= p[2] <= zmax):
                return ERROR_BOUNDARY
        if self.reduced and self._max_speed is not None:
            speed = np.linalg.norm(p - self.flange()[:3, 3] * 1000.0) / self.dt
            if speed > self._max_speed:
                return ERROR_SPEED
        return 0

    def _drive(self, width: float) -> None:
        T_tool = self.flange() @ self.T_flange_tool
        self.driver._drive_to(T_tool, width)  # one control period of the world's physics
        self._set_joints(self._q)  # undo any drift of the held joints over the substeps

    def set_gripper_mode(self, mode: int, **kwargs: Any) -> int:
        if (c := self._gate("set_gripper_mode", (mode,), {})) is not None:
            return c
        return self._record("set_gripper_mode", (mode,), {}, 0)

    def set_gripper_enable(self, enable: bool, **kwargs: Any) -> int:
        if (c := self._gate("set_gripper_enable", (enable,), {})) is not None:
            return c
        return self._record("set_gripper_enable", (enable,), {}, 0)

    def set_gripper_position(
        self, pos: float, wait: bool = False, speed: float | None = None,
        auto_enable: bool = False, timeout: float | None = None, **kwargs: Any,
    ) -> int:  # fmt: skip
        kw = {"wait": wait}
        if (c := self._gate("set_gripper_position", (pos,), kw)) is not None:
            return c
        if self.error_code:
            return self._record("set_gripper_position", (pos,), kw, CODE_HAS_ERROR)
        self._gripper_pulses = float(np.clip(pos, 0.0, GRIPPER_MAX_PULSES))
        if self.driver is not None and self.driver.prehensile and wait:
            # A waited close is a grasp: the world's fingers close on the object and
            # hold it (SimDriver's grasp); a waited open lets go.
            if self._gripper_pulses * GRIPPER_M_PER_PULSE < self.driver.width:
                self.driver.grasp()
            else:
                self.driver.release()
            self._gripper_pulses = self.driver.width / GRIPPER_M_PER_PULSE
        return self._record("set_gripper_position", (pos,), kw, 0)

    def get_gripper_position(self, **kwargs: Any) -> tuple[int, Any]:
        if (c := self._gate("get_gripper_position", (), {})) is not None:
            return c, None
        return self._record("get_gripper_position", (), {}, 0), self._gripper_pulses

    # ------------------------------------------------------------------ cameras

    def add_camera(self, serial: str, cam: CameraInfo, T_world_cam: np.ndarray) -> None:
        self.cameras[serial] = (cam, np.asarray(T_world_cam, dtype=np.float64))

    def render(self, index: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Every camera's view now: ``{serial: (colour, depth)}``; dropped ones are absent.

        The physics bodies have no visual shapes, so each call rebuilds a visual copy of
        the world (:func:`more.sim.driver.visual_world`) with the arm at its joints."""
        import pybullet as p

        from more.core.io import quiet_stdout
        from more.sim import bodies as B
        from more.sim import render as R
        from more.sim.driver import visual_world

        if self.board is not None:
            return self._render_board(index)
        if self.driver is None:
            raise MoreError("twin: cameras need a task or a board on the flange to look at")
        with self._lock:
            if self._visual is None:
                import pybullet_utils.bullet_client as bc

                with quiet_stdout():
                    self._visual = bc.BulletClient(connection_mode=p.DIRECT)
            d = self.driver
            verts, faces = B.surface_mesh(d.scene, d.body)
            visual_world(self._visual, verts, faces, d.tool, d.tool.part_poses(d.pose, d.width))
            urdf = Path(__import__("pybullet_data").getDataPath()) / TWIN_URDF
            arm = self._visual.loadURDF(str(urdf), useFixedBase=True)
            for j, q in zip(ARM_JOINTS, self._q, strict=True):
                self._visual.resetJointState(arm, j, float(q))
            opts = R.RenderOptions(supersample=1)
            out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
            for k, (serial, (cam, T)) in enumerate(self.cameras.items()):
                if serial in self.bad.dropped and self.servo_count >= self.bad.drop_after:
                    continue
                rng = np.random.default_rng([index, k])
                colour, depth, _ = R.render_pybullet_view(self._visual, cam, T, {}, opts, rng)
                out[serial] = (colour, depth)
        return out

    def add_board(self, spec: Any, T_flange_board: np.ndarray) -> None:
        """Mount a ChArUco board (calib.board.BoardSpec) on the flange, for a hand-eye
        session: the cameras then see the table, the board and the arm."""
        from more.calib.board import board_image
        from more.sim import render as R

        if self.driver is not None:
            raise MoreError("twin: a board on the flange replaces the task's world")
        self.board = (
            spec,
            np.asarray(T_flange_board, float),
            board_image(spec, R.TEXTURE_PX_PER_M),
        )

    def _render_board(self, index: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        from more.sim import render as R
        from more.sim.render_rig import board_on_arm_view

        assert self.board is not None
        spec, T_fb, tex = self.board
        opts = R.RenderOptions(supersample=1)
        out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        with self._lock:
            T_board = self.flange() @ T_fb
            for k, (serial, (cam, T)) in enumerate(self.cameras.items()):
                if serial in self.bad.dropped and self.servo_count >= self.bad.drop_after:
                    continue
                rng = np.random.default_rng([index, k])
                rgb, depth, _ = board_on_arm_view(self.client, cam, T, spec, T_board, 1, tex,
                                                  R.camera_rays(cam, 1), opts, rng)  # fmt: skip
                out[serial] = (rgb, depth)
        return out

    def close(self) -> None:
        if self._visual is not None:
            self._visual.disconnect()
            self._visual = None
        if self.driver is not None:
            self.driver.close()
            self.driver = None
        elif self.client is not None:
            self.client.disconnect()
        self.client = None

    def __enter__(self) -> TwinArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""``RealDriver``: the :class:`~more.plan.driver.Driver` protocol on a real arm and cameras.

Data flow of one control period::

    FrameSource (RealSense rig) -> perceive(frameset) (real.perception: masks, fusion,
    tracking) -> object points;  arm.read() (joints -> FK) -> T_base_tool -> tool points
    -> Observation  ...  plan -> clip_waypoints (the planner's limits) -> arm.stream
    (the safety layer, then the SDK), the cameras checked after every command

The world frame is the robot's base frame (a rig calibrated with ``--world robot``).
The tool's surface comes from a ``tool_points(T_base_tool, width) -> (M, 3)``
callable that the caller builds from the task's tool (the CLI takes it from the
asset library): ``real/`` imports nothing of ``sim/``, and a tool's geometry is a
property of the task, which the CLI resolves anyway.

Perception loss stops the arm first and then raises
:class:`~more.plan.driver.PerceptionLost`: a camera missing from a frame set, no
frame set for one control period after the next one was due (the camera watchdog,
:func:`camera_timeout`; ``lockstep`` sources are read once per period instead, in
the twin's own time), or no object.

``dry_run`` plans and logs every step and never commands motion: the arm is only
read, the safety layer still filters every plan (and its clips are logged), and the
tool's pose in the observations follows the filtered plan.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from more.core.errors import MoreError
from more.core.io import move_aside
from more.plan.driver import (
    DriverFault,
    Executed,
    Limits,
    Observation,
    PerceptionLost,
    Trajectory,
    clip_waypoints,
)
from more.real.arm import XArm
from more.real.safety import Watchdog

CAMERA_POLLS = 20
"""The camera watchdog looks this many times per control period."""

ToolPoints = Callable[[np.ndarray, float], np.ndarray]


def camera_timeout(control_dt: float, fps: float | None) -> float:
    """How long the cameras may go without a complete frame set before the arm stops:
    one control period after the next set was due, ``control_dt + 1 / fps`` (83 ms at
    20 Hz and 30 fps). One control period alone left a 30 fps rig 17 ms of margin
    for delivery and matching, so a live run could stop on a late, not a lost, set."""
    return control_dt + (1.0 / fps if fps else 0.0)


Perceive = Callable[[Any], np.ndarray]


@dataclass(frozen=True)
class RealDriverConfig:
    object_points: int = 512
    """Points per object cloud (the model's N)."""
    tool_points: int = 100
    """Points on the tool's surface (the model's M)."""
    prehensile: bool = False
    """The task's tool grasps."""
    dry_run: bool = False
    """Plan and log every step; never command motion."""
    lockstep: bool = False
    """Read one frame set per control period, in the caller's thread (a twin's cameras,
    rendered in its own time); otherwise a reader thread keeps the latest frame set
    and a camera watchdog stops the arm when none arrives for :func:`camera_timeout`."""
    grasp_width: float = 0.0
    """The gripper's target when grasping, metres (the gripper stops on the object)."""
    frames_out: Path | None = None
    """Keep every observed frame set here as a capture folder (core/capture.py): frame i
    is observation i of the episode's log, with the measured ``T_base_flange``."""


class RealDriver:
    """See the module docstring. ``arm`` must be entered (connected) already."""

    def __init__(
        self, arm: XArm, frames: Any, perceive: Perceive, tool_points: ToolPoints,
        cfg: RealDriverConfig, resources: contextlib.ExitStack | None = None,
    ) -> None:  # fmt: skip
        """``resources`` (the arm's context, the cameras, a twin) close with the driver."""
        self.resources = resources
        self.arm = arm
        self.frames = frames
        self.perceive = perceive
        self._tool_points = tool_points
        self.cfg = cfg
        self.control_dt = arm.dt
        self.object_points = cfg.object_points
        self.tool_points = cfg.tool_points
        self.prehensile = cfg.prehensile
        s = arm.safety
        # The planner plans inside the safety layer's limits, so that plans arrive
        # unclipped at the layer unless something went wrong.
        self.limits = Limits(s.workspace_min, s.workspace_max, s.max_speed, s.max_width)
        self.t0 = time.monotonic()
        self.log: list[str] = []
        state = arm.read()
        self.pose = state.T_base_flange @ arm.T_flange_tool
        self.width = state.width
        self._latest: Any = None
        self._latest_at = 0.0
        self._since = 0.0
        """When the last command went out: an observation needs a frame set after it."""
        self._reader: threading.Thread | None = None
        self._reader_error: BaseException | None = None
        self._closing = threading.Event()
        self._writer: Any = None
        self.camera_dog: Watchdog | None = None
        self.camera_timeout = camera_timeout(self.control_dt, getattr(frames, "fps", None))
        if not cfg.lockstep:
            # Trips at most camera_timeout after the last complete frame set.
            poll = self.control_dt / CAMERA_POLLS
            self.camera_dog = Watchdog(self.camera_timeout - poll, self._cameras_silent, poll)
            self._reader = threading.Thread(target=self._read_frames, name="cameras", daemon=True)
            self._reader.start()

    # ------------------------------------------------------------------ cameras

    def _read_frames(self) -> None:
        try:
            while not self._closing.is_set():
                fs = self.frames.next()
                self._latest, self._latest_at = fs, time.monotonic()
                if not getattr(fs, "missing", ()) and self.camera_dog is not None:
                    self.camera_dog.feed()
        except BaseException as exc:  # the source ended or a camera was lost
            self._reader_error = exc

    def _cameras_silent(self, reason: str) -> None:
        self.arm.stop(f"cameras silent ({reason})")

    def _lost(self, why: str) -> PerceptionLost:
        self.arm.stop(f"perception lost: {why}")
        self.log.append(f"perception lost: {why}")
        return PerceptionLost(f"perception lost: {why}; the arm was stopped")

    def _frameset(self) -> Any:
        """A fresh frame set (every camera present), or stop the arm and raise."""
        if self.cfg.lockstep:
            try:
                fs = self.frames.next()
            except (StopIteration, MoreError) as exc:
                raise self._lost(f"no frame set ({exc or 'the source ended'})") from None
        else:
            if self._reader_error is not None:
                raise self._lost(f"the cameras stopped ({self._reader_error})")
            # Wait (the camera timeout at most) for a frame set taken after the last command.
            deadline = time.monotonic() + self.camera_timeout
            while self._latest_at <= self._since and time.monotonic() < deadline:
                time.sleep(self.control_dt / CAMERA_POLLS)
            fs, at = self._latest, self._latest_at
            if fs is None or time.monotonic() - at > self.camera_timeout:
                raise self._lost(f"no frame set within {self.camera_timeout * 1e3:.0f} ms")
        missing = tuple(getattr(fs, "missing", ()))
        if missing:
            raise self._lost(f"camera {', '.join(missing)} delivered no frame")
        return fs

    def _check_period(self) -> None:
        """After each command: the cameras still deliver (raises after stopping)."""
        if self.arm.stopped is not None:
            raise DriverFault(f"the arm is stopped: {self.arm.stopped}")
        if self.cfg.lockstep:
            # A twin's world stands still while its cameras render (0.1 s a view).
            with self.arm.watchdog.paused():
                self._frameset()
        else:
            self._frameset()

    # ------------------------------------------------------------------ protocol

    def observe(self) -> Observation:
        fs = self._frameset()
        try:
            pts = np.asarray(self.perceive(fs), dtype=np.float32)
        except MoreError as exc:  # lost, no object, several objects: stop first, whatever it is
            raise self._lost(str(exc).removeprefix("perception lost: ")) from None
        if pts.shape != (self.object_points, 3):
            raise self._lost(f"perception gave {pts.shape} points, need ({self.object_points}, 3)")
        if not self.cfg.dry_run:
            state = self.arm.read()
            self.pose = state.T_base_flange @ self.arm.T_flange_tool
            self.width = state.width
        if self.cfg.frames_out is not None:
            self._keep(fs)
        if self.camera_dog is not None:
            self.camera_dog.feed()
        self.arm.watchdog.feed()
        tool = self.tool_points_at(self.pose, self.width).astype(np.float32)
        return Observation(pts, tool, self.pose.copy(), float(self.width),
                           time.monotonic() - self.t0)  # fmt: skip

    def _keep(self, fs: Any) -> None:
        from more.core.capture import CaptureWriter

        if self._writer is None:
            out = self.cfg.frames_out
            assert out is not None
            move_aside(out)  # a rerun of this trial: its frames start again, the old kept
            self._writer = CaptureWriter(out, self.frames.cameras)
        frames = fs.frames
        self._writer.write_frame(
            self._writer.next_index,
            {s: f.colour for s, f in frames.items()},
            {s: f.depth for s, f in frames.items()},
            stamps={s: (f.device_ts, f.host_ts) for s, f in frames.items()},
            T_base_flange=self.arm.read().T_base_flange,  # measured, also in a dry run
        )

    def tool_points_at(self, pose: np.ndarray, width: float | None = None) -> np.ndarray:
        w = self.width if width is None else width
        pts = np.asarray(self._tool_points(np.asarray(pose, np.float64), float(w)))
        if pts.shape != (self.tool_points, 3):
            raise MoreError(f"the tool model gave {pts.shape} points, need ({self.tool_points}, 3)")
        return pts

    def execute(self, trajectory: Trajectory) -> Executed:
        ex = clip_waypoints(self.pose, trajectory, self.limits, self.control_dt, self.width)
        if self.cfg.dry_run:
            f = self.arm.layer.filter(self.pose, ex.poses, ex.widths, self.width)
            for line in f.clipped:
                self.log.append(f"dry run: {line}")
            self.log.append(f"dry run: {len(f.poses)} waypoints planned, none sent")
            self.pose, self.width = f.poses[-1].copy(), float(f.widths[-1])
            return Executed(f.poses, f.widths, ex.clipped + f.clipped)
        if self.camera_dog is not None:
            self.camera_dog.arm()
        try:
            sent = self.arm.stream(ex.poses, ex.widths, on_period=self._check_period)
        finally:
            if self.camera_dog is not None:
                self.camera_dog.disarm()
        self.pose, self.width = sent.poses[-1].copy(), float(sent.widths[-1])
        self._since = time.monotonic()
        return Executed(sent.poses, sent.widths, ex.clipped + sent.clipped)

    def grasp(self) -> None:
        if not self.prehensile:
            raise MoreError("this task's tool does not grasp")
        self._gripper(self.cfg.grasp_width, "grasp")

    def release(self) -> None:
        self._gripper(self.limits.max_width, "release")

    def _gripper(self, width: float, what: str) -> None:
        if self.cfg.dry_run:
            self.log.append(f"dry run: {what} planned, not sent")
            return
        self.arm.gripper(width)
        self._since = time.monotonic()  # the next observation sees the fingers where they went
        self.width = self.arm.read().width

    def close(self) -> None:
        self._closing.set()
        self.arm.hold()  # the arm first, whatever the cameras do below
        try:
            if self.camera_dog is not None:
                self.camera_dog.close()
            with_frames = getattr(self.frames, "close", None)
            if with_frames is not None:
                with_frames()
            if self._reader is not None:
                self._reader.join(timeout=2.0)
        finally:
            if self.resources is not None:
                self.resources.close()  # the arm's exit, then the cameras, the twin
                self.resources = None

    def __enter__(self) -> RealDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""The ``Driver`` protocol: what the executor needs from a robot, simulated or real.

Units and frames: metres, seconds; every point and pose is in the world frame,
which is the robot's base frame (docs/conventions.md). A tool pose is ``T_world_tool``
(4x4): the tool frame of :mod:`more.sim.assets` on the simulated robot, the
tool-centre point on the real one. ``width`` is the gripper opening in metres
(0 for tools without fingers).

The executor (:mod:`more.plan.episode`) only ever talks to this protocol:
``SimDriver`` (:mod:`more.sim.driver`) and the real driver implement it, and
neither is imported by :mod:`more.plan`. Commands beyond the driver's
:class:`Limits` are clipped by :func:`clip_waypoints`, which both drivers call,
and every clip is reported back in :class:`Executed` so that the log keeps it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

from more.core.errors import MoreError


class DriverFault(MoreError):
    """The driver cannot go on (lost perception, a robot error, a blown-up simulation).

    The executor stops the robot, keeps the episode log, and exits non-zero.
    """


class SceneFault(DriverFault):
    """A simulated scene blew up (an object fell through the table, a FEM body folded).

    It ends that trial as a fault, as any driver fault does, but ``more run`` goes on
    with the next trial: the next scene is a new one. A real robot's faults stop the run.
    """


class PerceptionLost(DriverFault):
    """``observe()`` could not produce an object cloud (occluded, out of view, no mask)."""


class Observation(NamedTuple):
    object_points: np.ndarray
    """``(N, 3)`` float32, world frame, metres. Point i follows one material point over
    an episode (tracked: exact in sim ground truth, registered frame to frame otherwise)."""
    tool_points: np.ndarray
    """``(M, 3)`` float32, world frame: the tool's surface at ``tool_pose``."""
    tool_pose: np.ndarray
    """``(4, 4)`` float64 ``T_world_tool`` (by forward kinematics on a real arm)."""
    width: float
    """Gripper opening, metres."""
    stamp: float
    """Seconds since the driver started (simulated time in sim)."""


class Trajectory(NamedTuple):
    """Dense tool waypoints, one per control period (``Driver.control_dt``)."""

    poses: np.ndarray  # (T, 4, 4) T_world_tool
    widths: np.ndarray | None = None  # (T,) gripper openings; None keeps the current one


class Executed(NamedTuple):
    poses: np.ndarray
    """``(T, 4, 4)`` the poses actually commanded after clipping."""
    widths: np.ndarray
    clipped: list[str]
    """One line per clipped waypoint (empty when nothing was clipped)."""


@dataclass(frozen=True)
class Limits:
    """Where and how fast the tool may move (world frame)."""

    workspace_min: tuple[float, float, float] = (0.25, -0.35, 0.0)
    workspace_max: tuple[float, float, float] = (0.75, 0.35, 0.45)
    max_speed: float = 0.25
    """Tool speed limit, m/s (per control period: max_speed * control_dt)."""
    max_width: float = 0.2

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_min), np.asarray(self.workspace_max)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise MoreError(f"workspace: min {lo} must be below max {hi} on every axis")
        if self.max_speed <= 0:
            raise MoreError("max_speed must be positive")

    def inside(self, p: np.ndarray) -> np.ndarray:
        lo, hi = np.asarray(self.workspace_min), np.asarray(self.workspace_max)
        return np.all((p >= lo - 1e-9) & (p <= hi + 1e-9), axis=-1)

    def clamp(self, p: np.ndarray) -> np.ndarray:
        return np.clip(p, self.workspace_min, self.workspace_max)


def clip_waypoints(
    start: np.ndarray, traj: Trajectory, limits: Limits, dt: float, current_width: float
) -> Executed:
    """Clip a trajectory to the workspace box and to the speed limit, waypoint by waypoint.

    ``start`` is the tool pose before the first waypoint. A waypoint outside the box
    is moved onto it; a step longer than ``max_speed * dt`` is shortened along its
    direction (so the tool lags the command instead of jumping). Orientation is kept.
    """
    poses = np.array(traj.poses, dtype=np.float64, copy=True)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not np.isfinite(poses).all():
        raise MoreError(f"a trajectory is (T, 4, 4) finite poses, got {poses.shape}")
    widths = (
        np.full(len(poses), current_width)
        if traj.widths is None
        else np.array(traj.widths, dtype=np.float64, copy=True)
    )
    if widths.shape != (len(poses),):
        raise MoreError(f"trajectory widths have shape {widths.shape}, need ({len(poses)},)")
    notes: list[str] = []
    step_max = limits.max_speed * dt
    prev = np.asarray(start, dtype=np.float64)[:3, 3]
    for k in range(len(poses)):
        p = poses[k, :3, 3]
        if not limits.inside(p):
            q = limits.clamp(p)
            notes.append(f"waypoint {k}: {np.round(p, 4).tolist()} outside the workspace, clipped")
            p = q
        d = p - prev
        n = float(np.linalg.norm(d))
        if n > step_max + 1e-12:
            p = prev + d * (step_max / n)
            notes.append(f"waypoint {k}: step {n * 1e3:.1f} mm over {step_max * 1e3:.1f} mm")
        w = float(np.clip(widths[k], 0.0, limits.max_width))
        if w != widths[k]:
            notes.append(f"waypoint {k}: width {widths[k]:.3f} m clipped")
        poses[k, :3, 3] = p
        widths[k] = w
        prev = p
    return Executed(poses, widths, notes)


@runtime_checkable
class Driver(Protocol):
    """A robot with a tool and a perception pipeline that gives tracked object points."""

    limits: Limits
    control_dt: float
    """Seconds per waypoint; the world model's frame period."""
    object_points: int
    tool_points: int
    prehensile: bool
    """True when the task's tool grasps (``grasp``/``release`` do something)."""

    def observe(self) -> Observation:
        """The current object and tool clouds. Raises :class:`PerceptionLost`."""
        ...

    def tool_points_at(self, pose: np.ndarray, width: float | None = None) -> np.ndarray:
        """``(M, 3)`` tool surface at ``pose`` (forward kinematics), without moving."""
        ...

    def grasp(self) -> None:
        """Close the gripper on the object (prehensile tasks)."""
        ...

    def release(self) -> None: ...

    def execute(self, trajectory: Trajectory) -> Executed:
        """Move through the waypoints at ``control_dt`` each, clipped to the limits."""
        ...

    def close(self) -> None:
        """Stop the robot and free the hardware or simulator."""
        ...

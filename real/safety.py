"""The safety layer between every plan and the arm's SDK, and the watchdog.

Every Cartesian command the real driver sends passes :meth:`SafetyLayer.filter`
first, whatever the planner's own :func:`more.plan.driver.clip_waypoints` did
(that one keeps plans sensible; this one keeps the robot safe, and trusts
nothing it is given). A trajectory is:

- **refused** whole, before anything reaches the SDK, when it has the wrong shape,
  a non-finite number, or a rotation that is not one;
- **clipped**, waypoint by waypoint, to the workspace box (its floor raised, when the
  layer knows the tool's shape, so that no point of the tool comes within
  ``TABLE_CLEARANCE_M`` of the table top at any rotation the stream takes: one floor
  for the whole stream), the largest single step,
  the tool speed, the tool acceleration, the rotation speed, the rotation's
  acceleration and the gripper range.
  The commanded position follows the requested one like a rate-limited servo:
  its velocity changes by at most ``max_acc * dt`` per period and it brakes in
  time (discretely: :func:`_braking_speed`) to stop on a waypoint, so the stream ends at
  rest and the next one can start from rest. The rotation follows its waypoints the same
  way: its angular velocity changes by at most the angular acceleration limit times
  ``dt`` per period, and it brakes to stop on the rotation asked for. Settling periods
  are appended after the last waypoint until the tool is there (at most
  ``SafetyLayer.settle_max``), then braking periods bring whatever speed is left to rest.

Every clip is summarised in one line per reason, which the episode log keeps.
Units: metres, seconds, radians; poses are ``T_base_tool`` (4x4).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from itertools import pairwise
from typing import NamedTuple

import numpy as np

from more.core.errors import MoreError
from more.plan.driver import DriverFault

MAX_TOOL_SPEED_MPS = 0.25
"""ISO 10218-1's reduced speed for work near people (250 mm/s)."""
MAX_TOOL_ACC_MPS2 = 2.0
MAX_STEP_M = 0.02
"""Largest single position step, whatever the control rate."""
MAX_ROT_SPEED_RADPS = 1.0
MAX_ROT_ACC_RADPS2 = 4.0
"""The turn rate's largest change, per second (1 rad/s reached in a quarter second)."""
MAX_GRIPPER_WIDTH_M = 0.085
"""The xArm Gripper's full opening."""
WORKSPACE_MIN_M = (0.25, -0.30, 0.0)
WORKSPACE_MAX_M = (0.60, 0.30, 0.35)
"""The tool-centre box: where an xArm6 reaches with the tool upright or tilted a little
(the planner's default box reaches 0.75 m, beyond the arm at its corners)."""
TABLE_Z_M = 0.0
"""The table top's height in the base frame (the arm stands on the table)."""
TABLE_CLEARANCE_M = 0.002
"""No point of the tool is commanded closer to the table top than this (the planner keeps
4 mm, so its plans arrive unclipped)."""
WATCHDOG_PERIODS = 3
"""The watchdog stops the arm after this many control periods without news."""
SETTLE_PERIODS_MAX = 80
"""At least this many periods (4 s at 20 Hz) may be appended for the tool to reach the
last waypoint; more where the layer's caps need them (``SafetyLayer.settle_max``: half a
turn at its turn rate plus the time to reach and leave that rate, or the box's diagonal at
its slowest centre speed, and a few periods more)."""
SETTLE_TOL_M = 1e-4
SETTLE_TOL_RAD = 1e-4
ROTATION_TOL = 1e-5
"""How far ``R^T R`` may stray from the identity before a 'rotation' is refused."""
GOAL_REACH_M = 0.05
"""How far beyond the box's sides a goal point may lie: the tool pushes from beside it."""
START_TOL_M = 0.002
"""A measured start pose this close outside the box (tracking error) counts as inside."""
CLIP_REPORT_M = 1e-4
"""Clips smaller than this (rounding) are not reported."""
ROTATION_SPEED_SHARE = 0.5
"""The share of the speed limit that turning may give the farthest limited point (see
:class:`SafetyLayer`): a tool centre always keeps at least the rest for moving. The
turn's acceleration gives that point at most the same share of the acceleration limit."""


@dataclass(frozen=True)
class SafetyLimits:
    """What the tool may do, base frame. Defaults are the module's named constants."""

    workspace_min: tuple[float, float, float] = WORKSPACE_MIN_M
    """Workspace box, lower corner of the tool-centre point, metres."""
    workspace_max: tuple[float, float, float] = WORKSPACE_MAX_M
    """Workspace box, upper corner, metres."""
    max_speed: float = MAX_TOOL_SPEED_MPS
    """Tool speed limit, m/s."""
    max_acc: float = MAX_TOOL_ACC_MPS2
    """Tool acceleration limit, m/s^2."""
    max_step: float = MAX_STEP_M
    """Largest single step between two commands, metres."""
    max_rot_speed: float = MAX_ROT_SPEED_RADPS
    """Tool rotation speed limit, rad/s."""
    max_rot_acc: float = MAX_ROT_ACC_RADPS2
    """Tool rotation acceleration limit, rad/s^2."""
    max_width: float = MAX_GRIPPER_WIDTH_M
    """Widest gripper opening, metres."""
    table_z: float = TABLE_Z_M
    """The table top's height, base frame, metres (see :class:`SafetyLayer`'s tool)."""

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_min, float), np.asarray(self.workspace_max, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise MoreError(f"safety: workspace min {lo} must be below max {hi} on every axis")
        for name in ("max_speed", "max_acc", "max_step", "max_rot_speed", "max_rot_acc",
                     "max_width"):  # fmt: skip
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise MoreError(f"safety: {name} must be a positive number, got {v}")
        if self.max_speed > MAX_TOOL_SPEED_MPS or self.max_acc > MAX_TOOL_ACC_MPS2:
            raise MoreError(
                f"safety: limits above {MAX_TOOL_SPEED_MPS} m/s and {MAX_TOOL_ACC_MPS2} m/s^2 "
                "are not allowed near people"
            )

    def inside(self, p: np.ndarray) -> bool:
        lo, hi = np.asarray(self.workspace_min), np.asarray(self.workspace_max)
        return bool(np.all(p >= lo - 1e-9) and np.all(p <= hi + 1e-9))

    def check_goal(self, goal: np.ndarray, where: str) -> None:
        """Refuse a goal cloud ``(N, 3)`` (world frame, metres) that the tool cannot reach.

        The object rests on the table, so only the horizontal extent counts: every goal
        point must lie within the box's x and y range, widened by ``GOAL_REACH_M`` (the
        tool pushes from the object's side), and below its top.
        """
        lo = np.asarray(self.workspace_min, float)[:2] - GOAL_REACH_M
        hi = np.asarray(self.workspace_max, float)[:2] + GOAL_REACH_M
        pts = np.asarray(goal, dtype=np.float64).reshape(-1, 3)
        out = np.any((pts[:, :2] < lo) | (pts[:, :2] > hi), axis=1)
        out |= pts[:, 2] > self.workspace_max[2]
        if out.any():
            c = pts.mean(axis=0)
            raise MoreError(
                f"{where}: {int(out.sum())} of {len(pts)} goal points lie outside the arm's "
                f"workspace box x {lo[0]:.2f}..{hi[0]:.2f}, y {lo[1]:.2f}..{hi[1]:.2f} m "
                f"(z up to {self.workspace_max[2]:.2f}; goal centroid at "
                f"{c[0]:.3f}, {c[1]:.3f}, {c[2]:.3f} m, world frame)"
            )


class Filtered(NamedTuple):
    poses: np.ndarray
    """``(T', 4, 4)`` the poses to command (``T' >= T``: settling periods appended)."""
    widths: np.ndarray
    """``(T',)`` gripper openings, metres."""
    clipped: list[str]


def rotation_angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """The angle (radians) of the rotation from ``Ra`` to ``Rb`` (numpy: scipy's
    Rotation costs 0.1 ms a call, which the control loop cannot spend per waypoint)."""
    c = (float(np.trace(Ra.T @ Rb)) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def _hat(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def rotation_exp(v: np.ndarray) -> np.ndarray:
    """The rotation of rotation vector ``v`` (Rodrigues; numpy, as :func:`rotation_angle`)."""
    th = float(np.linalg.norm(v))
    if th < 1e-12:
        return np.eye(3) + _hat(v)
    K = _hat(np.asarray(v) / th)
    out: np.ndarray = np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)
    return out


def rotation_log(R: np.ndarray) -> np.ndarray:
    """The rotation vector of ``R``, the inverse of :func:`rotation_exp`."""
    th = rotation_angle(np.eye(3), R)
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    if th < 1e-7:
        return vee
    if th > np.pi - 1e-4:  # sin(th) vanishes: scipy's form holds there
        from scipy.spatial.transform import Rotation

        out: np.ndarray = Rotation.from_matrix(R).as_rotvec()
        return out
    return vee * (th / np.sin(th))


def check_trajectory(poses: object, widths: object) -> tuple[np.ndarray, np.ndarray | None]:
    """Refuse what is not a trajectory: ``DriverFault`` naming the first fault."""
    try:
        P = np.asarray(poses, dtype=np.float64)
        W = None if widths is None else np.asarray(widths, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DriverFault(f"safety: refused a trajectory that is not numbers ({exc})") from None
    if P.ndim != 3 or P.shape[1:] != (4, 4) or len(P) == 0:
        raise DriverFault(f"safety: refused a trajectory of shape {P.shape}, need (T, 4, 4)")
    if W is not None and W.shape != (len(P),):
        raise DriverFault(f"safety: refused widths of shape {W.shape}, need ({len(P)},)")
    if not np.isfinite(P).all() or (W is not None and not np.isfinite(W).all()):
        raise DriverFault("safety: refused a trajectory with non-finite numbers")
    if np.abs(P[:, 3] - [0.0, 0.0, 0.0, 1.0]).max() > ROTATION_TOL:
        raise DriverFault("safety: refused poses whose last row is not [0, 0, 0, 1]")
    R = P[:, :3, :3]
    gram = np.einsum("tji,tjk->tik", R, R)
    if np.abs(gram - np.eye(3)).max() > ROTATION_TOL or np.any(np.linalg.det(R) <= 0):
        raise DriverFault("safety: refused poses whose rotation is not a rotation")
    return P, W


def _braking_speed(d: np.ndarray | float, a: float, dt: float) -> np.ndarray:
    """The fastest speed from which steps that shrink by ``a dt`` each period stop
    within ``d`` (this period's step included): ``v = n a dt`` with
    ``a dt^2 n (n + 1) / 2 <= d``."""
    ad = a * dt
    return np.asarray(ad * (np.sqrt(0.25 + 2.0 * np.asarray(d) / (ad * dt)) - 0.5))


class SafetyLayer:
    """See the module docstring. ``dt`` is the control period, seconds.

    ``tool_points (M, 3)``: the tool's surface points in its own frame (every finger
    opening the arm may use); with them the box's floor follows the tool's lowest point.
    Without them the box bounds the tool-centre point alone, and a tool that reaches
    below its centre can touch the table.

    ``flange (3,)``: the flange's origin in the tool frame. The speed limit holds for it
    and for every tool point as well as for the tool centre: a point ``r`` from the
    centre moves at most ``|v| + w r`` when the centre moves at ``v`` and the tool turns
    at ``w``. So the turn rate is capped at ``ROTATION_SPEED_SHARE * max_speed / r``
    (``r`` the farthest of those points), and a stream that turns at ``w`` at its
    fastest moves its centre at most ``max_speed - w r``, one cap for the whole stream
    (a cap that changed from one period to the next could ask for more than the
    acceleration limit).
    """

    def __init__(
        self,
        limits: SafetyLimits,
        dt: float,
        tool_points: np.ndarray | None = None,
        flange: np.ndarray | None = None,
    ) -> None:
        if not dt > 0:
            raise MoreError(f"safety: the control period must be positive, got {dt}")
        if tool_points is not None:
            tool_points = np.asarray(tool_points, dtype=np.float64).reshape(-1, 3)
            if not len(tool_points) or not np.isfinite(tool_points).all():
                raise MoreError("safety: the tool's points must be finite, and at least one")
        arm = np.zeros((0, 3)) if flange is None else np.asarray(flange, float).reshape(-1, 3)
        if not np.isfinite(arm).all():
            raise MoreError("safety: the flange's offset must be finite")
        self.tool_points = tool_points
        self.limits = limits
        self.dt = dt
        self.step_max = min(limits.max_speed * dt, limits.max_step)
        self.dv_max = limits.max_acc * dt
        limited = arm if tool_points is None else np.concatenate([arm, tool_points])
        self.reach = float(np.linalg.norm(limited, axis=1).max()) if len(limited) else 0.0
        """The farthest point from the tool centre whose speed is limited, metres."""
        rot_speed, rot_acc = limits.max_rot_speed, limits.max_rot_acc
        if self.reach > 0:
            rot_speed = min(rot_speed, ROTATION_SPEED_SHARE * limits.max_speed / self.reach)
            rot_acc = min(rot_acc, ROTATION_SPEED_SHARE * limits.max_acc / self.reach)
        self.rot_speed, self.rot_acc = rot_speed, rot_acc
        """The turn rate's cap (rad/s) and its acceleration's (rad/s^2) for this tool."""
        self.a_wall = limits.max_acc / (2.0 * np.sqrt(3.0))
        diagonal = float(np.linalg.norm(np.subtract(limits.workspace_max, limits.workspace_min)))
        slowest = limits.max_speed - rot_speed * self.reach  # the centre, turning at the cap
        need = max(np.pi / rot_speed + 2.0 * rot_speed / rot_acc, diagonal / slowest) / dt
        self.settle_max = max(SETTLE_PERIODS_MAX, int(np.ceil(need)) + 5)
        """Periods that may be appended for the tool to reach a stream's last waypoint."""

    def floor(self, R: np.ndarray) -> float:
        """The lowest tool-centre height allowed with the tool at rotation ``R``: the box's
        floor, raised so that every point of the tool stays ``TABLE_CLEARANCE_M`` above
        the table top."""
        floor = float(self.limits.workspace_min[2])
        if self.tool_points is None:
            return floor
        below = -float((self.tool_points @ np.asarray(R)[2]).min())  # under the centre
        return max(floor, self.limits.table_z + TABLE_CLEARANCE_M + below)

    def _turn(
        self, rot: np.ndarray, w: np.ndarray, want: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """One period's rotation from ``rot``, turning at ``w`` (rad/s, base frame), towards
        ``want``, and the new turn rate: a rate-limited servo like the centre's velocity
        (its change at most ``rot_acc * dt`` a period, braking in time to stop on
        ``want``, at most ``rot_speed``). Within ``SETTLE_TOL_RAD`` of ``want``, turning
        less than that a period, it is ``want`` exactly, at rest."""
        rel = rotation_log(want @ rot.T)
        turn = float(np.linalg.norm(rel))
        if turn < SETTLE_TOL_RAD and float(np.linalg.norm(w)) * self.dt < SETTLE_TOL_RAD:
            return want.copy(), np.zeros(3)
        brake = float(_braking_speed(turn, self.rot_acc, self.dt))
        goal = rel * (min(self.rot_speed, brake, turn / self.dt) / turn) if turn > 0 else rel
        dw = goal - w  # |w| and |goal| are within rot_speed, and so is every step between
        n, most = float(np.linalg.norm(dw)), self.rot_acc * self.dt
        w = w + (dw * (most / n) if n > most else dw)
        return rotation_exp(w * self.dt) @ rot, w

    def _brake_turn(self, rot: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One period of braking the turn rate ``w`` at the acceleration limit."""
        n = float(np.linalg.norm(w))
        w = w * (max(0.0, n - self.rot_acc * self.dt) / n) if n > 0 else w
        return rotation_exp(w * self.dt) @ rot, w

    def _box(self, *rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The box for the tool-centre point, its floor the highest at ``rotations``."""
        lo = np.asarray(self.limits.workspace_min, dtype=np.float64).copy()
        lo[2] = max(self.floor(R) for R in rotations)
        return lo, np.asarray(self.limits.workspace_max, dtype=np.float64)

    def _velocity(
        self,
        prev: np.ndarray,
        vel: np.ndarray,
        target: np.ndarray,
        lo: np.ndarray,
        step_max: float,
    ) -> np.ndarray:
        """The next commanded velocity (m/s) from ``prev`` moving at ``vel`` towards
        ``target`` (inside the box, whose lower corner for this stream is ``lo``), its
        step at most ``step_max`` (this stream's).

        Half the acceleration budget tracks the target (braking in time to stop on
        it); the other half keeps every axis able to stop before its wall: each
        component stays under the discrete braking speed for its distance to the wall,
        at ``a_w = max_acc / (2 sqrt 3)``. By induction a component never needs more
        than ``a_w dt`` of braking in one period, so the whole change stays within
        ``max_acc dt`` and the box is never left.
        """
        a = 0.5 * self.limits.max_acc
        d = target - prev
        dist = float(np.linalg.norm(d))
        speed = min(step_max / self.dt, _braking_speed(dist, a, self.dt), dist / self.dt)
        want = d / dist * speed if dist > 0 else np.zeros(3)
        dv = want - vel
        n = float(np.linalg.norm(dv))
        if n > 0.5 * self.dv_max:
            dv *= 0.5 * self.dv_max / n
        v = vel + dv
        s = float(np.linalg.norm(v)) * self.dt
        if s > step_max:
            v *= step_max / s
        hi = np.asarray(self.limits.workspace_max)
        wall = np.where(v > 0, hi - prev, prev - lo).clip(0.0, None)
        cap = _braking_speed(wall, self.a_wall, self.dt)
        return np.sign(v) * np.minimum(np.abs(v), cap)

    def _rotations(self, rot: np.ndarray, P: np.ndarray) -> list[np.ndarray]:
        """The rotation of every period the stream may take (rate-limited towards each
        waypoint's, then settling on the last one's, then braking whatever turn rate is
        left): they do not depend on positions, and :meth:`filter` takes the same ones."""
        out: list[np.ndarray] = []
        w = np.zeros(3)
        for k in range(len(P) + self.settle_max):
            want = P[min(k, len(P) - 1), :3, :3]
            if k >= len(P) and not w.any() and rotation_angle(rot, want) < SETTLE_TOL_RAD:
                break
            rot, w = self._turn(rot, w, want)
            out.append(rot)
        while w.any():
            rot, w = self._brake_turn(rot, w)
            out.append(rot)
        return out

    def filter(
        self, start: np.ndarray, poses: object, widths: object, current_width: float
    ) -> Filtered:
        """Refuse or clip a trajectory that starts at rest at tool pose ``start``."""
        P, W = check_trajectory(poses, widths)
        lim = self.limits
        rot = np.asarray(start, float)[:3, :3].copy()
        # One box for the whole stream: its floor is the highest that any rotation the
        # stream takes needs (the rotations come first; they do not depend on positions).
        # A box that moved from one period to the next would break the velocity law's
        # guarantees, which hold for a fixed box.
        turns = self._rotations(rot, P) if self.tool_points is not None or self.reach else []
        floors = [*turns, P[-1, :3, :3]] if self.tool_points is not None else []
        lo, hi = self._box(rot, *floors)
        # The centre's speed cap for the stream: what the fastest turn leaves of the limit
        # to the farthest limited point (the flange, the tool's points).
        peak = max((rotation_angle(a, b) for a, b in pairwise([rot, *turns])), default=0.0)
        step_max = min(self.step_max, max(0.0, lim.max_speed * self.dt - peak * self.reach))
        if W is None:
            W = np.full(len(P), current_width)
        counts: dict[str, list[float]] = {}

        def note(reason: str, by: float) -> None:
            if by > CLIP_REPORT_M:
                counts.setdefault(reason, []).append(by)

        prev = np.asarray(start, float)[:3, 3].copy()
        if not (np.all(prev >= lo - START_TOL_M) and np.all(prev <= hi + START_TOL_M)):
            own = self._box(rot)[0][2]
            sides = np.all(prev[:2] >= lo[:2] - START_TOL_M) and np.all(
                prev[:2] <= hi[:2] + START_TOL_M
            )
            why = (
                f"the plan turns the tool so that its centre must stay above {lo[2]:.4f} m "
                "to keep it off the table; lift the tool first"
                if sides and own - START_TOL_M <= prev[2] < lo[2] - START_TOL_M
                else "move it in by hand"
            )
            raise DriverFault(
                f"safety: the tool is at {np.round(prev, 4).tolist()}, outside the workspace "
                f"box {np.round(lo, 4).tolist()}..{list(lim.workspace_max)} (its floor keeps "
                f"the tool {TABLE_CLEARANCE_M * 1e3:.0f} mm over the table): {why}"
            )
        prev = prev.clip(lo, hi)  # a measured start may sit a hair outside a wall it was sent to
        vel, spin = np.zeros(3), np.zeros(3)
        out_p, out_w = [], []
        targets = [(P[k], float(W[k])) for k in range(len(P))]
        k = 0
        while k < len(targets) + self.settle_max:
            T, w = targets[min(k, len(targets) - 1)]
            if (
                k >= len(targets)
                and np.linalg.norm(T[:3, 3].clip(lo, hi) - prev) < SETTLE_TOL_M
                and not spin.any()
                and rotation_angle(rot, T[:3, :3]) < SETTLE_TOL_RAD
            ):
                break
            goal = T[:3, 3].clip(lo, hi)
            if k < len(targets):
                note("outside the workspace box", float(np.linalg.norm(goal - T[:3, 3])))
            v = self._velocity(prev, vel, goal, lo, step_max)
            p = (prev + v * self.dt).clip(lo, hi)  # a guard: _velocity keeps it inside
            if k < len(targets):
                note("speed, step and acceleration", float(np.linalg.norm(p - goal)))
            vel = (p - prev) / self.dt
            prev = p
            rot, spin = self._turn(rot, spin, T[:3, :3])
            if k < len(targets):
                note("rotation speed and acceleration", rotation_angle(rot, T[:3, :3]))
            wc = float(np.clip(w, 0.0, lim.max_width))
            if k < len(targets):
                note("gripper width", abs(wc - w))
            Tc = np.eye(4)
            Tc[:3, :3] = rot
            Tc[:3, 3] = p
            out_p.append(Tc)
            out_w.append(wc)
            k += 1
        settled = k - len(targets)
        # Whatever is left of the velocity and the turn rate is braked away at the
        # acceleration limits, so every stream ends at rest (the next starts from rest).
        while float(np.linalg.norm(vel)) > 1e-9 or spin.any():
            vel = self._velocity(prev, vel, prev, lo, step_max)
            prev = (prev + vel * self.dt).clip(lo, hi)
            if spin.any():
                rot, spin = self._brake_turn(rot, spin)
            Tc = np.eye(4)
            Tc[:3, :3] = rot
            Tc[:3, 3] = prev
            out_p.append(Tc)
            out_w.append(out_w[-1])
            note("braking to rest", 1.0)
        clipped = [
            f"safety: {len(v)} of {len(P)} waypoints clipped for {r} (largest {max(v) * 1e3:.1f} "
            f"{'mrad' if r.startswith('rotation') else 'mm'})"
            for r, v in counts.items()
            if r != "braking to rest"
        ]
        if "braking to rest" in counts:
            clipped.append(f"safety: {len(counts['braking to rest'])} braking periods appended")
        if settled:
            clipped.append(f"safety: {settled} settling periods appended")
        return Filtered(np.stack(out_p), np.asarray(out_w), clipped)


class Watchdog:
    """Calls ``on_trip(reason)`` once when armed and not fed within ``timeout_s``.

    A daemon thread polls a monotonic clock every ``poll_s`` (a quarter of the timeout
    unless told), so it trips at most ``timeout_s + poll_s`` after the last feed;
    :meth:`feed` is called on every fresh observation and every command sent.
    """

    def __init__(
        self, timeout_s: float, on_trip: Callable[[str], None], poll_s: float | None = None
    ) -> None:
        if not timeout_s > 0:
            raise MoreError(f"watchdog: the timeout must be positive, got {timeout_s}")
        self.timeout_s = timeout_s
        self.poll_s = timeout_s / 4.0 if poll_s is None else poll_s
        self.on_trip = on_trip
        self.tripped: str | None = None
        self._last = time.monotonic()
        self._armed = False
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="arm-watchdog", daemon=True)
        self._thread.start()

    def feed(self) -> None:
        self._last = time.monotonic()

    def arm(self) -> None:
        with self._lock:
            self._last = time.monotonic()
            self._armed = True

    def disarm(self) -> None:
        with self._lock:
            self._armed = False

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        """Not watching inside the block (a twin's world time stands still there);
        re-armed, with a fresh timer, after it if it was armed before."""
        with self._lock:
            was, self._armed = self._armed, False
        try:
            yield
        finally:
            if was:
                self.arm()

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            with self._lock:
                late = time.monotonic() - self._last
                fire = self._armed and self.tripped is None and late > self.timeout_s
                if fire:
                    self.tripped = f"watchdog: nothing fresh for {late * 1e3:.0f} ms"
                    self._armed = False
            if fire and self.tripped is not None:
                self.on_trip(self.tripped)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)

"""Hand-eye sessions: the arm carries the board through poses the cameras see.

more real record --serials S1 S2 S3 S4 --robot xarm://IP --board-on-flange --out CAP
more real record --twin --board-on-flange --out CAP      # the twin, no hardware

At each pose the arm streams there through the safety layer and settles; the frame
sets after it are read, the last one is written with the arm's measured
``T_base_flange`` (``frames.jsonl``), which ``more calib rig --world robot`` solves with.
The board's printed face looks out along the flange's +z, so each pose turns the
flange's z towards a point on an arc in front of the robot where cameras stand (the
table's far side, out of the arm's way), tilted and turned at random so that every
camera sees the board from several directions.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from more.core.capture import FRAMES_NAME, read_frames
from more.core.errors import MoreError
from more.real.arm import Arm
from more.real.realsense import CameraInfo, FrameSet, FrameSource, SourceStats
from more.real.record import RecordConfig, RecordResult, record_from
from more.real.safety import rotation_angle


@dataclass(frozen=True)
class BoardPoses:
    """Where the arm takes the board: ``T_base_flange`` poses, base frame, metres."""

    n: int = 20
    centre: tuple[float, float, float] = (0.45, 0.0, 0.25)
    """The flange's mean position."""
    spread: tuple[float, float, float] = (0.06, 0.1, 0.03)
    """Half-ranges of the flange's position about ``centre``."""
    eyes_centre: tuple[float, float, float] = (0.5, 0.0, 0.2)
    """The arc of camera positions the board turns to: its centre, ..."""
    eyes_radius: float = 0.675
    eyes_height: float = 0.425
    eyes_arc_deg: float = 200.0
    """... radius, height above its centre and angular extent about +x."""
    tilt_deg: float = 20.0
    """The largest random tilt of the board's normal off its aim."""
    seed: int = 0

    def __post_init__(self) -> None:
        if self.n < 3:
            raise MoreError(f"--poses {self.n}: a hand-eye solve needs at least 3 poses")
        if not 0.0 <= self.tilt_deg <= 45.0:
            raise MoreError(f"board tilt {self.tilt_deg} degrees is outside 0..45")

    def poses(self) -> list[np.ndarray]:
        rng = np.random.default_rng([self.seed, 22])
        arc = np.radians(self.eyes_arc_deg)
        out = []
        for k in range(self.n):
            # A sweep along the arc: each move is short.
            az = -arc / 2 + arc * (k + 0.5) / self.n
            r = self.eyes_radius
            eye = np.asarray(self.eyes_centre) + np.array(
                [r * np.cos(az), r * np.sin(az), self.eyes_height]
            )
            p = np.asarray(self.centre) + rng.uniform(-1, 1, 3) * np.asarray(self.spread)
            T = np.eye(4)
            T[:3, :3] = _facing(eye - p, rng, np.radians(self.tilt_deg))
            T[:3, 3] = p
            out.append(T)
        return out


def _facing(d: np.ndarray, rng: np.random.Generator, max_tilt: float) -> np.ndarray:
    """A rotation whose z is ``d`` tilted by at most ``max_tilt``, turned at random about it."""
    z = d / np.linalg.norm(d)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    R0 = np.stack([x, np.cross(z, x), z], axis=1)
    a = rng.uniform(0, 2 * np.pi)
    tilt = Rotation.from_rotvec(np.array([np.cos(a), np.sin(a), 0.0]) * rng.uniform(0, max_tilt))
    spin = Rotation.from_rotvec([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    return np.asarray(R0 @ (tilt * spin).as_matrix())


def board_tool_points(T_flange_tool: np.ndarray) -> np.ndarray:
    """The corners of the toolkit's board on the flange (``more calib board``'s default,
    its plane ``BOARD_STANDOFF_M`` out along the flange's z, centred on it), ``(4, 3)`` in
    the tool frame: the safety layer's tool for a hand-eye session, so that its speed
    limit holds at the board's corners and they stay off the table."""
    from more.calib.board import BoardSpec, flange_to_board

    spec = BoardSpec()
    w, h = spec.size_m
    corners = np.array([[0, 0, 0, 1], [w, 0, 0, 1], [0, h, 0, 1], [w, h, 0, 1]], float)
    T = np.linalg.inv(T_flange_tool) @ flange_to_board(spec)
    return np.asarray((corners @ T.T)[:, :3])


STILL_M = 2e-4
STILL_RAD = 1e-3
"""Two reads of the flange one control period apart this close: the arm is at rest."""
STILL_TIMEOUT_S = 3.0


def _apart(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Metres and radians between two poses."""
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), rotation_angle(a[:3, :3], b[:3, :3])


class _Posed:
    """A frame source that takes the arm to the next pose before each frame set, waits
    until the flange is measured at rest, skips the frame sets that arrived before that
    (a live camera's queue still holds frames of the move), and returns the last of
    ``settle`` sets read after it. ``pose`` is the flange's measured pose at rest; a
    frame set during which the arm moved again is refused."""

    def __init__(
        self, source: FrameSource, arm: Arm, poses: list[np.ndarray], first: int, settle: int
    ) -> None:
        self.source, self.arm, self.poses, self.settle = source, arm, poses, settle
        self.first = self.k = first
        self.pose: np.ndarray | None = None

    def _at_rest(self) -> tuple[np.ndarray, float]:
        """The flange's pose once two reads a period apart agree, and the wall time then."""
        deadline = time.monotonic() + STILL_TIMEOUT_S
        last = self.arm.read().T_base_flange
        while True:
            time.sleep(self.arm.dt)
            now = self.arm.read().T_base_flange
            m, rad = _apart(last, now)
            if m <= STILL_M and rad <= STILL_RAD:
                return now, time.time()
            if time.monotonic() > deadline:
                raise MoreError(f"pose {self.k}: the arm did not come to rest within "
                                f"{STILL_TIMEOUT_S:.0f} s (it still moved {m * 1e3:.2f} mm in "
                                "a period); check the arm")  # fmt: skip
            last = now

    @property
    def cameras(self) -> dict[str, CameraInfo]:
        return self.source.cameras

    @property
    def stats(self) -> SourceStats:
        return getattr(self.source, "stats", None) or SourceStats()

    def next(self) -> FrameSet:
        if self.k >= len(self.poses):
            raise StopIteration
        T_base_tool = self.poses[self.k] @ self.arm.T_flange_tool
        self.arm.stream(T_base_tool[None], None)
        pose, rest = self._at_rest()
        fs = self.source.next()
        while fs.frames and min(f.host_ts for f in fs.frames.values()) < rest:
            fs = self.source.next()  # arrived before the arm was at rest: of the move
        for _ in range(self.settle - 1):
            fs = self.source.next()
        m, rad = _apart(pose, self.arm.read().T_base_flange)
        if m > STILL_M or rad > STILL_RAD:
            raise MoreError(f"pose {self.k}: the arm moved {m * 1e3:.2f} mm while its frames "
                            "were read; check the arm, then rerun with --resume")  # fmt: skip
        self.pose = pose
        self.k += 1
        return dataclasses.replace(fs, index=self.k - 1 - self.first)

    def __iter__(self) -> Iterator[FrameSet]:
        return self

    def __next__(self) -> FrameSet:
        return self.next()

    def close(self) -> None:
        self.source.close()

    def __enter__(self) -> _Posed:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def record_hand_eye(
    source: FrameSource, arm: Any, cfg: RecordConfig, poses: BoardPoses, settle: int = 1
) -> RecordResult:
    """Take the board on ``arm``'s flange through ``poses``, one frame set written at
    each with the arm's measured ``T_base_flange``. ``--resume`` goes on from the
    first pose not yet written."""
    done = len(read_frames(cfg.out)) if cfg.resume and (cfg.out / FRAMES_NAME).is_file() else 0
    posed = _Posed(source, arm, poses.poses(), done, settle)
    return record_from(posed, cfg, flange=lambda _fs: posed.pose)

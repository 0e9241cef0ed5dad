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


class _Posed:
    """A frame source that takes the arm to the next pose before each frame set, and
    returns the last of ``settle`` sets read there (a live camera's queue still holds
    frames of the move)."""

    def __init__(
        self, source: FrameSource, arm: Arm, poses: list[np.ndarray], first: int, settle: int
    ) -> None:
        self.source, self.arm, self.poses, self.settle = source, arm, poses, settle
        self.first = self.k = first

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
        fs = self.source.next()
        for _ in range(self.settle - 1):
            fs = self.source.next()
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
    return record_from(posed, cfg, flange=lambda _fs: arm.read().T_base_flange)

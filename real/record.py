"""``more real record``: frame sets from a source -> a capture folder (and SDK recordings).

Data flow: source (live serials | --playback REC_DIR) -> FrameSet -> CaptureWriter
(colour PNG, aligned depth PNG in depth units, cameras.json, frames.jsonl with both
timestamps). ``--virtual CAPTURE`` instead turns a rendered capture into one SDK
recording per camera (``REC_DIR/<serial>.db3``) through software devices.

Each frame is complete on disk before its line joins ``frames.jsonl`` (the capture
writer's rule), so Ctrl-C, a crash or an unplugged camera leaves a valid folder of the
frames already written. A rerun on the same folder is refused; ``--resume`` appends.
``T_base_flange`` per frame comes from the arm holding the board (``record_from``'s
``flange``; the hand-eye session of :mod:`more.real.handeye`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from more.core.capture import CAMERAS_NAME, CaptureWriter, read_cameras, read_frames
from more.core.errors import MoreError
from more.core.folders import check_folder, claim_folder, require_kind
from more.real.realsense import (
    CameraLost,
    FrameSet,
    FrameSource,
    LiveSource,
    PlaybackSource,
    SourceStats,
    StreamSettings,
    check_serials,
    check_virtual,
    record_virtual,
)


@dataclass
class RecordConfig:
    """``more real record``: record a rig's cameras into a capture folder."""

    out: Path
    """Capture folder to write (with --virtual: the folder of SDK recordings to write)."""
    serials: tuple[str, ...] = ()
    """Live cameras by serial (``more real list`` shows them)."""
    playback: Path | None = None
    """Read the SDK's recordings REC_DIR/<serial>.db3 (or .bag) instead of live cameras."""
    virtual: Path | None = None
    """Turn this rendered capture into one SDK recording per camera (written to --out)."""
    seconds: float | None = None
    """Stop after this long (live); None: until Ctrl-C, or the end of the recordings."""
    frames: int | None = None
    """Stop after this many frame sets."""
    fps: int = 30
    """15, 30 or 60."""
    size: str = "848x480"
    """848x480 or 1280x720, colour and depth alike."""
    sync: bool = False
    """Inter-camera hardware sync (first serial master; needs the sync cables)."""
    exposure: float | None = None
    """Manual colour exposure, microseconds; default auto."""
    tolerance: float | None = None
    """Frame-set matching tolerance across cameras, seconds; default half a frame period
    with --sync, a period less 1 ms without (real/realsense.py, match_tolerance)."""
    resume: bool = False
    """Append to an existing capture folder of the same cameras."""
    keep_recording: bool = False
    """Also keep each live camera's SDK recording, OUT/recordings/<serial>.db3."""
    robot: str | None = None
    """Hand-eye session: the arm holding the board, xarm://IP (with --serials and
    --board-on-flange); each frame set is written with its T_base_flange."""
    twin: bool = False
    """Hand-eye session on the arm's twin and its rendered cameras (no hardware)."""
    board_on_flange: bool = False
    """The board is mounted on the flange: the arm takes it through --poses poses."""
    poses: int = 20
    """Hand-eye: how many board poses (one frame set written at each)."""
    seed: int = 0
    """Hand-eye: the poses' random tilts and turns (and the twin's camera layout)."""
    clear_error: bool = False
    """Hand-eye: clear an error the arm's controller already reports (a person has checked
    the cell); without it the session is refused, naming the error."""
    progress: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        sources = [
            bool(self.serials) or self.twin,
            self.playback is not None,
            self.virtual is not None,
        ]
        if sum(sources) != 1:
            raise MoreError(
                "give exactly one source: --serials S1 S2 ..., --playback, --virtual or --twin"
            )
        if (self.robot is not None or self.twin) != self.board_on_flange:
            raise MoreError(
                "a hand-eye session is --robot xarm://IP (or --twin) with --board-on-flange"
            )
        if self.twin and self.serials:
            raise MoreError("--twin renders its own cameras: leave out --serials")
        if self.robot is not None:
            from more.real.arm import parse_address

            if self.twin or not self.serials:
                raise MoreError("--robot records live cameras: give --serials, not --twin")
            parse_address(self.robot)
        try:
            w, h = (int(v) for v in self.size.lower().split("x"))
        except ValueError:
            raise MoreError(f"--size {self.size!r} is not WIDTHxHEIGHT") from None
        self.settings = StreamSettings(w, h, self.fps, self.sync, self.exposure, self.tolerance)
        if self.seconds is not None and self.seconds <= 0:
            raise MoreError("--seconds must be positive")
        if self.frames is not None and self.frames < 1:
            raise MoreError("--frames must be >= 1")
        if self.keep_recording and not self.serials:
            raise MoreError("--keep-recording keeps live cameras' recordings; a playback has them")
        if self.virtual is not None and self.resume:
            raise MoreError("--resume appends to a capture; --virtual writes recordings")


@dataclass
class RecordResult:
    out: Path
    frames: dict[str, int]
    """Frames written per camera."""
    sets: int
    incomplete: int
    """Frame sets with a camera missing (written without it)."""
    seconds: float
    lost_at_start: dict[str, int]
    unpaired: dict[str, int]
    """Recorded colour or depth frames with no partner in the other stream, per camera."""
    skipped: dict[str, int]
    """Free-running cameras' frames passed over for a tighter set, per camera."""
    stopped: str
    """Why the recording stopped: "end", "limit" or "interrupted"."""


def check_out(cfg: RecordConfig) -> None:
    """Refuse ``--out`` when it is a folder of another kind, or holds a capture and
    ``--resume`` is not given: before any camera or arm is started."""
    check_folder(cfg.out, "capture")
    if (cfg.out / CAMERAS_NAME).is_file() and not cfg.resume:
        n = len(read_frames(cfg.out))
        raise MoreError(
            f"{cfg.out} already holds a capture ({n} frame(s)); pass --resume to append to it, "
            "or choose another --out"
        )


def check_kept_recordings(cfg: RecordConfig) -> None:
    """With ``--keep-recording``, refuse an ``OUT/recordings/<serial>.db3`` that exists
    (the SDK would write over it): before any camera or arm is started."""
    if not cfg.keep_recording:
        return
    taken = [p for p in (cfg.out / "recordings" / f"{s}.db3" for s in cfg.serials) if p.exists()]
    if taken and cfg.resume:
        raise MoreError(
            f"{taken[0]} exists and an SDK recording cannot be appended to: resume without "
            "--keep-recording (the recordings so far are kept)"
        )
    if taken:
        raise MoreError(f"{taken[0]} exists; choose another --out")


def kept_recordings(cfg: RecordConfig) -> Path | None:
    """The folder the live cameras' SDK recordings go to (``--keep-recording``), made
    inside the claimed capture folder; None without the option."""
    if not cfg.keep_recording:
        return None
    # Claimed first: the recordings folder inside would make it a folder that holds no
    # capture, which record_from then refuses.
    claim_folder(cfg.out, "capture")
    keep = cfg.out / "recordings"
    keep.mkdir(parents=True, exist_ok=True)
    return keep


def record(cfg: RecordConfig) -> RecordResult:
    """Record frame sets into ``cfg.out`` until the source ends, a limit, or Ctrl-C."""
    check_out(cfg)
    if cfg.playback is not None:
        require_kind(cfg.playback, "recordings", "--playback")
        source: LiveSource | PlaybackSource = PlaybackSource(cfg.playback, cfg.tolerance)
    else:
        check_kept_recordings(cfg)
        check_serials(list(cfg.serials), cfg.settings)
        source = LiveSource(list(cfg.serials), cfg.settings, record_to=kept_recordings(cfg))
    with source:
        return record_from(source, cfg)


FlangePose = Callable[[FrameSet], "np.ndarray | None"]
"""``T_base_flange (4, 4)`` at a frame set's time, or None: the arm's pose per frame."""


def record_from(
    source: FrameSource, cfg: RecordConfig, flange: FlangePose | None = None
) -> RecordResult:
    """Write ``source``'s frame sets into ``cfg.out`` (any source: live, playback, virtual).

    ``flange``, where an arm holds the board, gives each frame's ``T_base_flange`` for
    ``frames.jsonl`` (``more calib rig --world robot``).
    """
    check_out(cfg)
    if cfg.resume and (cfg.out / CAMERAS_NAME).is_file():
        stored = read_cameras(cfg.out)
        if set(stored) != set(source.cameras):
            raise MoreError(
                f"{cfg.out} holds cameras {', '.join(sorted(stored))}, the source has "
                f"{', '.join(sorted(source.cameras))}; choose another --out"
            )
    claim_folder(cfg.out, "capture")
    writer = CaptureWriter(cfg.out, source.cameras)
    return _record_loop(cfg, source, writer, flange)


def _record_loop(
    cfg: RecordConfig, source: FrameSource, writer: CaptureWriter, flange: FlangePose | None
) -> RecordResult:
    start_index = writer.next_index
    t0 = time.monotonic()
    stopped = "end"
    bar = tqdm(desc=f"record {cfg.out.name}", unit="set", disable=not cfg.progress)
    written = {s: 0 for s in source.cameras}
    sets = 0
    stats = getattr(source, "stats", None) or SourceStats()
    fault: CameraLost | None = None
    try:
        while True:
            if cfg.frames is not None and sets >= cfg.frames:
                stopped = "limit"
                break
            if cfg.seconds is not None and time.monotonic() - t0 >= cfg.seconds:
                stopped = "limit"
                break
            try:
                fs = source.next()
            except StopIteration:
                break
            except CameraLost as exc:
                fault = exc
                break
            index = start_index + fs.index
            writer.write_frame(
                index,
                {s: f.colour for s, f in fs.frames.items()},
                {s: f.depth for s, f in fs.frames.items()},
                stamps={s: (f.device_ts, f.host_ts) for s, f in fs.frames.items()},
                T_base_flange=None if flange is None else flange(fs),
            )
            for s in fs.frames:
                written[s] += 1
            sets += 1
            bar.update(1)
            dt = max(time.monotonic() - t0, 1e-9)
            bar.set_postfix_str(
                " ".join(f"{s}:{n}" for s, n in written.items())
                + f" dropped:{stats.incomplete} {sets / dt:.1f} fps"
            )
    except KeyboardInterrupt:
        stopped = "interrupted"
    finally:
        bar.close()
    if fault is not None:
        raise MoreError(f"{fault}; {cfg.out} keeps the {sets} frame set(s) written") from None
    return RecordResult(
        cfg.out, written, sets, stats.incomplete, time.monotonic() - t0,
        dict(stats.lost_at_start), dict(stats.unpaired), dict(stats.skipped), stopped,
    )  # fmt: skip


def record_virtual_folder(cfg: RecordConfig) -> dict[str, Any]:
    """``--virtual CAPTURE --out REC_DIR``: claim REC_DIR as recordings, write them."""
    assert cfg.virtual is not None
    require_kind(cfg.virtual, "capture", "--virtual")
    check_folder(cfg.out, "recordings")
    cap = check_virtual(cfg.virtual, cfg.fps)
    claim_folder(cfg.out, "recordings")
    bar = tqdm(total=len(cap.frames), desc="virtual rig", unit="frame", disable=not cfg.progress)
    paths = record_virtual(cfg.virtual, cfg.out, cfg.fps, progress=lambda _i: bar.update(1))
    bar.close()
    return {"recordings": paths, "frames": len(cap.frames)}

"""``more real ...``: thin wrappers over more.real.

more real list                                                  # connected RealSense devices
more real record --serials S1 S2 S3 S4 --out CAP --seconds 20   # live cameras -> capture folder
more real record --playback REC_DIR --out CAP                   # the SDK's recordings -> capture
more real record --virtual CAPTURE --out REC_DIR                # rendered capture -> recordings
more real record --serials ... --robot xarm://IP --board-on-flange --out CAP  # hand-eye session
more real record --twin --board-on-flange --out CAP             # hand-eye on the twin
more real segment CAP --rig rig.json --out CAP                  # CAP/<serial>/mask/NNNNNN.png
more real fuse CAP --rig rig.json --out clouds.h5               # masks, fusion, FPS 512, tracking
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from more.core.errors import MoreError
from more.tools.args import parse


@dataclass
class ListConfig:
    """``more real list``: the RealSense devices connected now."""


def list_cmd(argv: list[str]) -> int:
    from more.real.realsense import list_devices

    parse(ListConfig, argv, "more real list")
    devices = list_devices()
    if not devices:
        print("no RealSense device found (check the USB 3 cable and port, and `lsusb`)")
        return 0
    print(f"{'serial':<16} {'model':<28} {'firmware':<14} USB")
    for d in devices:
        print(f"{d.serial:<16} {d.model:<28} {d.firmware:<14} {d.usb or '-'}")
    return 0


def record_cmd(argv: list[str]) -> int:
    from more.real.record import RecordConfig, record, record_virtual_folder

    cfg = parse(RecordConfig, argv, "more real record")
    if cfg.virtual is not None:
        out = record_virtual_folder(cfg)
        print(f"wrote {len(out['recordings'])} SDK recording(s) of {out['frames']} frame(s) "
              f"to {cfg.out}")  # fmt: skip
        return 0
    if cfg.board_on_flange:
        from more.tools.robot_cmds import record_hand_eye

        res = record_hand_eye(cfg)
    else:
        res = record(cfg)
    per = ", ".join(f"{s} {n}" for s, n in res.frames.items())
    print(f"{res.out}: {res.sets} frame set(s) in {res.seconds:.1f} s "
          f"({res.sets / max(res.seconds, 1e-9):.1f} sets/s); frames per camera: {per}; "
          f"{res.incomplete} set(s) with a camera missing")  # fmt: skip
    skipped = {s: n for s, n in res.skipped.items() if n}
    if skipped:
        shown = ", ".join(f"{s} {n}" for s, n in skipped.items())
        print(f"frames passed over to pair free-running cameras' nearest frames: {shown}")
    lost = {s: n for s, n in res.lost_at_start.items() if n}
    if lost:
        shown = ", ".join(f"{s} {n}" for s, n in lost.items())
        print(f"the playback lost frames before its first delivered one (SDK behaviour): {shown}")
    if res.unpaired:
        shown = ", ".join(f"{s} {n}" for s, n in res.unpaired.items())
        print(f"recorded frames without a colour or depth partner (left out): {shown}")
    if res.stopped == "interrupted":
        print("interrupted: the frames written are kept; rerun with --resume to append")
        return 130
    return 0


@dataclass
class SegmentConfig:
    """``more real segment``: the object's mask in every view of every frame."""

    capture: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="CAPTURE")]
    rig: Path
    """rig.json from ``more calib rig`` (its cameras must be the capture's)."""
    out: Path
    """The capture folder itself: masks go to OUT/<serial>/mask/NNNNNN.png."""
    segmenter: str = "geometric"
    """geometric (no weights) or sam3 (pip install -e '.[sam3]', a CUDA GPU, --weights)."""
    prompt: str | None = None
    """sam3: the text prompt, e.g. "box"."""
    weights: Path | None = None
    """sam3: the local checkpoint file (never downloaded)."""
    tokenizer: Path | None = None
    """sam3: the local BPE tokenizer file (the sam3 wheel does not ship it)."""
    seed: tuple[float, float, float] | None = None
    """geometric: pick the object nearest this world point (metres); default: the
    workspace centre on the table."""
    progress: bool = True


def segment_cmd(argv: list[str]) -> int:
    from more.real.segment import GeometricOptions, make_segmenter, segment_capture

    cfg = parse(SegmentConfig, argv, "more real segment")
    if cfg.segmenter == "geometric":
        seg = make_segmenter("geometric", options=GeometricOptions(seed=cfg.seed))
    else:
        opts = {"prompt": cfg.prompt, "weights": cfg.weights, "tokenizer": cfg.tokenizer}
        seg = make_segmenter(cfg.segmenter, **opts)
    settings: dict[str, object] = {"seed": None if cfg.seed is None else list(cfg.seed)}
    if cfg.segmenter != "geometric":  # the file names only: the same weights elsewhere agree
        settings.update(
            prompt=cfg.prompt, weights=None if cfg.weights is None else cfg.weights.name
        )
    res = segment_capture(cfg.capture, cfg.rig, cfg.out, seg, cfg.progress, settings)
    per = ", ".join(f"{s} {n}" for s, n in res.pixels.items())
    print(f"{cfg.out}: {res.masks_written} mask(s) written over {res.frames} frame(s) "
          f"(object pixels per camera: {per})")  # fmt: skip
    return 0


@dataclass
class FuseConfig:
    """``more real fuse``: per frame of a segmented capture, the fused and tracked cloud."""

    capture: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="CAPTURE")]
    rig: Path
    """rig.json from ``more calib rig``."""
    out: Path
    """HDF5 file: points (T, N, 3) world frame, frames (T,), ids (N,)."""
    points: int = 512
    progress: bool = True


def fuse_cmd(argv: list[str]) -> int:
    from more.real.perception import fuse_capture_frames

    cfg = parse(FuseConfig, argv, "more real fuse")
    if cfg.out.suffix not in (".h5", ".hdf5"):
        raise MoreError(f"--out {cfg.out}: clouds are written as an .h5 file")
    res = fuse_capture_frames(cfg.capture, cfg.rig, cfg.out, cfg.points, cfg.progress)
    print(f"wrote {cfg.out}: {res.frames} frame(s) of {res.points} tracked points")
    return 0

"""RealSense capture: one pipeline after the source, three sources.

Data flow, the same for every source::

    source (live device | SDK recording | virtual rig of software devices)
      -> per camera: colour + depth pairing (the SDK's syncer / pipeline)
      -> rs.align to colour (the SDK's own align)
      -> CameraFrame (RGB uint8, depth uint16 in depth units, device_ts, host_ts)
      -> match across cameras by device timestamp within a tolerance -> FrameSet

Units and frames: images are ``(H, W, 3)`` uint8 RGB and ``(H, W)`` uint16 depth in
units of ``CameraInfo.depth_scale`` metres, aligned to the colour stream; the
intrinsics are the colour stream's, with its factory distortion model (D455 colour
streams report inverse Brown-Conrady; the coefficients are kept, never zeroed).
Timestamps are seconds: ``device_ts`` is the frame's SDK timestamp (the device
clock, mapped to the host clock when global time is on), ``host_ts`` the host's
time of arrival (the frame's ``time_of_arrival`` metadata, which recordings keep).

Sources:

- :class:`LiveSource`: devices by serial, through ``rs.pipeline``;
- :class:`PlaybackSource`: ``REC_DIR/<serial>.db3`` (or ``.bag``) through the same
  ``rs.pipeline`` code, via ``rs.config.enable_device_from_file``, real time off;
- :class:`VirtualSource`: one ``rs.software_device`` per camera, fed by any
  renderer (a callback ``render(index) -> {serial: (colour, depth)}``, or a capture
  folder). A software device cannot join ``rs.context``, so ``rs.pipeline`` cannot
  open it: it feeds ``rs.syncer`` and ``rs.align`` directly. :func:`record_virtual`
  writes the same software devices to SDK recordings (``rs.recorder``), which
  :class:`PlaybackSource` then reads like a real camera's.

What only a connected camera exercises: :class:`LiveSource`'s sensor options and its
recording (``rs.config.enable_record_to_file``). pyrealsense2 2.59.2 offers no device
for a pipeline to record without hardware: ``software_device.add_to(ctx)`` leaves
``ctx.query_devices()`` empty (the context keeps only a weak reference to the device
information that call makes, which nothing else holds), and a pipeline that records a
recording loaded into its context (``ctx.load_device``) aborts the process
(``playback_sensor::unregister_before_start_callback`` is not implemented).

Known SDK behaviour that the code handles:

- the syncer pairs colour and depth only when frame numbers and timestamps agree
  with the frame rate (timestamp ms = n * 1000 / fps, plus a constant offset);
- the syncer emits its very first frame alone, so the virtual source primes each
  device with one frame pair that is not delivered;
- a playback through one pipeline with both streams may lose its first frame set
  (the pipeline starts playing before real time is off, and its syncer emits the
  first frame unpaired) and, with real time off, may pair colour with the wrong
  depth frame; so a recording is read through one pipeline per stream, real time
  switched off on the resolved device before it starts, and paired by timestamp.
  Whatever a recording still lacks at its start is reported in ``stats.lost_at_start``;
- ``rs.align`` leaves a few per cent of pixels without depth (a moire of holes where
  the mapping crosses pixel boundaries), even between identical intrinsics; the
  depth it does fill agrees with the source to one unit on >= 99 % of them;
- a recording is finalised only when the recorder and every sensor reference are
  released (:class:`VirtualDevice.close` drops them all).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import pyrealsense2 as rs

from more.core.capture import CameraInfo, Capture, open_capture
from more.core.errors import MoreError

SIZES = ((848, 480), (1280, 720))
"""Colour and depth modes that a D455 offers for both streams."""
FPS_CHOICES = (15, 30, 60)
MAX_FPS_1280 = 30
"""A D455's depth and colour streams reach at most 30 fps at 1280x720."""
USB2_MAX = (848, 480, 15)
"""The most a USB 2 link carries for colour + depth together (width, height, fps)."""
WAIT_TIMEOUT_S = 5.0
"""A live camera that delivers nothing for this long is lost (unplugged)."""
PLAYBACK_WAIT_S = 1.0
"""A playback that delivers nothing for this long has ended."""
LOST_AFTER_S = 1.0
"""A camera missing from every frame set for this long (at the frame rate) is lost."""
VIRTUAL_OFFSET_S = 0.0007
"""The virtual rig's camera k runs k * this many seconds behind camera 0 (inter-camera
jitter well inside the match tolerance)."""

_DIST_TO_RS = {
    "none": rs.distortion.none,
    "brown_conrady": rs.distortion.brown_conrady,
    "inverse_brown_conrady": rs.distortion.inverse_brown_conrady,
}
_RS_TO_DIST = {v: k for k, v in _DIST_TO_RS.items()}


class CameraLost(MoreError):
    """A camera stopped delivering frames (unplugged, or its recording ended early)."""


def match_tolerance(fps: int, synced: bool) -> float:
    """The default frame-set tolerance, seconds: half a frame period for hardware-synced
    cameras (their frames start together), else one period less ``FREE_RUN_MARGIN_S``.

    Free-running cameras start their frames at unrelated phases, spread over a whole
    period: at half a period the cameras beyond it from the earliest miss every set
    (four D455s at 30 fps left most sets incomplete). Within a period each camera's
    next frame joins, so every set holds one frame of each, at most a period apart.
    """
    return 0.5 / fps if synced else 1.0 / fps - FREE_RUN_MARGIN_S


FREE_RUN_MARGIN_S = 0.001
"""Below a whole period, so that a camera's frame after next never joins its set."""


@dataclass(frozen=True)
class StreamSettings:
    """Colour and depth stream settings, the same for every camera of a rig."""

    width: int = 848
    height: int = 480
    fps: int = 30
    sync: bool = False
    """Inter-camera hardware sync: the first camera is master, the others follow it
    (needs the sync cable between the cameras)."""
    exposure_us: float | None = None
    """Manual colour exposure in microseconds; None keeps auto exposure."""
    match_tolerance_s: float | None = None
    """Frames of different cameras whose device timestamps differ by at most this
    many seconds form one frame set; None: :func:`match_tolerance`."""

    def __post_init__(self) -> None:
        if (self.width, self.height) not in SIZES:
            shown = ", ".join(f"{w}x{h}" for w, h in SIZES)
            raise MoreError(f"size {self.width}x{self.height} is not one of {shown}")
        if self.fps not in FPS_CHOICES:
            raise MoreError(f"fps {self.fps} is not one of {', '.join(map(str, FPS_CHOICES))}")
        if (self.width, self.height) == (1280, 720) and self.fps > MAX_FPS_1280:
            raise MoreError(f"a D455 streams 1280x720 at up to {MAX_FPS_1280} fps; use 848x480")
        if self.exposure_us is not None and not 1 <= self.exposure_us <= 165000:
            raise MoreError(f"exposure {self.exposure_us} us is outside 1..165000")
        if self.match_tolerance_s is not None and not 0 < self.match_tolerance_s < 1:
            raise MoreError("the match tolerance must be between 0 and 1 s")

    @property
    def tolerance_s(self) -> float:
        return self.match_tolerance_s or match_tolerance(self.fps, self.sync)

    @property
    def needs_usb3(self) -> bool:
        w, h, f = USB2_MAX
        return self.width * self.height > w * h or self.fps > f


class CameraFrame(NamedTuple):
    colour: np.ndarray
    """``(H, W, 3)`` uint8 RGB."""
    depth: np.ndarray
    """``(H, W)`` uint16 in depth units (``CameraInfo.depth_scale`` m), aligned to colour."""
    device_ts: float
    """Seconds, the device's frame timestamp."""
    host_ts: float
    """Seconds, the host's time of arrival."""
    frame_number: int = -1
    """The SDK's frame counter for this camera."""


@dataclass
class FrameSet:
    """One matched set of frames across the rig."""

    index: int
    """0, 1, 2, ... in delivery order."""
    frames: dict[str, CameraFrame]
    """Per serial present in this set."""
    missing: tuple[str, ...] = ()
    """Serials of the rig with no frame in this set (reported, and counted in the stats)."""

    @property
    def serials(self) -> list[str]:
        return list(self.frames)


@dataclass
class SourceStats:
    """What a source delivered so far."""

    sets: int = 0
    frames: dict[str, int] = field(default_factory=dict)
    """Frames delivered per camera."""
    incomplete: int = 0
    """Frame sets with at least one camera missing."""
    missing: dict[str, int] = field(default_factory=dict)
    """Frame sets each camera was missing from."""
    lost_at_start: dict[str, int] = field(default_factory=dict)
    """Frames a playback lost before its first delivered frame, per camera."""
    unpaired: dict[str, int] = field(default_factory=dict)
    """Colour or depth frames of a recording with no partner in the other stream."""
    skipped: dict[str, int] = field(default_factory=dict)
    """Free-running cameras: frames passed over so that a set pairs each camera's frame
    nearest the others' (see :class:`_MatchedSource`)."""


@runtime_checkable
class FrameSource(Protocol):
    """What the recorder and the perception read: matched frame sets of one rig."""

    @property
    def cameras(self) -> dict[str, CameraInfo]: ...

    def next(self) -> FrameSet:
        """The next frame set; StopIteration at the end of a finite source."""
        ...

    def __iter__(self) -> Iterator[FrameSet]: ...

    def close(self) -> None: ...

    def __enter__(self) -> FrameSource: ...

    def __exit__(self, *exc: object) -> None: ...


# --- the one pipeline after the source ------------------------------------------------------


def camera_info(colour_profile: Any, depth_scale: float) -> CameraInfo:
    """The colour stream's intrinsics, distortion and the depth units as a CameraInfo.

    The SDK stores float32: each value is read back as the shortest decimal that is
    the same float32, so 0.001 stays 0.001.
    """
    intr = colour_profile.as_video_stream_profile().get_intrinsics()
    if intr.model not in _RS_TO_DIST:
        raise MoreError(
            f"colour stream distortion model {intr.model} is not supported "
            f"(supported: {', '.join(_DIST_TO_RS)})"
        )

    def f32(v: float) -> float:
        return float(str(np.float32(v)))

    K = [[f32(intr.fx), 0.0, f32(intr.ppx)], [0.0, f32(intr.fy), f32(intr.ppy)], [0, 0, 1.0]]
    return CameraInfo(
        int(intr.width), int(intr.height), np.asarray(K), _RS_TO_DIST[intr.model],
        np.asarray([f32(c) for c in intr.coeffs]), f32(depth_scale),
    )  # fmt: skip


def _host_ts(frame: Any) -> float:
    toa = rs.frame_metadata_value.time_of_arrival
    if frame.supports_frame_metadata(toa):
        return float(frame.get_frame_metadata(toa)) / 1000.0
    return time.time()


class _Aligner:
    """rs.align to colour, then numpy copies of both images and the two timestamps."""

    def __init__(self, tolerance_s: float = 1.0) -> None:
        self.align = rs.align(rs.stream.color)
        self.tolerance_s = tolerance_s
        """A colour and a depth frame further apart than this are not a pair."""

    def __call__(self, frames: Any) -> CameraFrame | None:
        fs = frames.as_frameset()
        c, d = fs.get_color_frame(), fs.get_depth_frame()
        if not (c and d):
            return None  # an unpaired frame: the camera is missing from this set
        if abs(c.get_timestamp() - d.get_timestamp()) > 1000.0 * self.tolerance_s:
            return None  # paired by the SDK across frames: not one moment, so not a pair
        fs = self.align.process(fs)
        c, d = fs.get_color_frame(), fs.get_depth_frame()
        colour = np.array(np.asanyarray(c.get_data()), dtype=np.uint8, copy=True)
        depth = np.array(np.asanyarray(d.get_data()), dtype=np.uint16, copy=True)
        return CameraFrame(
            colour, depth, c.get_timestamp() / 1000.0, _host_ts(c), int(c.get_frame_number())
        )


class _CameraStream(Protocol):
    def poll(self) -> CameraFrame | None:
        """The camera's next aligned frame; None if it has none now (or ever again)."""
        ...

    @property
    def ended(self) -> bool: ...

    def close(self) -> None: ...


class _MatchedSource:
    """Match per-camera streams into frame sets by device timestamp (shared by all sources).

    Each camera keeps its next frame as a head. The earliest head sets the reference
    time; every head within the tolerance of it joins the set, the others (ahead,
    because their camera dropped a frame) wait for the next set. A camera with no head
    is missing from the set; missing for ``LOST_AFTER_S`` in a row, it is lost.

    Free-running cameras (a tolerance over half a period, :func:`match_tolerance`) have
    their heads tightened first: while passing over the earliest head for that camera's
    next frame would make the span of the heads shorter, it is passed over (counted in
    ``stats.skipped``). Otherwise a camera that started late could pair each frame with
    the others' frames of nearly a period before, for as long as the stream runs.
    """

    def __init__(self, cameras: dict[str, CameraInfo], fps: int, tolerance_s: float) -> None:
        self._cameras = cameras
        self.fps, self.tolerance_s = fps, tolerance_s
        self.free_running = tolerance_s > 0.5 / fps + 1e-9
        self.stats = SourceStats(frames={s: 0 for s in cameras}, missing={s: 0 for s in cameras},
                                 skipped={s: 0 for s in cameras})  # fmt: skip
        self._streams: dict[str, _CameraStream] = {}
        self._heads: dict[str, CameraFrame] = {}
        self._last: dict[str, int] = {s: -1 for s in cameras}
        self._run: dict[str, int] = {s: 0 for s in cameras}
        self._closed = False
        self._fault: CameraLost | None = None

    @property
    def cameras(self) -> dict[str, CameraInfo]:
        return dict(self._cameras)

    def next(self) -> FrameSet:
        if self._fault is not None:
            raise self._fault
        for s, stream in self._streams.items():
            if s not in self._heads and not stream.ended:
                got = self._poll(s, stream)
                if got is not None:
                    self._heads[s] = got
        if not self._heads:
            raise StopIteration
        if self.free_running:
            self._tighten()
        t_ref = min(h.device_ts for h in self._heads.values())
        tol = self.tolerance_s
        frames = {s: h for s, h in self._heads.items() if h.device_ts - t_ref <= tol}
        for s in frames:
            del self._heads[s]
        index = self.stats.sets
        missing = tuple(s for s in self._cameras if s not in frames)
        self.stats.sets += 1
        self.stats.incomplete += bool(missing)
        for s in frames:
            self.stats.frames[s] += 1
            self._last[s] = index
            self._run[s] = 0
        lost_after = max(2, round(LOST_AFTER_S * self.fps))
        for s in missing:
            self.stats.missing[s] += 1
            self._run[s] += 1
            if self._run[s] >= lost_after and self._fault is None:
                self._fault = self._lost(
                    s, f"{self._run[s]} sets in a row without it", "its recording ended early"
                )
        return FrameSet(index, frames, missing)  # this set is delivered; the fault comes next

    def _lost(self, s: str, detail: str, cause: str) -> CameraLost:
        last = self._last[s]
        when = f"after frame set {last}" if last >= 0 else "before the first frame set"
        return CameraLost(f"camera {s} stopped delivering frames {when} ({detail}): "
                          f"unplugged, or {cause}")  # fmt: skip

    def _poll(self, s: str, stream: _CameraStream) -> CameraFrame | None:
        """``stream.poll()``; a live camera that times out is lost, named with its last
        frame set as a recording that ends early is."""
        try:
            return stream.poll()
        except CameraLost as exc:
            self._fault = self._lost(s, str(exc), "its stream died")
            raise self._fault from None

    def _tighten(self) -> None:
        """Pass over the earliest head while all heads would join one set (they span no
        more than the tolerance) and its camera's next frame, a period later, would make
        that span shorter by a quarter period or more (less is jitter: two cameras half a
        period apart would flip between pairings and lose a frame each time). A camera's
        dropped frame leaves a span of a whole period, over the tolerance, and is not
        tightened: its partner comes out as an incomplete set, as with synced cameras.
        Stops where a next frame is not there yet (a virtual camera before its render)."""
        period = 1.0 / self.fps
        for _ in range(2 * len(self._heads)):
            order = sorted(self._heads.items(), key=lambda kv: kv[1].device_ts)
            if len(order) < 2:
                return
            (s0, h0), h1, last = order[0], order[1][1].device_ts, order[-1][1].device_ts
            span = last - h0.device_ts
            tighter = max(last, h0.device_ts + period) - h1
            if span > self.tolerance_s or tighter > span - 0.25 * period:
                return
            stream = self._streams.get(s0)
            nxt = None if stream is None or stream.ended else self._poll(s0, stream)
            if nxt is None:
                return
            self._heads[s0] = nxt
            self.stats.skipped[s0] += 1

    def __next__(self) -> FrameSet:
        return self.next()

    def __iter__(self) -> Iterator[FrameSet]:
        return self

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for stream in self._streams.values():
            stream.close()
        self._streams.clear()

    def __enter__(self) -> _MatchedSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- live devices and recordings: rs.pipeline ------------------------------------------------


def _start(pipe: Any, cfg: Any, playback: bool, where: str) -> Any:
    try:
        if playback:
            # Real time off before the pipeline starts: resolve() opens the playback
            # device that start() then reuses (the context keeps it by file name).
            resolved = cfg.resolve(rs.pipeline_wrapper(pipe))
            resolved.get_device().as_playback().set_real_time(False)
        return pipe.start(cfg)
    except RuntimeError as exc:
        raise MoreError(f"{where}: pyrealsense2 {rs.__version__} cannot open it ({exc})") from None


def _stop(pipe: Any) -> None:
    try:
        pipe.stop()
    except RuntimeError:
        pass  # already stopped (the end of a recording)


def wait_complete(frames: Any, align: _Aligner, timeout_s: float) -> CameraFrame:
    """The next complete (colour and depth) frame from ``frames`` (an ``rs.pipeline`` or
    ``rs.syncer``); ``CameraLost`` when none comes within ``timeout_s``, whether the camera
    sends nothing or only half-sets (a stream that died: colour without depth, or the
    reverse)."""
    deadline = time.monotonic() + timeout_s
    halves = 0
    while (left := deadline - time.monotonic()) > 0:
        ok, got = frames.try_wait_for_frames(max(1, int(left * 1000)))
        if not ok:
            break
        frame = align(got)
        if frame is not None:
            return frame
        halves += 1
    wait = f"{timeout_s:.0f} s" if timeout_s >= 1 else f"{timeout_s * 1000:.0f} ms"
    raise CameraLost(
        f"no frames for {wait}"
        if not halves
        else f"{halves} frame sets in {wait}, none with both colour and depth"
    )


class _PipelineStream:
    """One live camera through rs.pipeline (colour and depth paired by its syncer)."""

    def __init__(self, cfg: Any, where: str) -> None:
        self.pipe: Any = rs.pipeline()
        self.profile = _start(self.pipe, cfg, False, where)
        self.timeout_ms = int(WAIT_TIMEOUT_S * 1000)
        colour = self.profile.get_stream(rs.stream.color)
        depth_scale = self.profile.get_device().first_depth_sensor().get_depth_scale()
        self.info = camera_info(colour, depth_scale)
        self.align = _Aligner(0.5 / colour.fps())
        self.ended = False

    def poll(self) -> CameraFrame | None:
        return wait_complete(self.pipe, self.align, self.timeout_ms / 1000.0)

    def close(self) -> None:
        if self.pipe is not None:
            _stop(self.pipe)
            self.pipe = None


class _Composer:
    """Colour and depth frames -> one SDK frame set (a processing block's composite), which
    is what rs.align takes."""

    def __init__(self) -> None:
        self._pair: list[Any] = []
        self.block = rs.processing_block(self._compose)
        self.queue = rs.frame_queue(2, keep_frames=True)
        self.block.start(self.queue)

    def _compose(self, frame: Any, source: Any) -> None:
        source.frame_ready(source.allocate_composite_frame(self._pair))

    def __call__(self, colour: Any, depth: Any) -> Any:
        self._pair = [colour, depth]
        self.block.invoke(colour)
        return self.queue.wait_for_frame(1000)


class _PlaybackStream:
    """One camera's recording: one rs.pipeline per stream over the same file.

    Why not one pipeline with both streams: with real time off, its syncer was seen to
    pair every colour frame of a recording with the last depth frame (the two sensors'
    playback threads race; about one file in thirty here). A pipeline per stream hands
    out every frame in order; colour and depth are then paired by timestamp (within half
    a frame period) and composed into one frame set for rs.align.
    """

    def __init__(self, path: Path) -> None:
        self.where = f"recording {path}"
        self.pipes: dict[Any, Any] = {}
        profiles = {}
        try:
            for kind in (rs.stream.color, rs.stream.depth):
                cfg = rs.config()
                cfg.enable_device_from_file(str(path), repeat_playback=False)
                cfg.enable_stream(kind)
                pipe = rs.pipeline()
                profiles[kind] = _start(pipe, cfg, True, self.where)
                self.pipes[kind] = pipe
        except MoreError:
            self.close()
            raise
        colour = profiles[rs.stream.color].get_stream(rs.stream.color)
        scale = profiles[rs.stream.depth].get_device().first_depth_sensor().get_depth_scale()
        self.info = camera_info(colour, scale)
        self.fps = int(colour.fps())
        self.align = _Aligner(0.5 / self.fps)
        self.compose = _Composer()
        self.ended = False
        self.unpaired = 0
        """Frames of one stream with no partner in the other (counted, not delivered)."""

    def _next(self, kind: Any) -> Any:
        ok, frames = self.pipes[kind].try_wait_for_frames(int(PLAYBACK_WAIT_S * 1000))
        if not ok:
            return None
        f = frames.get_color_frame() if kind == rs.stream.color else frames.get_depth_frame()
        f.keep()
        return f

    def poll(self) -> CameraFrame | None:
        if self.ended:
            return None
        c, d = self._next(rs.stream.color), self._next(rs.stream.depth)
        tol = 500.0 / self.fps  # ms
        while c and d and abs(c.get_timestamp() - d.get_timestamp()) > tol:
            self.unpaired += 1
            if c.get_timestamp() < d.get_timestamp():
                c = self._next(rs.stream.color)
            else:
                d = self._next(rs.stream.depth)
        if not (c and d):
            self.ended = True
            return None
        return self.align(self.compose(c, d))

    def close(self) -> None:
        for pipe in self.pipes.values():
            _stop(pipe)
        self.pipes = {}


@dataclass(frozen=True)
class DeviceInfo:
    serial: str
    model: str
    firmware: str
    usb: str
    """USB type descriptor, e.g. "3.2"; empty where the device does not say."""


def list_devices() -> list[DeviceInfo]:
    """The RealSense devices connected now (``rs.context``)."""
    out = []
    for dev in rs.context().query_devices():

        def info(key: Any, d: Any = dev) -> str:
            return str(d.get_info(key)) if d.supports(key) else ""

        out.append(
            DeviceInfo(
                info(rs.camera_info.serial_number), info(rs.camera_info.name),
                info(rs.camera_info.firmware_version), info(rs.camera_info.usb_type_descriptor),
            )
        )  # fmt: skip
    return out


def check_usb(serial: str, usb: str, settings: StreamSettings) -> None:
    """Refuse a camera on a USB 2 link when the settings need USB 3."""
    if usb.startswith("2") and settings.needs_usb3:
        w, h, f = USB2_MAX
        raise MoreError(
            f"camera {serial} is on a USB {usb} link, but {settings.width}x{settings.height} at "
            f"{settings.fps} fps needs USB 3 (use a USB 3 port and cable, or at most {w}x{h} "
            f"at {f} fps)"
        )


def check_serials(serials: list[str], settings: StreamSettings) -> None:
    """Refuse serials that are not connected (naming those that are), or on USB 2 links
    that the settings are too much for."""
    if not serials or len(set(serials)) != len(serials):
        raise MoreError("give each camera's serial once (--serials S1 S2 ...)")
    found = {d.serial: d for d in list_devices()}
    absent = [s for s in serials if s not in found]
    if absent:
        shown = ", ".join(sorted(found)) or "none"
        raise MoreError(f"camera {absent[0]} is not connected (connected: {shown})")
    for s in serials:
        check_usb(s, found[s].usb, settings)


class LiveSource(_MatchedSource):
    """Connected cameras by serial; depth and colour at ``settings``, aligned to colour.

    With ``record_to``, each camera's stream is also written by the SDK to
    ``record_to/<serial>.db3`` (``rs.config.enable_record_to_file``), finalised on close:
    until then it is ``.<serial>.partial.db3``, so a crash leaves no half-written file
    under a recording's name.
    """

    def __init__(
        self, serials: list[str], settings: StreamSettings, record_to: Path | None = None
    ) -> None:
        check_serials(serials, settings)
        self._recordings: dict[Path, Path] = {}
        # Sync mode, global time and exposure are set before streaming starts.
        devices = {str(d.get_info(rs.camera_info.serial_number)): d
                   for d in rs.context().query_devices()}  # fmt: skip
        for k, s in enumerate(serials):
            _configure_sensors(devices[s], settings, master=k == 0)
        streams: dict[str, _PipelineStream] = {}
        try:
            for s in serials:
                cfg = rs.config()
                cfg.enable_device(s)
                w, h, f = settings.width, settings.height, settings.fps
                cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, f)
                cfg.enable_stream(rs.stream.color, w, h, rs.format.rgb8, f)
                if record_to is not None:
                    partial = Path(record_to) / f".{s}.partial.db3"
                    self._recordings[partial] = Path(record_to) / f"{s}.db3"
                    cfg.enable_record_to_file(str(partial))
                streams[s] = _PipelineStream(cfg, f"camera {s}")
        except BaseException:
            for st in streams.values():
                st.close()
            raise
        cams = {s: st.info for s, st in streams.items()}
        super().__init__(cams, settings.fps, settings.tolerance_s)
        self._streams = dict(streams)

    def close(self) -> None:
        """Stop the cameras (the SDK finalises each recording) and give each its name."""
        super().close()
        for partial, final in self._recordings.items():
            if partial.exists():
                partial.replace(final)
        self._recordings.clear()


def _configure_sensors(dev: Any, settings: StreamSettings, master: bool) -> None:
    depth = dev.first_depth_sensor()
    for sensor in dev.query_sensors():
        if sensor.supports(rs.option.global_time_enabled):
            sensor.set_option(rs.option.global_time_enabled, 1)  # device_ts on the host clock
    if settings.sync and depth.supports(rs.option.inter_cam_sync_mode):
        depth.set_option(rs.option.inter_cam_sync_mode, 1 if master else 2)
    if settings.exposure_us is not None:
        colour = dev.first_color_sensor()
        colour.set_option(rs.option.enable_auto_exposure, 0)
        colour.set_option(rs.option.exposure, float(settings.exposure_us))


RECORDING_SUFFIXES = (".db3", ".bag")


def find_recordings(folder: Path) -> dict[str, Path]:
    """``{serial: path}`` of ``folder/<serial>.db3`` (or ``.bag``), sorted by serial."""
    folder = Path(folder)
    if not folder.is_dir():
        raise MoreError(f"{folder}: no such recordings folder")
    found = sorted(
        p
        for p in folder.iterdir()
        # (not a crash's hidden .<serial>.partial.db3)
        if p.suffix in RECORDING_SUFFIXES and p.is_file() and not p.name.startswith(".")
    )
    if not found:
        raise MoreError(f"{folder}: no <serial>.db3 or <serial>.bag recordings in it")
    out: dict[str, Path] = {}
    for p in found:
        if p.stem in out:
            raise MoreError(f"{folder}: camera {p.stem} has two recordings ({out[p.stem].name}, "
                            f"{p.name}); keep one")  # fmt: skip
        out[p.stem] = p
    return out


class PlaybackSource(_MatchedSource):
    """The SDK's recordings of a rig, one file per camera, read as fast as they decode."""

    def __init__(self, folder: Path, match_tolerance_s: float | None = None) -> None:
        files = find_recordings(folder)
        streams: dict[str, _PlaybackStream] = {}
        try:
            for s, path in files.items():
                streams[s] = _PlaybackStream(path)
        except BaseException:
            for st in streams.values():
                st.close()
            raise
        fps = next(iter(streams.values())).fps
        # Whether the cameras were synced is not in their recordings: a period holds both.
        tol = match_tolerance_s or match_tolerance(fps, synced=False)
        super().__init__({s: st.info for s, st in streams.items()}, fps, tol)
        self._streams = dict(streams)
        self._playback = streams

    def next(self) -> FrameSet:
        """As the base, and notes per camera how many frames came out before the first one.

        The SDK numbers a stream's frames from 0 when it starts (a software device's and
        a camera's alike), so a first delivered frame number n > 0 means n frames were
        lost at the start of the playback.
        """
        fs = super().next()
        for s, f in fs.frames.items():
            if s not in self.stats.lost_at_start:
                self.stats.lost_at_start[s] = max(0, f.frame_number)
        for s, st in self._playback.items():
            if st.unpaired:
                self.stats.unpaired[s] = st.unpaired
        return fs


# --- the virtual rig: software devices fed by a renderer -------------------------------------

Render = Callable[[int], Mapping[str, tuple[np.ndarray, np.ndarray]]]
"""``render(index) -> {serial: (colour (H, W, 3) uint8 RGB, depth (H, W) uint16)}``; a
serial absent from the result delivers nothing for that index; an empty result ends."""


def _intrinsics(cam: CameraInfo) -> Any:
    i = rs.intrinsics()
    i.width, i.height = cam.width, cam.height
    i.fx, i.fy, i.ppx, i.ppy = (float(cam.K[0, 0]), float(cam.K[1, 1]), float(cam.K[0, 2]),
                                float(cam.K[1, 2]))  # fmt: skip
    i.model = _DIST_TO_RS[cam.dist_model]
    i.coeffs = [float(c) for c in cam.dist]
    return i


class VirtualDevice:
    """One ``rs.software_device``: a colour and a depth sensor with the camera's model.

    Depth is given already aligned (the renderer's depth shares the colour camera),
    so both streams carry the colour intrinsics and an identity extrinsic; ``rs.align``
    then runs on them as on a real camera. Frames go to ``sink`` (an ``rs.syncer`` or
    a callback) and, with ``record_to``, into an SDK recording.
    """

    def __init__(
        self, serial: str, cam: CameraInfo, fps: int, sink: Any, record_to: Path | None = None
    ) -> None:
        if cam.dist_model not in _DIST_TO_RS:
            raise MoreError(f"camera {serial}: distortion {cam.dist_model!r} has no SDK model")
        self.serial, self.cam, self.fps = serial, cam, fps
        self.dev = rs.software_device()
        self.dev.register_info(rs.camera_info.serial_number, serial)
        self.dev.register_info(rs.camera_info.name, "more virtual D455")
        self.depth_sensor = self.dev.add_sensor("Stereo Module")
        self.colour_sensor = self.dev.add_sensor("RGB Camera")
        self.depth_sensor.add_read_only_option(rs.option.depth_units, cam.depth_scale)
        self.depth_profile = self._stream(self.depth_sensor, rs.stream.depth, rs.format.z16, 2, 0)
        self.colour_profile = self._stream(
            self.colour_sensor, rs.stream.color, rs.format.rgb8, 3, 1
        )
        ident = rs.extrinsics()
        ident.rotation, ident.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
        self.depth_profile.register_extrinsics_to(self.colour_profile, ident)
        self.recorder = rs.recorder(str(record_to), self.dev) if record_to is not None else None
        self.depth_sensor.open(self.depth_profile)
        self.colour_sensor.open(self.colour_profile)
        self.depth_sensor.start(sink)
        self.colour_sensor.start(sink)
        self._open = True

    def _stream(self, sensor: Any, kind: Any, fmt: Any, bpp: int, uid: int) -> Any:
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.fmt, vs.bpp = kind, 0, uid, fmt, bpp
        vs.width, vs.height, vs.fps = self.cam.width, self.cam.height, self.fps
        vs.intrinsics = _intrinsics(self.cam)
        if kind == rs.stream.depth and self.cam.dist_model == "inverse_brown_conrady":
            # rs.align projects into an inverse-Brown-Conrady colour image with the forward
            # polynomial, and deprojects a Brown-Conrady depth image with its inverse: so
            # the depth stream (already in the colour image's geometry) is declared
            # brown_conrady with the same coefficients, and align's round trip is the
            # identity up to the SDK's tangential approximation (~0.02 px).
            vs.intrinsics.model = rs.distortion.brown_conrady
        return sensor.add_video_stream(vs).as_video_stream_profile()

    def feed(
        self,
        n: int,
        colour: np.ndarray,
        depth: np.ndarray | None,
        device_ms: float,
        host_ts: float,
    ) -> None:
        """Frame number ``n`` with timestamp ``device_ms`` (ms) and arrival ``host_ts`` (s);
        ``depth`` None sends the colour frame alone (a camera whose depth stream died)."""
        cam = self.cam
        colour = np.ascontiguousarray(colour)
        if colour.shape != (cam.height, cam.width, 3) or colour.dtype != np.uint8:
            raise MoreError(f"camera {self.serial}: colour must be uint8 ({cam.height}, "
                            f"{cam.width}, 3), got {colour.dtype} {colour.shape}")  # fmt: skip
        sends = [(self.colour_sensor, self.colour_profile, colour, 3)]
        if depth is not None:
            depth = np.ascontiguousarray(depth)
            if depth.shape != (cam.height, cam.width) or depth.dtype != np.uint16:
                raise MoreError(f"camera {self.serial}: depth must be uint16 ({cam.height}, "
                                f"{cam.width}), got {depth.dtype} {depth.shape}")  # fmt: skip
            sends.append((self.depth_sensor, self.depth_profile, depth, 2))
        toa = rs.frame_metadata_value.time_of_arrival
        for sensor, profile, img, bpp in sends:
            sensor.set_metadata(toa, round(host_ts * 1000))
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride = img, bpp, cam.width * bpp
            f.timestamp, f.frame_number, f.profile = device_ms, n, profile
            f.domain = rs.timestamp_domain.hardware_clock
            if bpp == 2:
                f.depth_units = cam.depth_scale
            sensor.on_video_frame(f)

    def close(self) -> None:
        """Stop the sensors and drop every SDK reference, which finalises a recording."""
        if not self._open:
            return
        self._open = False
        for sensor in (self.colour_sensor, self.depth_sensor):
            sensor.stop()
            sensor.close()
        del self.recorder, self.colour_sensor, self.depth_sensor
        del self.colour_profile, self.depth_profile, self.dev


class _VirtualStream:
    def __init__(self, serial: str, cam: CameraInfo, fps: int, offset_s: float) -> None:
        self.syncer = rs.syncer()
        self.device = VirtualDevice(serial, cam, fps, self.syncer)
        self.align = _Aligner(0.5 / fps)
        self.fps, self.offset_s = fps, offset_s
        self.pending: CameraFrame | None = None
        self.ended = False

    def device_ms(self, n: int) -> float:
        return n * 1000.0 / self.fps + self.offset_s * 1000.0

    def push(self, n: int, colour: np.ndarray, depth: np.ndarray, host_ts: float) -> None:
        self.device.feed(n, colour, depth, self.device_ms(n), host_ts)
        got = None
        while True:
            ok, frames = self.syncer.try_wait_for_frames(200 if got is None else 0)
            if not ok:
                break
            got = self.align(frames) or got
        self.pending = got

    def poll(self) -> CameraFrame | None:
        got, self.pending = self.pending, None
        return got

    def close(self) -> None:
        self.device.close()


class VirtualSource(_MatchedSource):
    """A virtual rig: one software device per camera, fed by ``render``.

    Frame i of the renderer goes out as SDK frame number i + 1 (frame 0 primes each
    device's syncer, which emits its first frame alone), at device time
    ``(i + 1) / fps + k * VIRTUAL_OFFSET_S`` for the k-th camera, and host time of
    arrival now. ``frames`` bounds the source (None: until ``render`` returns nothing).
    """

    def __init__(
        self,
        cameras: Mapping[str, CameraInfo],
        render: Render,
        fps: int = 30,
        frames: int | None = None,
        phases_s: Mapping[str, float] | None = None,
        tolerance_s: float | None = None,
    ) -> None:
        """``phases_s``: each camera's device-time offset (default ``k * VIRTUAL_OFFSET_S``,
        as hardware-synced cameras); offsets spread over a period are free-running
        cameras, matched by default as :func:`match_tolerance` matches those."""
        if not cameras:
            raise MoreError("a virtual rig needs at least one camera")
        if fps not in FPS_CHOICES:
            raise MoreError(f"fps {fps} is not one of {', '.join(map(str, FPS_CHOICES))}")
        phases = {s: k * VIRTUAL_OFFSET_S for k, s in enumerate(cameras)}
        phases.update(phases_s or {})
        synced = max(phases.values()) - min(phases.values()) < 0.25 / fps
        super().__init__(dict(cameras), fps, tolerance_s or match_tolerance(fps, synced))
        self.render, self.limit, self.i = render, frames, 0
        self._virtual: dict[str, _VirtualStream] = {}
        try:
            for s, cam in self._cameras.items():
                self._virtual[s] = _VirtualStream(s, cam, fps, phases[s])
        except BaseException:
            for v in self._virtual.values():
                v.close()
            raise
        self._streams = dict(self._virtual)
        self._primed: set[str] = set()

    def next(self) -> FrameSet:
        if self.limit is not None and self.i >= self.limit:
            raise StopIteration
        views = dict(self.render(self.i))
        if not views:
            raise StopIteration
        host = time.time()
        for s, (colour, depth) in views.items():
            if s not in self._virtual:
                raise MoreError(f"the renderer gave camera {s}, which is not in the rig")
            v = self._virtual[s]
            if s not in self._primed:
                v.push(0, colour, depth, host)
                self._primed.add(s)
            v.push(self.i + 1, colour, depth, host)
        self.i += 1
        return super().next()


def capture_renderer(folder: Path) -> tuple[dict[str, CameraInfo], Render, int]:
    """A capture folder as a renderer: ``(cameras, render, frame count)``."""
    cap = open_capture(folder, check_images=False)
    frames = cap.frames

    def render(i: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        if i >= len(frames):
            return {}
        rec = frames[i]
        return {s: (cap.color(s, rec.index), cap.depth(s, rec.index)) for s in rec.cameras}

    return cap.cameras, render, len(frames)


def virtual_offsets(serials: list[str]) -> dict[str, float]:
    """The constant device-clock offset (s) of each camera of a virtual rig, in rig order."""
    return {s: k * VIRTUAL_OFFSET_S for k, s in enumerate(serials)}


def check_virtual(capture: Path, fps: int) -> Capture:
    """The capture to record virtually, refused unless its timestamps run at ``fps``."""
    if fps not in FPS_CHOICES:
        raise MoreError(f"--fps {fps} is not one of {', '.join(map(str, FPS_CHOICES))}")
    cap = open_capture(capture, check_images=False)
    stamps = [f.cameras[s]["device_ts"] for f in cap.frames for s in list(f.cameras)[:1]]
    if len(stamps) > 1:
        # The SDK pairs colour and depth only when timestamps agree with the frame rate.
        period = float(np.median(np.diff(stamps)))
        if abs(period * fps - 1.0) > 0.1:
            raise MoreError(
                f"{capture}: frames are {period:.4f} s apart, but --fps {fps} needs "
                f"{1 / fps:.4f} s; pass the capture's frame rate"
            )
    return cap


def record_virtual(
    capture: Path, out: Path, fps: int = 30, progress: Callable[[int], None] | None = None
) -> dict[str, Path]:
    """Turn a capture folder into one SDK recording per camera, ``out/<serial>.db3``.

    Each camera's frames keep their capture frame index as the SDK frame number, its
    device timestamp (plus the camera's :func:`virtual_offsets`) and host timestamp.
    Recordings are written under a temporary name and renamed once finalised, so a
    crash leaves no half recording under a real name.
    """
    cap = check_virtual(capture, fps)
    offsets = virtual_offsets(cap.serials)
    out = Path(out)
    paths = {s: out / f"{s}.db3" for s in cap.serials}
    done = [s for s, p in paths.items() if p.is_file()]
    if done:
        raise MoreError(
            f"{out} already holds a recording of camera {done[0]}; choose another --out"
        )
    tmp = {s: out / f".{s}.partial.db3" for s in cap.serials}
    for p in tmp.values():
        p.unlink(missing_ok=True)
    devices: dict[str, VirtualDevice] = {}
    sinks: dict[str, Any] = {}
    try:
        for s, cam in cap.cameras.items():
            sinks[s] = rs.syncer()
            devices[s] = VirtualDevice(s, cam, fps, sinks[s], record_to=tmp[s])
        for rec in cap.frames:
            for s, stamp in rec.cameras.items():
                ms = (float(stamp["device_ts"]) + offsets[s]) * 1000.0
                devices[s].feed(rec.index, cap.color(s, rec.index), cap.depth(s, rec.index), ms,
                                float(stamp["host_ts"]))  # fmt: skip
                while sinks[s].try_wait_for_frames(0)[0]:
                    pass  # keep the syncer's queue short; the recorder holds the frames
            if progress is not None:
                progress(rec.index)
    finally:
        for d in devices.values():
            d.close()
        devices.clear()
        sinks.clear()
    for s in cap.serials:
        tmp[s].replace(paths[s])
    return paths

"""The capture pipeline on the RealSense SDK itself: software devices, recordings, playback.

No mock of pyrealsense2: every test runs the SDK (software devices, rs.recorder,
rs.pipeline playback, rs.syncer, rs.align). Images are small analytic ones so these
run in a few seconds; the rendered-rig checks are in test_rendered.py (slow).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pyrealsense2 as rs
import pytest

from more.core.capture import CameraInfo, CaptureWriter, open_capture, read_frames
from more.core.errors import MoreError
from more.real.realsense import (
    CameraFrame,
    CameraLost,
    FrameSet,
    PlaybackSource,
    Render,
    StreamSettings,
    VirtualDevice,
    VirtualSource,
    _Aligner,
    _MatchedSource,
    check_usb,
    list_devices,
    virtual_offsets,
    wait_complete,
)
from more.real.record import RecordConfig, record_from
from more.tools.cli import main

W, H = 160, 120
CAM = CameraInfo(
    W, H, np.array([[140.0, 0, 79.3], [0, 139.0, 60.8], [0, 0, 1]]), "inverse_brown_conrady",
    np.array([-0.055, 0.065, -0.0005, 0.0007, -0.02]),
)  # fmt: skip


def _images(i: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Frame i of camera k: random colour, a smooth depth ramp with a raised box (edges)."""
    rng = np.random.default_rng([i, k])
    colour = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    v, u = np.mgrid[0:H, 0:W]
    depth = (600 + 2 * u + v + 10 * k).astype(np.uint16)
    depth[40:80, 50 + i : 110 + i] -= 120
    depth[:3, :5] = 0  # a hole
    return colour, depth


def _capture(root: Path, serials: list[str], frames: int) -> Path:
    w = CaptureWriter(root, {s: CAM for s in serials})
    for i in range(frames):
        imgs = {s: _images(i, k) for k, s in enumerate(serials)}
        w.write_frame(
            i, {s: c for s, (c, _) in imgs.items()}, {s: d for s, (_, d) in imgs.items()},
            stamps={s: (i / 30.0, 1000.0 + i / 30.0 + 0.004) for s in serials},
        )  # fmt: skip
    return root


ALIGN_HOLES_MAX = 0.06
"""rs.align (2.59) leaves this much of an image without depth even between identical
intrinsics (measured: 3.9-4.8 % on these 160x120 images, about 2 % at 848x480)."""


def _check_depth(aligned: np.ndarray, source: np.ndarray) -> None:
    """Depth through rs.align: within one unit on >= 99 % of the pixels it fills."""
    d, d0 = aligned.astype(int), source.astype(int)
    filled = (d > 0) & (d0 > 0)
    assert np.mean((d0 > 0) & (d == 0)) <= ALIGN_HOLES_MAX
    assert np.mean(np.abs(d - d0)[filled] <= 1) >= 0.99
    assert not np.any((d0 == 0) & (d > 0) & (np.abs(d - d0) > 1) & ~_near(d0 > 0))


def _near(valid: np.ndarray) -> np.ndarray:
    """Pixels next to a valid source pixel (align may spread depth one pixel into a hole)."""
    import cv2

    return cv2.dilate(valid.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("more: error:") and "\n" not in err and "Traceback" not in err, err
    return err


def test_virtual_recordings_play_back_through_the_pipeline(tmp_path: Path) -> None:
    serials = ["111", "222", "333"]
    cap0 = open_capture(_capture(tmp_path / "render", serials, 6))
    assert main(["real", "record", "--virtual", str(cap0.root), "--out", str(tmp_path / "rec"),
                 "--no-progress"]) == 0  # fmt: skip
    assert sorted(p.name for p in (tmp_path / "rec").glob("*.db3")) == [f"{s}.db3" for s in serials]
    out = tmp_path / "cap"
    assert main(["real", "record", "--playback", str(tmp_path / "rec"), "--out", str(out),
                 "--no-progress"]) == 0  # fmt: skip
    cap = open_capture(out)
    offsets = virtual_offsets(serials)
    seen: dict[str, list[int]] = {s: [] for s in serials}
    for rec in cap.frames:
        for s, stamp in rec.cameras.items():
            # The render frame this is, from its device timestamp (the camera's offset off).
            i = round((stamp["device_ts"] - offsets[s]) * 30.0)
            seen[s].append(i)
            assert stamp["device_ts"] == pytest.approx(i / 30.0 + offsets[s], abs=1e-6)
            assert stamp["host_ts"] == pytest.approx(cap0.frames[i].cameras[s]["host_ts"], abs=6e-4)
            assert np.array_equal(cap.color(s, rec.index), cap0.color(s, i))
            _check_depth(cap.depth(s, rec.index), cap0.depth(s, i))
    for s in serials:
        assert seen[s] == list(range(6)), seen  # every frame, in order, none lost
        got = cap.cameras[s]
        assert got.dist_model == CAM.dist_model and got.depth_scale == CAM.depth_scale
        np.testing.assert_allclose(got.K, CAM.K, rtol=1e-6)
        np.testing.assert_allclose(got.dist, CAM.dist, rtol=1e-6)


def _foreign_recording(
    path: Path, frames: int, skip_depth: int = -1, first: int = 0, phase_ms: float = 0.0,
    jitter_ms: float = 0.0, drop: int = -1,
) -> list[np.ndarray]:  # fmt: skip
    """A recording written with the SDK alone (a plain software device, no project code):
    frames ``first .. first + frames - 1`` at ``n / 30 s + phase_ms``, each odd one
    ``jitter_ms`` late and each even one as early; frame ``drop`` never sent."""
    dev = rs.software_device()
    dev.register_info(rs.camera_info.serial_number, path.stem)
    depth_sensor, colour_sensor = dev.add_sensor("Depth"), dev.add_sensor("Color")
    intr = rs.intrinsics()
    intr.width, intr.height, intr.fx, intr.fy, intr.ppx, intr.ppy = W, H, 150.0, 150.0, 80.0, 60.0
    intr.model, intr.coeffs = rs.distortion.brown_conrady, [0.0] * 5
    profiles = []
    streams = ((depth_sensor, rs.stream.depth, rs.format.z16, 2, 0),
               (colour_sensor, rs.stream.color, rs.format.rgb8, 3, 1))  # fmt: skip
    for sensor, kind, fmt, bpp, uid in streams:
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height = kind, 0, uid, W, H
        vs.fps, vs.bpp, vs.fmt, vs.intrinsics = 30, bpp, fmt, intr
        profiles.append(sensor.add_video_stream(vs).as_video_stream_profile())
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    recorder = rs.recorder(str(path), dev)
    sync = rs.syncer()
    colours = []
    for sensor, p in zip((depth_sensor, colour_sensor), profiles, strict=True):
        sensor.open(p)
        sensor.start(sync)
    for n in range(first, first + frames):
        colour, depth = _images(n, 7)
        if n == drop:
            continue
        colours.append(colour)
        for sensor, p, img, bpp in ((depth_sensor, profiles[0], depth, 2),
                                    (colour_sensor, profiles[1], colour, 3)):  # fmt: skip
            if bpp == 2 and n == skip_depth:
                continue  # a depth frame the camera dropped
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride, f.profile = img, bpp, W * bpp, p
            f.timestamp = n * 1000.0 / 30 + phase_ms + (jitter_ms if n % 2 else -jitter_ms)
            f.frame_number = n
            f.domain = rs.timestamp_domain.hardware_clock
            sensor.on_video_frame(f)
        while sync.try_wait_for_frames(50)[0]:
            pass
    for sensor in (depth_sensor, colour_sensor):
        sensor.stop()
        sensor.close()
    del recorder, depth_sensor, colour_sensor, profiles, sync, dev
    return colours


def test_playback_reads_a_recording_this_project_did_not_write(tmp_path: Path) -> None:
    (tmp_path / "rec").mkdir()
    colours = _foreign_recording(tmp_path / "rec" / "F1.db3", 8)
    # A live recording a crash left under its temporary name is no camera of the rig.
    (tmp_path / "rec" / ".F9.partial.db3").write_bytes(b"half a rosbag")
    with PlaybackSource(tmp_path / "rec") as src:
        assert list(src.cameras) == ["F1"] and src.cameras["F1"].dist_model == "brown_conrady"
        sets = list(src)
    numbers = [fs.frames["F1"].frame_number for fs in sets]
    assert src.stats.lost_at_start["F1"] == 0 and numbers == list(range(8)), numbers
    for fs, n in zip(sets, numbers, strict=True):
        assert np.array_equal(fs.frames["F1"].colour, colours[n])
        assert fs.frames["F1"].device_ts == pytest.approx(n / 30.0, abs=1e-6)
    # A depth frame missing from the recording: its colour frame is left out and counted,
    # and no colour frame is paired with another moment's depth.
    (tmp_path / "gap").mkdir()
    colours = _foreign_recording(tmp_path / "gap" / "F2.db3", 8, skip_depth=3)
    with PlaybackSource(tmp_path / "gap") as src:
        sets = list(src)
    assert [fs.frames["F2"].frame_number for fs in sets] == [0, 1, 2, 4, 5, 6, 7]
    assert src.stats.unpaired == {"F2": 1}
    for fs in sets:
        n = fs.frames["F2"].frame_number
        assert np.array_equal(fs.frames["F2"].colour, colours[n])
        _check_depth(fs.frames["F2"].depth, _images(n, 7)[1])


def _render_fn(serials: list[str], stop: dict[str, int]) -> Render:
    def render(i: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return {s: _images(i, k) for k, s in enumerate(serials) if i < stop.get(s, 10**9)}

    return render


def _align_coincident() -> tuple[np.ndarray, np.ndarray]:
    """One pinhole software device whose depth and colour grids coincide exactly, through
    rs.syncer and rs.align; returns (aligned depth, the depth fed)."""
    w, h = 96, 64
    v, u = np.mgrid[0:h, 0:w]
    depth = (700 + 3 * u + v).astype(np.uint16)  # a tilted plane: 3 units per pixel
    dev = rs.software_device()
    sensors = dev.add_sensor("Depth"), dev.add_sensor("Colour")
    profiles = []
    streams = ((sensors[0], rs.stream.depth, rs.format.z16, 2, 0),
               (sensors[1], rs.stream.color, rs.format.rgb8, 3, 1))  # fmt: skip
    for sensor, kind, fmt, bpp, uid in streams:
        i = rs.intrinsics()
        i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = w, h, 80.0, 80.0, 47.5, 31.5
        i.model, i.coeffs = rs.distortion.none, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.fmt, vs.bpp = kind, 0, uid, fmt, bpp
        vs.width, vs.height, vs.fps, vs.intrinsics = w, h, 30, i
        profiles.append(sensor.add_video_stream(vs).as_video_stream_profile())
    sensors[0].add_read_only_option(rs.option.depth_units, 0.001)
    ident = rs.extrinsics()
    ident.rotation, ident.translation = [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], [0.0, 0.0, 0.0]
    profiles[0].register_extrinsics_to(profiles[1], ident)
    sync, align = rs.syncer(), rs.align(rs.stream.color)
    for sensor, profile in zip(sensors, profiles, strict=True):
        sensor.open(profile)
        sensor.start(sync)
    colour = np.zeros((h, w, 3), np.uint8)
    out = None
    for n in range(3):  # the syncer emits its first frame alone
        for sensor, profile, img, bpp in ((sensors[1], profiles[1], colour, 3),
                                          (sensors[0], profiles[0], depth, 2)):  # fmt: skip
            f = rs.software_video_frame()
            f.pixels, f.bpp, f.stride, f.profile = img, bpp, w * bpp, profile
            f.timestamp, f.frame_number = n * 1000.0 / 30, n
            f.domain = rs.timestamp_domain.hardware_clock
            if bpp == 2:
                f.depth_units = 0.001
            sensor.on_video_frame(f)
        ok, frames = sync.try_wait_for_frames(500)
        if ok and frames.get_depth_frame() and frames.get_color_frame():
            out = np.asanyarray(align.process(frames).get_depth_frame().get_data()).copy()
    for sensor in sensors:
        sensor.stop()
        sensor.close()
    assert out is not None, "the syncer paired no colour and depth frames"
    return out, depth


def test_sdk_align_between_coincident_grids_leaves_tie_holes() -> None:
    """Why the round trip's depth bound counts filled pixels: the SDK's align, not our code.

    rs.align splats each depth pixel over the colour pixels its corners round to. On
    exactly coincident grids (the virtual rig, whose depth is already aligned) the corners
    fall on rounding ties, so some whole rows and columns get no depth, while the rest is
    copied. Declaring the depth grid a fraction of a pixel off removed the holes for some
    intrinsics and shifted every pixel by one for others (measured), so the virtual rig
    keeps the grids coincident. If a later SDK fills these holes, this test fails and
    ALIGN_HOLES_MAX can go.
    """
    aligned, depth = _align_coincident()
    holes = aligned == 0
    assert 0.01 < holes.mean() <= ALIGN_HOLES_MAX
    assert np.mean(np.abs(aligned.astype(int) - depth)[~holes] <= 1) >= 0.99


def test_virtual_source_feeds_syncer_and_align(tmp_path: Path) -> None:
    serials = ["a1", "b2"]
    with VirtualSource({s: CAM for s in serials}, _render_fn(serials, {}), frames=4) as src:
        sets = list(src)
    assert [fs.index for fs in sets] == [0, 1, 2, 3] and all(not fs.missing for fs in sets)
    for fs in sets:
        for k, s in enumerate(serials):
            colour, depth = _images(fs.index, k)
            f = fs.frames[s]
            assert np.array_equal(f.colour, colour) and f.depth.dtype == np.uint16
            _check_depth(f.depth, depth)
        ts = [fs.frames[s].device_ts for s in serials]
        assert max(ts) - min(ts) < src.tolerance_s  # matched across cameras


def test_free_running_cameras_form_complete_sets() -> None:
    """Four cameras at 30 fps whose frames start at phases spread over a period (no sync
    cable): the default tolerance for them matches every set whole, one frame of each
    camera a set, never more than a period apart; half a period (the synced rigs'
    tolerance) leaves most sets incomplete."""
    from more.real.realsense import match_tolerance

    serials = ["a1", "b2", "c3", "d4"]
    phases = dict(zip(serials, (0.0, 0.009, 0.017, 0.026), strict=True))
    with VirtualSource({s: CAM for s in serials}, _render_fn(serials, {}), frames=24,
                       phases_s=phases) as src:  # fmt: skip
        assert src.tolerance_s == pytest.approx(match_tolerance(30, synced=False))
        sets = list(src)
    # (A software device delivers asynchronously: the last camera's second frame comes
    # after its set has formed and the next replaces it, one incomplete set, as a
    # camera's dropped frame gives.)
    assert len(sets) == 24 and sum(bool(fs.missing) for fs in sets) <= 1
    for fs in sets:
        if not fs.missing:
            ts = [fs.frames[s].device_ts for s in serials]  # seconds
            assert 0.025 < max(ts) - min(ts) < 1.0 / 30
    half = 0.5 / 30
    with VirtualSource({s: CAM for s in serials}, _render_fn(serials, {}), frames=24,
                       phases_s=phases, tolerance_s=half) as src:  # fmt: skip
        sets = list(src)
    assert sum(bool(fs.missing) for fs in sets) == len(sets)


def test_free_running_playback_pairs_each_frame_with_the_nearest(tmp_path: Path) -> None:
    """Camera b runs 1.5 ms ahead of camera a, and its recording starts a frame later: the
    earliest heads are a's frame 1 and b's frame 2, 31.8 ms apart, within the free-running
    tolerance. The matcher passes over a's frame 1 instead of pairing every frame with
    the other's of a period before, so every set spans 1.5 ms."""
    from more.real.realsense import match_tolerance

    _foreign_recording(tmp_path / "a.db3", 8, first=1)
    _foreign_recording(tmp_path / "b.db3", 8, first=2, phase_ms=-1.5)
    with PlaybackSource(tmp_path) as src:
        assert src.tolerance_s == pytest.approx(match_tolerance(30, synced=False))
        sets = list(src)
        skipped = dict(src.stats.skipped)
    both = [fs for fs in sets if not fs.missing]
    assert len(both) >= 6 and skipped["a"] >= 1
    for fs in both:
        span = abs(fs.frames["a"].device_ts - fs.frames["b"].device_ts)
        assert span == pytest.approx(0.0015, abs=2e-4), span


def test_tightening_leaves_half_a_period_and_a_dropped_frame_alone(tmp_path: Path) -> None:
    """Two cameras half a period apart, with 0.1 ms of jitter: either pairing spans half a
    period, and none is passed over. A camera that drops a frame: its partner comes out
    as an incomplete set, as a synced rig's would, and is not passed over either."""
    half = tmp_path / "half"
    half.mkdir()
    _foreign_recording(half / "a.db3", 12)
    _foreign_recording(half / "b.db3", 12, phase_ms=1000.0 / 60, jitter_ms=0.1)
    with PlaybackSource(half) as src:
        sets = list(src)
        assert sum(src.stats.skipped.values()) == 0
    assert len(sets) == 12 and all(not fs.missing for fs in sets)
    gap = tmp_path / "gap"
    gap.mkdir()
    _foreign_recording(gap / "a.db3", 8, drop=3)
    _foreign_recording(gap / "b.db3", 8)
    with PlaybackSource(gap) as src:
        sets = list(src)
        assert sum(src.stats.skipped.values()) == 0
    assert [fs.missing for fs in sets].count(("a",)) == 1 and len(sets) == 8


def test_unplugged_camera_stops_the_recording_and_keeps_the_folder(tmp_path: Path) -> None:
    serials = ["a1", "b2"]
    src = VirtualSource({s: CAM for s in serials}, _render_fn(serials, {"b2": 5}), frames=200)
    cfg = RecordConfig(out=tmp_path / "cap", virtual=tmp_path / "unused", progress=False)
    with (
        src,
        pytest.raises(MoreError, match=r"camera b2 stopped delivering frames after frame set 4"),
    ):
        record_from(src, cfg)
    cap = open_capture(tmp_path / "cap")
    assert [set(f.cameras) for f in cap.frames[:5]] == [set(serials)] * 5
    assert all(set(f.cameras) == {"a1"} for f in cap.frames[5:]) and len(cap.frames) > 5
    assert src.stats.missing["b2"] == len(cap.frames) - 5  # counted, not dropped in silence


def test_ctrl_c_keeps_a_valid_folder_with_the_arm_pose_per_frame(tmp_path: Path) -> None:
    serials = ["a1", "b2"]
    inner = _render_fn(serials, {})

    def render(i: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        if i == 4:
            raise KeyboardInterrupt
        return inner(i)

    def flange(fs: FrameSet) -> np.ndarray:
        T = np.eye(4)
        T[0, 3] = 0.01 * fs.index
        return T

    cfg = RecordConfig(out=tmp_path / "cap", virtual=tmp_path / "unused", progress=False)
    with VirtualSource({s: CAM for s in serials}, render, frames=10) as src:
        res = record_from(src, cfg, flange)
    assert res.stopped == "interrupted" and res.sets == 4
    cap = open_capture(tmp_path / "cap")
    assert [f.index for f in cap.frames] == [0, 1, 2, 3]
    assert [f.T_base_flange[0, 3] for f in cap.frames] == pytest.approx([0, 0.01, 0.02, 0.03])


def test_rerun_refuses_and_resume_appends(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _capture(tmp_path / "render", ["c1"], 3)
    rec, out = tmp_path / "rec", tmp_path / "cap"
    assert main(["real", "record", "--virtual", str(tmp_path / "render"), "--out", str(rec),
                 "--no-progress"]) == 0  # fmt: skip
    argv = ["real", "record", "--playback", str(rec), "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    n = len(read_frames(out))
    capsys.readouterr()
    assert main(argv) == 2
    assert "pass --resume" in _one_line(capsys)
    assert len(read_frames(out)) == n
    assert main([*argv, "--resume"]) == 0
    frames = read_frames(out)
    assert len(frames) == 2 * n and [f.index for f in frames] == list(range(2 * n))


def test_bad_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert list_devices() == []  # no camera on a test machine
    assert main(["real", "list"]) == 0
    assert "no RealSense device found" in capsys.readouterr().out
    # A serial that is not connected.
    assert main(["real", "record", "--serials", "123456", "--out", str(tmp_path / "x")]) == 2
    assert "camera 123456 is not connected (connected: none)" in _one_line(capsys)
    assert main(["real", "record", "--serials", "123456", "--out", str(tmp_path / "x"),
                 "--keep-recording"]) == 2  # fmt: skip
    assert "camera 123456 is not connected" in _one_line(capsys)
    assert not (tmp_path / "x").exists()
    # A recording that this SDK version cannot read.
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "S9.db3").write_bytes(b"#ROSBAG V2.0\n" + bytes(200))
    assert main(["real", "record", "--playback", str(tmp_path / "bad"), "--out",
                 str(tmp_path / "y")]) == 2  # fmt: skip
    assert f"pyrealsense2 {rs.__version__} cannot open it" in _one_line(capsys)
    assert not (tmp_path / "y").exists()
    _capture(tmp_path / "render0", ["c0"], 3)
    # USB 2 where the settings need USB 3.
    with pytest.raises(MoreError, match=r"camera 77 is on a USB 2\.1 link.*needs USB 3"):
        check_usb("77", "2.1", StreamSettings(1280, 720, 30))
    check_usb("77", "2.1", StreamSettings(848, 480, 15))
    check_usb("77", "3.2", StreamSettings(1280, 720, 30))
    # A virtual recording at a frame rate its capture's timestamps do not have.
    assert main(["real", "record", "--virtual", str(tmp_path / "render0"), "--out",
                 str(tmp_path / "r15"), "--fps", "15"]) == 2  # fmt: skip
    assert "frames are 0.0333 s apart, but --fps 15 needs 0.0667 s" in _one_line(capsys)
    assert not (tmp_path / "r15").exists()
    # A capture is not a recordings folder, and the other way round.
    _capture(tmp_path / "render", ["c1"], 2)
    assert main(["real", "record", "--playback", str(tmp_path / "render"), "--out",
                 str(tmp_path / "z")]) == 2  # fmt: skip
    assert "holds a camera capture" in _one_line(capsys)
    # A rig file whose serials do not match the capture.
    rig = tmp_path / "rig.json"
    rig.write_text(
        json.dumps({"cameras": {"other": {**CAM.to_json(), "T_world_cam": np.eye(4).tolist()}}})
    )
    for cmd in (
        ["segment", "--out", str(tmp_path / "render")],
        ["fuse", "--out", str(tmp_path / "c.h5")],
    ):
        assert main(["real", cmd[0], str(tmp_path / "render"), "--rig", str(rig), *cmd[1:]]) == 2
        assert "a rig file from another capture" in _one_line(capsys)


@pytest.mark.parametrize(
    "argv",
    [
        ["real", "list", "--bogus"],
        ["real", "record", "--out", "x"],  # no source
        ["real", "record", "--serials", "1", "--out", "x", "--size", "640x480"],
        ["real", "record", "--serials", "1", "--out", "x", "--fps", "25"],
        ["real", "record", "--serials", "1", "--out", "x", "--size", "1280x720", "--fps", "60"],
        ["real", "segment", "cap"],  # no --rig / --out
        ["real", "segment", "cap", "--rig", "r.json", "--out", "cap", "--segmenter", "magic"],
        ["real", "fuse", "cap", "--rig", "r.json"],
        ["real", "fuse", "cap", "--rig", "r.json", "--out", "clouds.txt"],
    ],
)
def test_bad_invocations(
    argv: list[str],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    _one_line(capsys)
    assert not any(tmp_path.iterdir())


class _SyncedStream:
    """A camera stream as the live one reads it (``wait_complete`` on the SDK's syncer),
    over a software device the test feeds."""

    def __init__(self, serial: str, timeout_s: float) -> None:
        self.syncer = rs.syncer()
        self.device = VirtualDevice(serial, CAM, 30, self.syncer)
        self.align = _Aligner(0.5 / 30)
        self.timeout_s = timeout_s
        self.ended = False

    def poll(self) -> CameraFrame | None:
        return wait_complete(self.syncer, self.align, self.timeout_s)

    def close(self) -> None:
        self.device.close()


def test_a_live_camera_sending_half_frame_sets_is_lost_within_its_timeout() -> None:
    """A camera whose depth stream died keeps sending colour alone: the live stream's wait
    gives up after its timeout (it used to take half-sets forever and hang the
    recording), and the source names the camera and its last frame set, as for an
    unplugged one; one that sends nothing at all is lost as well."""
    stream = _SyncedStream("h1", 0.6)
    src = _MatchedSource({"h1": CAM}, 30, 0.5 / 30)
    src._streams = {"h1": stream}
    stop = threading.Event()

    def camera() -> None:
        for n in range(1, 400):
            colour, depth = _images(n, 0)
            stream.device.feed(n, colour, depth if n <= 3 else None, n * 1000 / 30, time.time())
            if stop.wait(1 / 30 if n > 3 else 0.2):
                return

    feeder = threading.Thread(target=camera, daemon=True)
    feeder.start()
    try:
        sets = [src.next() for _ in range(2)]
        assert [fs.missing for fs in sets] == [(), ()]
        t0 = time.monotonic()
        with pytest.raises(CameraLost) as err:
            for _ in range(5):
                src.next()
        took = time.monotonic() - t0
    finally:
        stop.set()
        feeder.join(2.0)
        src.close()
    assert took < 0.6 + 0.5 + 0.5, took  # the timeout, the last good set's wait, slack
    text = str(err.value)
    assert text.startswith("camera h1 stopped delivering frames after frame set ")
    assert "none with both colour and depth" in text and "\n" not in text
    silent = _SyncedStream("h2", 0.3)
    try:
        t0 = time.monotonic()
        with pytest.raises(CameraLost, match="no frames for 300 ms"):
            silent.poll()
        assert time.monotonic() - t0 < 0.3 + 0.3
    finally:
        silent.close()


def test_keep_recording_on_a_fresh_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``more real record --keep-recording`` into a new folder records (its own recordings
    folder, made before the capture's first frame, used to get the folder refused as
    one that holds no capture). The connected cameras are software devices here: no
    camera is plugged into a CI machine."""
    import more.real.record as R

    class Rig(VirtualSource):
        def __init__(self, serials: list[str], settings: object, record_to: Path) -> None:
            assert record_to == tmp_path / "cap" / "recordings" and record_to.is_dir()
            super().__init__({s: CAM for s in serials}, _render_fn(serials, {}), frames=3)

    monkeypatch.setattr(R, "check_serials", lambda *a: None)
    monkeypatch.setattr(R, "LiveSource", Rig)
    cfg = RecordConfig(out=tmp_path / "cap", serials=("a1",), keep_recording=True, progress=False)
    res = R.record(cfg)
    assert res.sets == 3 and len(open_capture(tmp_path / "cap").frames) == 3

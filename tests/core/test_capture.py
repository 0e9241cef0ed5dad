"""The capture folder: round trip, resume, and every validation fault as one line."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from more.core.capture import (
    CAMERAS_NAME,
    CameraInfo,
    CaptureWriter,
    image_path,
    open_capture,
)
from more.core.errors import MoreError

K = np.array([[640.0, 0, 320], [0, 640.0, 240], [0, 0, 1]])


def _cams() -> dict[str, CameraInfo]:
    return {
        "cam_a": CameraInfo(64, 48, K / 10 + np.diag([0, 0, 0.9]), "inverse_brown_conrady",
                            np.array([-0.05, 0.06, 0.001, -0.0005, -0.02])),
        "cam_b": CameraInfo(64, 48, K / 10 + np.diag([0, 0, 0.9])),
    }  # fmt: skip


def _images(seed: int) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    color = {s: rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for s in ("cam_a", "cam_b")}
    depth = {s: rng.integers(0, 65535, (48, 64), dtype=np.uint16) for s in ("cam_a", "cam_b")}
    return color, depth


def _write(root: Path, frames: int = 3) -> None:
    w = CaptureWriter(root, _cams())
    for i in range(frames):
        color, depth = _images(i)
        if i == 2:  # cam_b misses frame 2
            color.pop("cam_b")
            depth.pop("cam_b")
        T = np.eye(4)
        T[0, 3] = 0.1 * i
        w.write_frame(i, color, depth, stamps={"cam_a": (1.0 + i, 2.0 + i)}, T_base_flange=T)


def test_round_trip(tmp_path: Path) -> None:
    _write(tmp_path / "cap")
    cap = open_capture(tmp_path / "cap")
    assert cap.serials == ["cam_a", "cam_b"]
    assert [f.index for f in cap.frames] == [0, 1, 2]
    assert set(cap.frames[2].cameras) == {"cam_a"} and not cap.has("cam_b", 2)
    color, depth = _images(1)
    assert np.array_equal(cap.color("cam_a", 1), color["cam_a"])  # RGB order survives
    assert np.array_equal(cap.depth("cam_b", 1), depth["cam_b"])
    assert cap.depth_m("cam_b", 1).dtype == np.float32
    assert cap.frames[1].cameras["cam_a"] == {"device_ts": 2.0, "host_ts": 3.0}
    assert cap.frames[2].T_base_flange is not None and cap.frames[2].T_base_flange[0, 3] == 0.2
    assert cap.cameras["cam_a"].dist_model == "inverse_brown_conrady"
    assert np.allclose(cap.cameras["cam_a"].dist, [-0.05, 0.06, 0.001, -0.0005, -0.02])


def test_writer_resumes_and_refuses_another_rig(tmp_path: Path) -> None:
    _write(tmp_path / "cap", frames=2)
    w = CaptureWriter(tmp_path / "cap", _cams())
    assert w.next_index == 2
    with pytest.raises(MoreError, match="already written"):
        w.write_frame(1, *_images(1))
    w.write_frame(2, *_images(2))
    assert len(open_capture(tmp_path / "cap").frames) == 3
    other = _cams()
    other["cam_b"] = CameraInfo(64, 48, K / 10 + np.diag([0, 0, 0.9]), depth_scale=0.0001)
    with pytest.raises(MoreError, match="other cameras"):
        CaptureWriter(tmp_path / "cap", other)
    with pytest.raises(MoreError, match="depth must be uint16"):
        color, depth = _images(3)
        depth["cam_a"] = depth["cam_a"].astype(np.float32)
        w.write_frame(3, color, depth)


def test_a_crash_mid_line_loses_that_frame_only(tmp_path: Path) -> None:
    """frames.jsonl is appended a line per frame, after the frame's images (the line
    commits it): a crash while appending leaves a torn last line, which is not a frame;
    resuming cuts it and writes that frame again, and every earlier line is untouched."""
    root = tmp_path / "cap"
    _write(root, frames=3)
    path = root / "frames.jsonl"
    before = path.read_bytes()
    w = CaptureWriter(root, _cams())
    w.write_frame(3, *_images(3))
    assert path.read_bytes().startswith(before)  # appended, not rewritten
    full = path.read_bytes()
    path.write_bytes(full[: len(before) + 7])  # the crash: 7 bytes of frame 3's line
    assert [f.index for f in open_capture(root).frames] == [0, 1, 2]
    w = CaptureWriter(root, _cams())
    assert w.next_index == 3 and path.read_bytes() == before
    w.write_frame(3, *_images(3))
    assert path.read_bytes() == full and len(open_capture(root).frames) == 4


def _fault(root: Path) -> str:
    with pytest.raises(MoreError) as err:
        open_capture(root)
    msg = str(err.value)
    assert "\n" not in msg
    return msg


def test_validator_faults(tmp_path: Path) -> None:
    base = tmp_path / "base"
    _write(base)

    def fresh(name: str) -> Path:
        dst = tmp_path / name
        shutil.copytree(base, dst)
        return dst

    root = fresh("no_folder")
    shutil.rmtree(root / "cam_b")
    assert "lists camera cam_b but it has no folder" in _fault(root)

    root = fresh("extra_folder")
    shutil.copytree(root / "cam_b", root / "cam_c")
    assert "camera folder cam_c is not in cameras.json" in _fault(root)

    root = fresh("sizes")
    d = cv2.imread(str(image_path(root, "cam_a", "depth", 1)), cv2.IMREAD_UNCHANGED)
    assert d is not None
    cv2.imwrite(str(image_path(root, "cam_a", "depth", 1)), d[:40, :60])
    assert "colour 64x48 and depth 60x40 sizes differ" in _fault(root)

    root = fresh("missing_image")
    image_path(root, "cam_a", "color", 0).unlink()
    assert "frame 0, camera cam_a: no color image" in _fault(root)

    root = fresh("bad_k")
    cams = json.loads((root / CAMERAS_NAME).read_text())
    cams["cam_a"]["K"] = [[0, 0, 1], [0, 1, 1], [0, 0, 1]]
    (root / CAMERAS_NAME).write_text(json.dumps(cams))
    assert "fx, fy > 0" in _fault(root)

    root = fresh("bad_frames")
    (root / "frames.jsonl").write_text('{"index": 0, "cameras": {}}\n{"index": 0, "cameras": {}}\n')
    assert "does not increase" in _fault(root)

    assert "not a capture folder" in _fault(tmp_path)


@pytest.mark.parametrize("serial", ["..", ".", "", "a/b", "../up", "a\\b", " cam"])
def test_serials_that_cannot_name_a_folder_are_refused(tmp_path: Path, serial: str) -> None:
    cams = _cams()
    with pytest.raises(MoreError, match="cannot name a folder"):
        CaptureWriter(tmp_path / "w", {serial: cams["cam_a"]})
    assert not (tmp_path / "w").exists()  # refused before anything is written
    root = tmp_path / "r"
    _write(root)
    raw = json.loads((root / CAMERAS_NAME).read_text())
    raw[serial] = raw.pop("cam_b")
    (root / CAMERAS_NAME).write_text(json.dumps(raw))
    assert "cannot name a folder" in _fault(root)
    assert not (tmp_path / "up").exists()


def test_bad_json_is_one_line(tmp_path: Path) -> None:
    root = tmp_path / "cap"
    _write(root)
    (root / CAMERAS_NAME).write_text('{"cam_a": ')
    assert "cameras.json" in _fault(root)
    _write(tmp_path / "gt")
    (tmp_path / "gt" / "ground_truth.json").write_text("[1,")
    with pytest.raises(MoreError, match=r"ground_truth\.json"):
        open_capture(tmp_path / "gt").ground_truth()


def test_a_flange_pose_that_is_not_rigid_is_refused(tmp_path: Path) -> None:
    """A hand-eye solve takes each frame's T_base_flange as given: a NaN or a scaled
    rotation in frames.jsonl is named, with its line, when the capture is read."""
    for bad in (np.full((4, 4), np.nan), np.diag([2.0, 1.0, 1.0, 1.0])):
        root = tmp_path / f"cap{len(list(tmp_path.iterdir()))}"
        w = CaptureWriter(root, _cams())
        w.write_frame(0, *_images(0), T_base_flange=np.eye(4))
        w.write_frame(1, *_images(1), T_base_flange=bad)
        with pytest.raises(MoreError, match=r"line 2: T_base_flange is not a finite rigid pose"):
            open_capture(root)

"""``more calib export``: the COLMAP model read back by pycolmap equals the rig file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from more.calib.export import ExportConfig, export_rig
from more.calib.poses import rt_to_T
from more.core.camera import project
from more.core.capture import CameraInfo
from more.core.io import write_json_atomic
from more.tools.cli import main

K = np.array([[640.0, 0, 638.2], [0, 641.5, 361.7], [0, 0, 1]])
MODELS = {
    "a": ("none", [0, 0, 0, 0, 0]),
    "b": ("brown_conrady", [-0.05, 0.02, 0.001, -0.0005, 0]),
    "c": ("brown_conrady", [-0.05, 0.02, 0.001, -0.0005, 0.004]),
    "d": ("inverse_brown_conrady", [-0.055, 0.065, 0.0007, 0.0009, -0.021]),
}


def _rig(path: Path, rng: np.random.Generator) -> dict[str, CameraInfo]:
    cams, out = {}, {}
    for s, (model, dist) in MODELS.items():
        cams[s] = CameraInfo(1280, 720, K, model, np.asarray(dist, float))
        T = rt_to_T(rng.normal(0, 0.5, 3), rng.normal(0, 1.0, 3))
        out[s] = {**cams[s].to_json(), "T_world_cam": T.tolist()}
    write_json_atomic(path, {"world": "board", "cameras": out})
    return cams


@pytest.mark.parametrize("reader", ["read_text", "read_binary"])
def test_export_reads_back_as_the_rig(tmp_path: Path, reader: str) -> None:
    cams = _rig(tmp_path / "rig.json", np.random.default_rng(0))
    fits = export_rig(ExportConfig(tmp_path / "rig.json", tmp_path / "model"))
    rec = pycolmap.Reconstruction()
    getattr(rec, reader)(tmp_path / "model")
    assert len(rec.images) == 4 and len(rec.frames) == 1 and len(rec.rigs) == 1
    rig = json.loads((tmp_path / "rig.json").read_text())
    rng = np.random.default_rng(1)
    for im in rec.images.values():
        s = im.name.removesuffix(".png")
        T_cam_world = np.linalg.inv(np.asarray(rig["cameras"][s]["T_world_cam"]))
        np.testing.assert_allclose(im.cam_from_world().matrix(), T_cam_world[:3], atol=1e-12)
        # COLMAP's pixels put the first pixel's centre at (0.5, 0.5), ours at (0, 0).
        pts = np.concatenate([rng.uniform(-0.5, 0.5, (200, 2)), np.ones((200, 1))], axis=1)
        theirs = im.camera.img_from_cam(pts)
        ours = project(cams[s], pts) + 0.5
        err = np.linalg.norm(theirs - ours, axis=1).max()
        assert err <= fits[s]["fit_error_px"] + 1e-6, (s, err, fits[s])
    assert {s: f["model"] for s, f in fits.items()} == {
        "a": "PINHOLE", "b": "OPENCV", "c": "OPENCV", "d": "OPENCV"
    }  # fmt: skip
    assert fits["a"]["fit_error_px"] == fits["b"]["fit_error_px"] == 0.0
    assert 0 < fits["c"]["fit_error_px"] < 2.0


def test_a_folder_holding_a_model_is_kept_unless_overwrite(tmp_path: Path) -> None:
    _rig(tmp_path / "rig.json", np.random.default_rng(0))
    model = tmp_path / "model"
    export_rig(ExportConfig(tmp_path / "rig.json", model))
    before = {f.name: f.read_bytes() for f in model.iterdir()}
    _rig(tmp_path / "rig.json", np.random.default_rng(5))  # another calibration
    args = ["calib", "export", str(tmp_path / "rig.json"), "--out", str(model)]
    assert main(args) == 2
    assert {f.name: f.read_bytes() for f in model.iterdir()} == before
    assert main([*args, "--overwrite"]) == 0
    after = {f.name: f.read_bytes() for f in model.iterdir()}
    assert after.keys() == before.keys() and after["images.bin"] != before["images.bin"]


def test_bad_rotations_are_refused_and_nothing_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _rig(tmp_path / "rig.json", np.random.default_rng(0))
    rig = json.loads((tmp_path / "rig.json").read_text())
    rig["cameras"]["b"]["T_world_cam"][0][0] = 1.5
    (tmp_path / "bent.json").write_text(json.dumps(rig))
    argv = ["calib", "export", str(tmp_path / "bent.json"), "--out", str(tmp_path / "m")]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("more: error:") and "camera b" in err and "not orthonormal" in err, err
    assert not (tmp_path / "m").exists()
    argv = ["calib", "export", str(tmp_path / "rig.json"), "--out", str(tmp_path / "m")]
    assert main(argv) == 0
    assert "d: OPENCV" in capsys.readouterr().out
    assert {p.name for p in (tmp_path / "m").iterdir()} >= {
        "cameras.txt", "images.txt", "points3D.txt", "cameras.bin", "images.bin", "points3D.bin"
    }  # fmt: skip


def _dots(cam: CameraInfo, pts: np.ndarray) -> np.ndarray:
    """An RGB image of Gaussian dots (sigma 1.5 px) where ``cam`` sees the points."""
    uv = project(cam, pts)
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    img = np.zeros((cam.height, cam.width))
    for x, y in uv:
        img += np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * 1.5**2))
    return np.repeat((255 * np.clip(img, 0, 1)).astype(np.uint8)[..., None], 3, axis=2)


def _centroid(img: np.ndarray, at: np.ndarray, r: int = 5) -> np.ndarray:
    x0, y0 = np.round(at).astype(int)
    win = img[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1, 0].astype(float)
    v, u = np.mgrid[y0 - r : y0 + r + 1, x0 - r : x0 + r + 1]
    return np.array([(win * u).sum(), (win * v).sum()]) / win.sum()


def test_undistorted_images_match_the_pinhole_model(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import cv2

    from more.core.capture import CaptureWriter

    # Small cameras of the four models; dots spread out to the image corners.
    small = K * np.array([[0.25], [0.25], [1]])
    cams = {s: CameraInfo(320, 180, small, m, np.asarray(d, float)) for s, (m, d) in MODELS.items()}
    x, y = np.meshgrid(np.linspace(-0.42, 0.42, 7), np.linspace(-0.24, 0.24, 5))
    pts = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1)
    w = CaptureWriter(tmp_path / "cap", cams)
    w.write_frame(0, {s: _dots(c, pts) for s, c in cams.items()},
                  {s: np.zeros((180, 320), np.uint16) for s in cams})  # fmt: skip
    rig = {s: {**c.to_json(), "T_world_cam": np.eye(4).tolist()} for s, c in cams.items()}
    write_json_atomic(tmp_path / "rig.json", {"world": "board", "cameras": rig})
    argv = ["calib", "export", str(tmp_path / "rig.json"), "--out", str(tmp_path / "m"),
            "--undistort", str(tmp_path / "cap")]  # fmt: skip
    assert main(argv) == 0
    assert "undistorted" in capsys.readouterr().out
    rec = pycolmap.Reconstruction()
    rec.read_binary(tmp_path / "m")
    moved = 0.0
    for im in rec.images.values():
        s = im.name.removesuffix(".png")
        assert im.camera.model.name == "PINHOLE"
        img = cv2.imread(str(tmp_path / "m/images" / im.name))
        assert img is not None and img.shape == (180, 320, 3)
        raw = _dots(cams[s], pts)
        for p in pts:
            want = im.camera.img_from_cam(p[None])[0] - 0.5  # COLMAP's pixels -> ours
            err = np.linalg.norm(_centroid(img, want) - want)
            assert err < 0.15, (s, p, err)
            moved = max(moved, float(np.linalg.norm(_centroid(raw, want) - want)))
    assert moved > 0.5  # the distorted images' dots are off the pinhole's by over 3x as much
    # A frame the capture lacks: one line, nothing written.
    argv[-1:] = [str(tmp_path / "cap"), "--frame", "3"]
    argv[4] = str(tmp_path / "m2")
    assert main(argv) == 2
    assert "has no frame 3" in capsys.readouterr().err and not (tmp_path / "m2").exists()


def test_the_opencv_fit_of_an_inverse_model_is_honest_and_no_worse_than_opencvs() -> None:
    """Camera d's inverse Brown-Conrady has no exact OPENCV form. OpenCV's own
    ``projectPoints`` with the exported coefficients gives the reported fit error over the
    image, and OpenCV's ``calibrateCamera`` of the same distortion (K held, six views of
    a plane) fits the image no better (measured: RMS 0.49 px against 1.22 px)."""
    import cv2

    from more.calib.export import opencv_fit
    from more.core.camera import pixel_rays

    model, dist = MODELS["d"]
    cam = CameraInfo(1280, 720, K, model, np.asarray(dist, float))
    coef, err = opencv_fit(cam)
    u, v = np.meshgrid(np.linspace(0, 1279, 40), np.linspace(0, 719, 40))
    rays = np.concatenate([pixel_rays(cam, np.stack([u.ravel(), v.ravel()], 1))[:, :2],
                           np.ones((1600, 1))], axis=1)  # fmt: skip
    want = project(cam, rays)

    def errors(d: np.ndarray) -> np.ndarray:
        got, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, d)
        return np.linalg.norm(got.reshape(-1, 2) - want, axis=1)

    ours = errors(np.array([*coef, 0.0]))
    assert abs(ours.max() - err) < 1e-6 and 1.0 < err < 10.0
    rng = np.random.default_rng(0)
    objs, imgs = [], []
    g = np.stack(np.meshgrid(np.linspace(-0.9, 0.9, 25), np.linspace(-0.5, 0.5, 15)), -1)
    plane = np.concatenate([g.reshape(-1, 2), np.zeros((375, 1))], axis=1)
    for _ in range(6):
        R, _ = cv2.Rodrigues(rng.normal(0, 0.15, 3))
        px = project(cam, plane @ R.T + np.array([0, 0, 1.0]) + rng.normal(0, 0.05, 3))
        ok = (px[:, 0] >= 0) & (px[:, 0] < 1280) & (px[:, 1] >= 0) & (px[:, 1] < 720)
        objs.append(plane[ok].astype(np.float32))
        imgs.append(px[ok].astype(np.float32))
    flags = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_FOCAL_LENGTH
             | cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_K3)  # fmt: skip
    _, _, theirs, _, _ = cv2.calibrateCamera(objs, imgs, (1280, 720), K.copy(), np.zeros(5),
                                             flags=flags)  # fmt: skip
    ours_rms, theirs_rms = (float(np.sqrt((e**2).mean())) for e in (ours, errors(theirs.ravel())))
    assert ours_rms <= theirs_rms, (ours_rms, theirs_rms)


def test_a_folder_of_another_kind_is_refused(tmp_path: Path) -> None:
    """A COLMAP model goes into a folder of its own: not into a dataset (it was written
    beside the shards, exit 0)."""
    from more.core.errors import MoreError
    from more.core.folders import claim_folder

    _rig(tmp_path / "rig.json", np.random.default_rng(0))
    data = claim_folder(tmp_path / "data", "dataset")
    before = sorted(p.name for p in data.iterdir())
    with pytest.raises(MoreError, match="holds an episode dataset"):
        export_rig(ExportConfig(tmp_path / "rig.json", data))
    assert sorted(p.name for p in data.iterdir()) == before

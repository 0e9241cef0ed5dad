"""Rendered rigs through the SDK: render -> virtual recordings -> playback -> capture.

The capture that the playback writes must calibrate like the rendered one (the bounds of
tests/calib/test_rig.py), and an object scene's recordings must segment and fuse to
within 2 mm RMS of the true surface (measured as bench/fusion.py does: the calibrated
rig's world is the board, mapped to the simulator's frame by the board's true pose).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from scipy.spatial import cKDTree

from more.calib.rig import CheckConfig, RigConfig, check_rig, pose_errors, run_rig
from more.core.capture import open_capture
from more.real.realsense import virtual_offsets
from more.sim import assets as A
from more.sim.render_rig import RenderRigConfig, render_rig
from more.tools.cli import main

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


def _through_sdk(render: Path, work: Path, name: str) -> Path:
    """render -> ``more real record --virtual`` -> ``--playback`` -> a capture folder."""
    rec, cap = work / f"{name}_rec", work / f"{name}_cap"
    assert (
        main(["real", "record", "--virtual", str(render), "--out", str(rec), "--no-progress"]) == 0
    )
    assert main(["real", "record", "--playback", str(rec), "--out", str(cap), "--no-progress"]) == 0
    return cap


def _render_index(cap_frame_stamp: dict[str, float], serial: str, serials: list[str]) -> int:
    return round((cap_frame_stamp["device_ts"] - virtual_offsets(serials)[serial]) * 30.0)


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("rendered")
    common = dict(cameras=4, resolution="848x480", seed=5, progress=False)
    render_rig(RenderRigConfig("board", work / "board", poses=10, **common))
    render_rig(RenderRigConfig("object", work / "objects", poses=3, **common))
    return work


@pytest.fixture(scope="module")
def sdk_rig(work: Path) -> tuple[Path, dict[str, Any]]:
    """The board capture through the SDK and its rig (work/rig.json), for either test."""
    cap = _through_sdk(work / "board", work, "board")
    board = work / "board" / "board.yaml"
    return cap, run_rig(RigConfig(cap, board, work / "rig.json", report=False))


def test_playback_capture_calibrates_like_the_render(
    work: Path, sdk_rig: tuple[Path, dict[str, Any]]
) -> None:
    cap, rig = sdk_rig
    real, rendered = open_capture(cap), open_capture(work / "board")
    serials = rendered.serials
    for rec in real.frames:  # colour bit-exact, every frame that came out
        for s, stamp in rec.cameras.items():
            i = _render_index(stamp, s, serials)
            assert np.array_equal(real.color(s, rec.index), rendered.color(s, i))
    truth = json.loads((work / "board" / "ground_truth.json").read_text())
    poses = {s: np.asarray(c["T_world_cam"]) for s, c in truth["cameras"].items()}
    board = work / "board" / "board.yaml"
    own = run_rig(RigConfig(work / "board", board, work / "rig_render.json", report=False))

    def worst(r: dict) -> tuple[float, float]:
        est = {s: np.asarray(c["T_world_cam"]) for s, c in r["cameras"].items()}
        errs = pose_errors(est, poses, serials[0]).values()
        return max(e["position_m"] for e in errs), max(e["rotation_deg"] for e in errs)

    (pos, rot), (pos0, rot0) = worst(rig), worst(own)
    # The bounds of tests/calib/test_rig.py, and the render's own accuracy: the same
    # images (colour bit-exact) and intrinsics (to float32) give the same solve.
    assert rig["residuals"]["rms_px"] < 0.5
    assert abs(rig["residuals"]["rms_px"] - own["residuals"]["rms_px"]) < 5e-3
    assert pos < 1.5e-3 and abs(pos - pos0) < 1e-4, (pos, pos0)
    assert abs(rot - rot0) < 1e-2, (rot, rot0)
    check = check_rig(CheckConfig(cap, work / "rig.json"))
    assert check["held_out_rms_px"] < 0.6


def test_object_recordings_segment_and_fuse_to_the_true_surface(
    work: Path, sdk_rig: tuple[Path, dict[str, Any]]
) -> None:
    cap_path = _through_sdk(work / "objects", work, "objects")
    rig = json.loads((work / "rig.json").read_text())
    board_truth = json.loads((work / "board" / "ground_truth.json").read_text())
    T_sim_world = np.asarray(board_truth["board_poses"][rig["residuals"]["world_frame"]])
    # The lab's world is the robot base; here the simulator's frame plays it (what
    # `more calib rig --world robot` gives on a real arm), so the workspace box applies.
    for c in rig["cameras"].values():
        c["T_world_cam"] = (T_sim_world @ np.asarray(c["T_world_cam"])).tolist()
    sim_rig = work / "rig_sim.json"
    sim_rig.write_text(json.dumps(rig))
    seg = ["real", "segment", str(cap_path), "--rig", str(sim_rig), "--out", str(cap_path),
           "--no-progress"]  # fmt: skip
    assert main(seg) == 0
    # A rerun with another seed would mix two segmentations' masks: refused, nothing written.
    masks = sorted(cap_path.glob("*/mask/*.png"))
    stamps = [p.stat().st_mtime_ns for p in masks]
    assert main([*seg, "--seed", "0.4", "0.0", "0.05"]) == 2
    assert [p.stat().st_mtime_ns for p in masks] == stamps and masks
    clouds = work / "clouds.h5"
    assert main(["real", "fuse", str(cap_path), "--rig", str(sim_rig), "--out", str(clouds),
                 "--no-progress"]) == 0  # fmt: skip
    cap = open_capture(cap_path)
    truth = open_capture(work / "objects").ground_truth()
    assert truth is not None
    with h5py.File(clouds) as f:
        points, frames = f["fused"][()], list(f["frames"][()])
        tracked, starts = f["points"][()], f["track_start"][()]
    assert points.shape == tracked.shape == (len(cap.frames), 512, 3)
    assert starts[0]
    rms = []
    for k, index in enumerate(frames):
        rec = next(r for r in cap.frames if r.index == index)
        s = next(iter(rec.cameras))
        obj = truth["objects"]["frames"][str(_render_index(rec.cameras[s], s, cap.serials))]["obj1"]
        T = np.asarray(obj["T_world_obj"])
        surface = np.asarray(A.load_rigid(obj["id"]).surface.sample(30000, seed=0))
        d, _ = cKDTree(surface @ T[:3, :3].T + T[:3, 3]).query(points[k])
        rms.append(float(np.sqrt(np.mean(d**2))))
    assert max(rms) < 2e-3, rms

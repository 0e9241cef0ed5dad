"""Fusion of rendered object views against the true object surface."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial import cKDTree

from more.calib.fusion import FuseConfig, FuseOptions, fuse, fuse_capture
from more.core.capture import open_capture
from more.core.errors import MoreError
from more.sim import assets as A
from more.sim.render_rig import RenderRigConfig, render_rig

pytestmark = pytest.mark.timeout(900)


def true_surface(truth: dict[str, Any], frame: int, name: str, n: int = 20000) -> np.ndarray:
    obj = truth["objects"]["frames"][str(frame)][name]
    T = np.asarray(obj["T_world_obj"])
    pts = A.load_rigid(obj["id"]).surface.sample(n, seed=0)
    return np.asarray(pts) @ T[:3, :3].T + T[:3, 3]


def _gt_rig(capture: Path, out: Path) -> Path:
    cams = json.loads((capture / "cameras.json").read_text())
    gt = json.loads((capture / "ground_truth.json").read_text())
    for s in cams:
        cams[s]["T_world_cam"] = gt["cameras"][s]["T_world_cam"]
    out.write_text(json.dumps({"world": "sim", "cameras": cams}))
    return out


@pytest.mark.slow
def test_fused_cloud_lies_on_the_true_surface(tmp_path: Path) -> None:
    cap = tmp_path / "objects"
    render_rig(RenderRigConfig("object", cap, cameras=4, poses=2, resolution="848x480",
                               seed=5, progress=False))  # fmt: skip
    rig = _gt_rig(cap, tmp_path / "gt_rig.json")
    truth = open_capture(cap).ground_truth()
    assert truth is not None
    for frame in (0, 1):
        out = tmp_path / f"f{frame}.ply"
        fused = fuse_capture(FuseConfig(cap, rig, frame, "obj1", out))
        assert fused.points.shape == (512, 3) and out.stat().st_size > 512 * 12
        d, _ = cKDTree(true_surface(truth, frame, "obj1")).query(fused.points)
        assert np.sqrt((d**2).mean()) < 2e-3, np.sqrt((d**2).mean())
        centred = fuse_capture(FuseConfig(cap, rig, frame, "obj1", out, FuseOptions(centre=True)))
        assert np.allclose(centred.points.mean(0), 0.0, atol=1e-6)


def test_fusion_bad_input(tmp_path: Path) -> None:
    cap = tmp_path / "objects"
    render_rig(RenderRigConfig("object", cap, cameras=2, poses=1, resolution="848x480",
                               progress=False))  # fmt: skip
    rig = _gt_rig(cap, tmp_path / "gt_rig.json")
    with pytest.raises(MoreError, match="no object 'obj9'"):
        fuse_capture(FuseConfig(cap, rig, 0, "obj9", tmp_path / "x.ply"))
    c = open_capture(cap)
    s = c.serials[0]
    depth = c.depth(s, 0)
    with pytest.raises(MoreError, match="do not match the camera"):
        fuse([(c.cameras[s], np.eye(4), depth[:100], depth[:100] > 0)], FuseOptions())
    with pytest.raises(MoreError, match="only 0 object points"):
        fuse([(c.cameras[s], np.eye(4), depth, np.zeros_like(depth, bool))], FuseOptions())

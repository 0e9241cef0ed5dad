"""The 1-sigma pose uncertainty of ``more calib rig`` against the true error, over rendered rigs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from more.calib.poses import pose_errors
from more.calib.rig import RigConfig, calibrate_rig
from more.core.capture import open_capture
from more.sim.render_rig import RenderRigConfig, render_rig

pytestmark = [pytest.mark.timeout(900), pytest.mark.slow]

SEEDS = (10, 11, 12, 13, 14)


def test_sigma_is_honest_over_five_rendered_rigs(tmp_path: Path) -> None:
    """Over 5 rigs (3 cameras x 8 poses, 848x480): the true error of each camera's pose
    relative to the reference camera lies within 3 sigma for at least 90 % of the cameras,
    and the mean sigma is within a factor of 3 of the mean true error."""
    sigma: dict[str, list[float]] = {"pos": [], "rot": []}
    true: dict[str, list[float]] = {"pos": [], "rot": []}
    for seed in SEEDS:
        cap_dir = tmp_path / f"rig{seed}"
        render_rig(RenderRigConfig("board", cap_dir, cameras=3, poses=8, resolution="848x480",
                                   seed=seed, progress=False))  # fmt: skip
        result = calibrate_rig(RigConfig(cap_dir, cap_dir / "board.yaml", tmp_path / "rig.json"))
        gt = open_capture(cap_dir).ground_truth()
        assert gt is not None
        truth = {s: np.asarray(gt["cameras"][s]["T_world_cam"]) for s in result.cameras}
        ref = result.residuals["sigma_reference_camera"]
        for s, e in pose_errors(result.T_world_cam, truth, ref).items():
            true["pos"].append(1e3 * e["position_m"])
            true["rot"].append(e["rotation_deg"])
            sigma["pos"].append(result.sigmas[s]["relative_position_mm"])
            sigma["rot"].append(result.sigmas[s]["relative_rotation_deg"])
    for k in ("pos", "rot"):
        s, t = np.asarray(sigma[k]), np.asarray(true[k])
        inside = float(np.mean(t < 3 * s))
        ratio = float(s.mean() / t.mean())
        print(f"{k}: within 3 sigma {inside:.0%} of {t.size}; mean sigma / mean error {ratio:.2f}")
        assert inside >= 0.9, (k, s, t)
        assert 1 / 3 < ratio < 3, (k, s, t)

"""On five small rendered rigs: the 1-sigma pose uncertainty against the true error, and
partial views (no board pose seen by all cameras, one camera with 3 poses)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from more.calib.board import load_spec
from more.calib.colmap_ba import solve_board_world_colmap
from more.calib.init import board_world_guess
from more.calib.poses import invert, pose_errors
from more.calib.rig import RigConfig, calibrate_rig
from more.calib.solve import board_world_problem
from more.calib.uncertainty import pose_sigmas
from more.calib.views import (
    MIN_VIEWS,
    Observations,
    detect_all,
    drop_grazing_views,
    is_held_out,
    partial_views,
    require_views,
)
from more.core.capture import open_capture
from more.core.errors import MoreError
from more.sim.render_rig import RenderRigConfig, render_rig

pytestmark = [pytest.mark.timeout(900), pytest.mark.slow]

SEEDS = (10, 11, 12, 13, 14)


@pytest.fixture(scope="module")
def rigs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Five rigs of 3 cameras x 10 board poses, 848x480, one ray per pixel (the cheapest
    render; corners are then detected to about 0.3 px)."""
    out = []
    for seed in SEEDS:
        path = tmp_path_factory.mktemp("rigs") / f"rig{seed}"
        render_rig(RenderRigConfig("board", path, cameras=3, poses=10, resolution="848x480",
                                   seed=seed, supersample=1, progress=False))  # fmt: skip
        out.append(path)
    return out


def _truth(path: Path) -> dict[str, np.ndarray]:
    gt = open_capture(path).ground_truth()
    assert gt is not None
    return {s: np.asarray(c["T_world_cam"]) for s, c in gt["cameras"].items()}


def test_sigma_is_honest_over_five_rendered_rigs(rigs: list[Path], tmp_path: Path) -> None:
    """The true error of each camera's pose relative to the reference camera lies within
    3 sigma for at least 90 % of the cameras, and the mean sigma is within a factor of 3
    of the mean true error (position and rotation)."""
    sigma: dict[str, list[float]] = {"pos": [], "rot": []}
    true: dict[str, list[float]] = {"pos": [], "rot": []}
    for path in rigs:
        cfg = RigConfig(path, path / "board.yaml", tmp_path / "rig.json", holdout_every=0)
        result = calibrate_rig(cfg)
        ref = result.residuals["sigma_reference_camera"]
        for s, e in pose_errors(result.T_world_cam, _truth(path), ref).items():
            true["pos"].append(1e3 * e["position_m"])
            true["rot"].append(e["rotation_deg"])
            sigma["pos"].append(result.sigmas[s]["relative_position_mm"])
            sigma["rot"].append(result.sigmas[s]["relative_rotation_deg"])
    inside, ratio = {}, {}
    for k in ("pos", "rot"):
        s, t = np.asarray(sigma[k]), np.asarray(true[k])
        inside[k] = float(np.mean(t < 3 * s))
        ratio[k] = float(s.mean() / t.mean())
        print(f"{k}: within 3 sigma {inside[k]:.0%} of {t.size}; mean sigma {s.mean():.4f}, "
              f"mean error {t.mean():.4f}, ratio {ratio[k]:.2f}")  # fmt: skip
    for k in ("pos", "rot"):
        assert inside[k] >= 0.9, (k, sigma[k], true[k])
        assert 1 / 3 < ratio[k] < 3, (k, sigma[k], true[k])


def test_partial_views_solve_or_name_the_camera(rigs: list[Path]) -> None:
    """Each rig's detections cut so that no fitted frame is seen by all cameras and the
    last camera sees 3: where every camera keeps 3 fitted frames and the views chain, it
    solves, its true errors within 3 sigma; otherwise the refusal names a camera and its
    count of frames. At least one rig solves."""
    solved = 0
    for path in rigs:
        cap = open_capture(path)
        spec = load_spec(path / "board.yaml")
        found = detect_all(cap, spec)
        if path == rigs[0]:  # detection in threads gives what one thread gives
            one = detect_all(cap, spec, workers=1).detections
            assert one.keys() == found.detections.keys()
            assert all(
                np.array_equal(one[k].corners, d.corners) for k, d in found.detections.items()
            )
        obs = drop_grazing_views(cap.cameras, spec, found, 70.0)
        fit = sorted({f for f, _ in obs.detections if not is_held_out(f, 5)})
        cut = partial_views([v for v in sorted(obs.detections.items()) if v[0][0] in fit],
                            cap.serials)  # fmt: skip
        seen = {k for k, _ in cut}
        assert not any(all((f, s) in seen for s in cap.serials) for f in fit)
        assert len({f for f, s in seen if s == cap.serials[-1]}) in (0, 3)
        cams = dict(cap.cameras)
        try:
            require_views(cap.serials, Observations(dict(cut)), fit, 70.0)
            T_cam, T_board, world = board_world_guess(cams, spec, Observations(dict(cut)), fit)
        except MoreError as exc:
            assert "camera " in str(exc) and "\n" not in str(exc), exc
            counts = [len({f for f, ss in seen if ss == s}) for s in cap.serials]
            assert min(counts) < MIN_VIEWS or "shares no board view" in str(exc), (exc, counts)
            continue
        views = [(k, d) for k, d in cut if k[0] in T_board]
        est, boards, res, _ = solve_board_world_colmap(cams, spec, views, T_cam, T_board, world)
        problem, free = board_world_problem(cams, spec, views, world, boards[world])
        sig = pose_sigmas(problem, [invert(est[s]) for s in cams], [boards[f] for f in free],
                          np.isfinite(res[:, 0]), cap.serials[0])  # fmt: skip
        # Three poses of a small 848x480 rig pin a camera down loosely (measured: 5.1 mm,
        # sigma 2.4 mm, on seed 12), so the check is the honest sigma's: the true error is
        # within 3 sigma, and sigma says the camera is placed (under 1 cm).
        for s, e in pose_errors(est, _truth(path), cap.serials[0]).items():
            assert 1e3 * e["position_m"] < 3 * sig[s]["relative_position_mm"] < 30, (s, e, sig)
            assert e["rotation_deg"] < 3 * sig[s]["relative_rotation_deg"], (s, e, sig)
        solved += 1
    assert solved >= 1

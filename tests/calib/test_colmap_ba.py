"""The board-world bundle adjustment on pycolmap, against the rendered truth and scipy's solve."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from more.calib.board import load_spec
from more.calib.colmap_ba import solve_board_world_colmap
from more.calib.init import board_world_guess
from more.calib.poses import invert, pose_errors
from more.calib.solve import board_world_problem, solve_board_world
from more.calib.uncertainty import pose_sigmas
from more.calib.views import detect_all, displace_corners, drop_grazing_views, is_held_out
from more.core.camera import project
from more.core.capture import open_capture
from more.core.geometry import transform_points_np
from more.sim.render_rig import RenderRigConfig, render_rig

pytestmark = [pytest.mark.timeout(600), pytest.mark.slow]


def _worst(est: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> tuple[float, float]:
    errs = pose_errors(est, truth, sorted(truth)[0]).values()
    return max(e["position_m"] for e in errs), max(e["rotation_deg"] for e in errs)


def test_pycolmap_matches_scipy_and_survives_outliers(tmp_path: Path) -> None:
    cap_dir = tmp_path / "cap"
    render_rig(RenderRigConfig("board", cap_dir, cameras=3, poses=12, resolution="848x480",
                               seed=3, progress=False))  # fmt: skip
    cap = open_capture(cap_dir)
    spec = load_spec(cap_dir / "board.yaml")
    gt = cap.ground_truth()
    assert gt is not None
    truth = {s: np.asarray(gt["cameras"][s]["T_world_cam"]) for s in cap.serials}
    cams = dict(cap.cameras)
    obs = drop_grazing_views(cams, spec, detect_all(cap, spec), 70.0)
    frames = sorted({f for f, _ in obs.detections if not is_held_out(f, 5)})
    T_cam, T_board, world = board_world_guess(cams, spec, obs, frames)
    views = [(k, d) for k, d in sorted(obs.detections.items()) if k[0] in T_board]

    scipy_cams, _, _, _ = solve_board_world(cams, spec, obs, T_cam, T_board, world)
    colmap_cams, boards, res, _ = solve_board_world_colmap(cams, spec, views, T_cam, T_board,
                                                           world)  # fmt: skip
    clean, scipy = _worst(colmap_cams, truth), _worst(scipy_cams, truth)
    # On the same detections, the worst camera is no worse than scipy's (to 20 um, 0.002
    # deg; measured: 0.30 mm, 0.031 deg against scipy's 0.37 mm, 0.037 deg on this rig).
    assert clean[0] < scipy[0] + 2e-5 and clean[1] < scipy[1] + 2e-3, (clean, scipy)
    assert set(boards) == set(T_board) and np.isfinite(res).sum() > 0.95 * res.size

    # 2 % of the corners displaced by 5 to 20 px in a random direction.
    rng = np.random.default_rng(0)
    bad_views, moved = displace_corners(views, 0.02, (5.0, 20.0), rng)
    assert moved.sum() >= 5
    for loss in ("cauchy", "huber", "soft_l1"):
        est, _, res, _ = solve_board_world_colmap(cams, spec, bad_views, T_cam, T_board, world,
                                                  loss=loss)  # fmt: skip
        worst = _worst(est, truth)
        # With outliers, the robust fit stays within twice the clean fit's error.
        assert worst[0] < 2 * clean[0] and worst[1] < 2 * clean[1], (loss, worst, clean)
        # Every displaced corner is flagged as an outlier (left out, NaN).
        assert np.isnan(res[moved]).all(), loss

    # Uncertainty: the 1σ from the normal equations against an independent estimate, the
    # spread of 20 solves on corners re-drawn about the solution with the fit's residual
    # noise; and the true error within 3σ.
    kept = np.isfinite(res[:, 0])
    problem, free = board_world_problem(cams, spec, views, world, boards[world])
    ref = min(cams)
    sig = pose_sigmas(problem, [invert(colmap_cams[s]) for s in cams], [boards[f] for f in free],
                      kept, ref)  # fmt: skip
    rms = float(np.sqrt(np.mean(np.sum(res[kept] ** 2, axis=1))))
    corners = spec.corner_points()
    spread: dict[str, list[tuple[float, float]]] = {s: [] for s in cams if s != ref}
    for _ in range(20):
        noisy = []
        for (f, s), d in views:
            T_cam_board = invert(colmap_cams[s]) @ boards[f]
            uv = project(cams[s], transform_points_np(T_cam_board, corners[d.ids]))
            noisy.append(
                ((f, s), d._replace(corners=uv + rng.normal(0, rms / np.sqrt(2), uv.shape)))
            )
        est, _, _, _ = solve_board_world_colmap(cams, spec, noisy, T_cam, T_board, world)
        for s, e in pose_errors(est, colmap_cams, ref).items():
            spread[s].append((e["position_m"] * 1e3, e["rotation_deg"]))
    true = pose_errors(colmap_cams, truth, ref)
    for s, v in spread.items():
        mc_pos, mc_rot = np.sqrt(np.mean(np.square(v), axis=0))
        assert 2 / 3 < sig[s]["relative_position_mm"] / mc_pos < 1.5, (s, sig[s], mc_pos)
        assert 2 / 3 < sig[s]["relative_rotation_deg"] / mc_rot < 1.5, (s, sig[s], mc_rot)
        assert true[s]["position_m"] * 1e3 < 3 * sig[s]["relative_position_mm"], (s, true, sig)
        assert true[s]["rotation_deg"] < 3 * sig[s]["relative_rotation_deg"], (s, true, sig)

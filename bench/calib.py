"""Rig calibration accuracy and speed on a rendered rig with known poses.

    python bench/calib.py                                  # render 4 cams x 24 poses, then solve
    python bench/calib.py --capture CAPTURE                # an existing rendered board capture

Prints, for the same capture and the same detections:

- single-snapshot PnP per camera (each camera's pose from one frame that all
  cameras see, world = that board): on the best-covered frame and averaged over
  every such frame; fitted to the ChArUco chessboard corners, and to the marker
  corners the old ``estimatePoseBoard`` used (today's common practice); each with
  the factory distortion and with the distortion zeroed;
- the joint calibration of ``more calib rig`` (factory intrinsics);
- the bundle adjustment on pycolmap against scipy's, on the same detections and initial
  guess, clean and with 2 % of the corners displaced by 5-20 px (BA time, whole time
  with detection, errors, how many displaced corners were flagged);

each as the mean error of the cameras' poses relative to the first camera
(position, mm; rotation, degrees), plus the held-out reprojection RMS of the
joint solve and its time (detection and solve separately).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from more.calib.board import BoardSpec, Detector, load_spec
from more.calib.colmap_ba import solve_board_world_colmap
from more.calib.init import board_world_guess
from more.calib.poses import invert, pnp_points, pose_errors
from more.calib.rig import CheckConfig, RigConfig, RigResult, check_rig, rig_json
from more.calib.solve import solve_board_world
from more.calib.views import (
    Observations,
    detect_all,
    displace_corners,
    drop_grazing_views,
    is_held_out,
)
from more.core.capture import CameraInfo, open_capture
from more.core.io import write_json_atomic
from more.sim.render_rig import RenderRigConfig, render_rig


def _mean(errs: dict[str, dict[str, float]]) -> tuple[float, float]:
    return (
        1e3 * float(np.mean([e["position_m"] for e in errs.values()])),
        float(np.mean([e["rotation_deg"] for e in errs.values()])),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--capture", type=Path, default=None)
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--poses", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="more-bench-calib-") as name:  # removed after
        _bench(args, Path(name))


def _bench(args: argparse.Namespace, tmp: Path) -> None:
    capture = args.capture
    if capture is None:
        capture = tmp / "capture"
        t0 = time.perf_counter()
        render_rig(RenderRigConfig("board", capture, args.cameras, args.poses, seed=args.seed))
        took = time.perf_counter() - t0
        print(f"rendered {args.cameras} cameras x {args.poses} poses in {took:.0f} s")
    cap = open_capture(capture)
    spec = load_spec(capture / "board.yaml")
    truth_json = cap.ground_truth()
    assert truth_json is not None, "a rendered capture with ground_truth.json is needed"
    truth = {s: np.asarray(truth_json["cameras"][s]["T_world_cam"]) for s in cap.serials}
    ref = sorted(cap.serials)[0]

    t0 = time.perf_counter()
    obs = drop_grazing_views(cap.cameras, spec, detect_all(cap, spec), 70.0)
    t_detect = time.perf_counter() - t0

    # Single snapshot: every frame that all cameras see, and the best-covered one of them.
    frames = sorted({f for f, _ in obs.detections})
    shared = [f for f in frames if all((f, s) in obs.detections for s in cap.serials)]
    rows = []
    if shared:
        best = max(shared, key=lambda f: min(len(obs.detections[(f, s)].ids) for s in cap.serials))
        # What each camera's one snapshot is fitted to: the chessboard corners of
        # `more calib rig`, or the marker corners the old estimatePoseBoard used.
        det = Detector(spec)
        markers = {(f, s): det.detect_markers(cap.color(s, f)) for f in shared for s in cap.serials}
        points = {
            "ChArUco corners": {
                k: (spec.corner_points()[d.ids], d.corners)
                for k, d in obs.detections.items()
                if k[0] in shared
            },
            "marker corners (estimatePoseBoard)": {
                k: m for k, m in markers.items() if m is not None
            },
        }
        for kind, pts in points.items():
            frames_ok = [f for f in shared if all((f, s) in pts for s in cap.serials)]
            for label, zero in (("factory distortion", False), ("distortion zeroed", True)):
                per_frame = []
                for f in frames_ok:
                    est = {}
                    for s, cam in cap.cameras.items():
                        c = CameraInfo(cam.width, cam.height, cam.K, "none") if zero else cam
                        T = pnp_points(c, *pts[(f, s)])
                        if T is None:
                            raise SystemExit(f"PnP failed on frame {f}, camera {s}")
                        est[s] = invert(T)
                    per_frame.append(_mean(pose_errors(est, truth, ref)))
                    if f == best:
                        name = f"single-snapshot PnP on {kind}, {label}, best frame ({f})"
                        rows.append((name, *per_frame[-1]))
                pos, rot = np.mean(per_frame, axis=0)
                name = f"single-snapshot PnP on {kind}, {label}, mean of {len(frames_ok)} frames"
                rows.append((name, pos, rot))

    cfg = RigConfig(capture, capture / "board.yaml", tmp / "rig.json")
    fit = [f for f in frames if not is_held_out(f, cfg.holdout_every)]
    t0 = time.perf_counter()
    T_cam, T_board, world = board_world_guess(cap.cameras, spec, obs, fit)
    T_world_cam, _, _, _ = solve_board_world(cap.cameras, spec, obs, T_cam, T_board, world)
    t_solve = time.perf_counter() - t0
    joint = _mean(pose_errors(T_world_cam, truth, ref))
    rows.append(("joint bundle adjustment (more calib rig)", *joint))
    result = RigResult(dict(cap.cameras), T_world_cam, {}, {"world_frame": world}, fit, t_solve)
    write_json_atomic(cfg.out, rig_json(cfg, result, spec))
    held = check_rig(CheckConfig(capture, cfg.out))

    n_cams, n_frames = len(cap.serials), len(frames)
    print(f"\n{n_cams} cameras, {n_frames} frames with detections; poses relative to {ref}\n")
    print("| method | position error (mm) | rotation error (deg) | joint is lower by |")
    print("|---|---|---|---|")
    for name, pos, rot in rows:
        print(f"| {name} | {pos:.3f} | {rot:.4f} | {pos / joint[0]:.1f}x, {rot / joint[1]:.1f}x |")
    rms = held.get("held_out_rms_px", float("nan"))
    outliers = held.get("held_out_outliers", 0)
    print(
        f"\nheld-out reprojection RMS (joint): {rms:.3f} px over {held['held_out_frames']} frames"
    )
    print(f"  ({outliers} outlier corners left out)")
    print(f"time: detection {t_detect:.1f} s ({len(obs.detections)} views)")
    print(f"time: chain + bundle adjustment {t_solve:.2f} s")
    _solvers(cap.cameras, spec, obs, fit, truth, ref, t_detect)


def _solvers(
    cams: dict[str, CameraInfo],
    spec: BoardSpec,
    obs: Observations,
    fit: list[int],
    truth: dict[str, np.ndarray],
    ref: str,
    t_detect: float,
) -> None:
    """pycolmap against scipy on the same detections and initial guess, clean and with
    2 % of the corners displaced by 5-20 px. Not scipy with a Cauchy loss: its trust
    region crawls (about 4 minutes on a 3-camera, 12-pose rig, against 5 s for soft-L1)."""
    t0 = time.perf_counter()
    T_cam, T_board, world = board_world_guess(cams, spec, obs, fit)
    t_init = time.perf_counter() - t0
    views = [(k, d) for k, d in sorted(obs.detections.items()) if k[0] in T_board]
    bad, moved = displace_corners(views, 0.02, (5.0, 20.0), np.random.default_rng(0))
    n = int(moved.sum())
    print(f"\nsolvers (initial guess {t_init:.2f} s; detection {t_detect:.1f} s; "
          f"{n} of {moved.size} corners displaced in the outlier case)\n")  # fmt: skip
    print("| case | solver, loss | BA time (s) | whole (s) | mean / worst position (mm) "
          "| mean / worst rotation (deg) | displaced corners flagged |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for case, vs in (("clean", views), ("2 % outliers", bad)):
        for solver, loss in (("pycolmap", "cauchy"), ("scipy", "soft_l1")):
            t0 = time.perf_counter()
            if solver == "pycolmap":
                est, _, res, _ = solve_board_world_colmap(cams, spec, vs, T_cam, T_board, world,
                                                          loss)  # fmt: skip
            else:
                est, _, res, _ = solve_board_world(cams, spec, Observations(dict(vs)), T_cam,
                                                   T_board, world, loss)  # fmt: skip
            took = time.perf_counter() - t0
            errs = pose_errors(est, truth, ref).values()
            pos = [1e3 * e["position_m"] for e in errs]
            rot = [e["rotation_deg"] for e in errs]
            flagged = int(np.isnan(res[moved, 0]).sum()) if case != "clean" else 0
            print(f"| {case} | {solver}, {loss} | {took:.3f} | {t_detect + t_init + took:.1f} | "
                  f"{np.mean(pos):.3f} / {max(pos):.3f} | {np.mean(rot):.4f} / {max(rot):.4f} | "
                  f"{flagged} of {n if case != 'clean' else 0} |")  # fmt: skip


if __name__ == "__main__":
    main()

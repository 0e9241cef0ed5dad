"""Rig calibration accuracy and speed on rendered rigs with known poses.

    python bench/calib.py                        # render 3 rigs (seeds 0 1 2), 4 cams x 24 poses
    python bench/calib.py --capture CAP [...]    # existing rendered board captures

Prints, for each rig, on the same detections and the same initial guess:

- the joint bundle adjustment on pycolmap (Cauchy) and on scipy (soft-L1): BA time, whole
  time (detection + initial guess + BA), mean / worst error of the cameras' poses
  relative to the first camera (position, mm; rotation, degrees), the held-out RMS;
- the same with 2 % of the corners displaced by 5-20 px, and how many of the displaced
  corners were flagged as outliers;
- partial views: the detections cut so that no board pose is seen by all cameras and the
  last camera sees only 3 poses (solved, or the one-line refusal);
- detection time over the images, one thread against one per core;
- per-view PnP (the initial guess's first step), OpenCV's against pycolmap's, against the
  rendered board poses;
- on the first rig, single-snapshot PnP per camera (each camera's pose from one frame that
  all cameras see), on the ChArUco corners and on the marker corners the old
  ``estimatePoseBoard`` used, with the factory distortion and zeroed.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from more.calib.board import BoardSpec, Detection, Detector, load_spec
from more.calib.colmap_ba import solve_board_world_colmap
from more.calib.colmap_model import pnp_colmap
from more.calib.init import board_world_guess
from more.calib.poses import invert, pnp_points, pose_errors, rotation_angle_deg
from more.calib.rig import CheckConfig, RigConfig, RigResult, check_rig, rig_json
from more.calib.solve import solve_board_world
from more.calib.views import (
    Observations,
    detect_all,
    displace_corners,
    drop_grazing_views,
    is_held_out,
    partial_views,
)
from more.core.capture import CameraInfo, Capture, open_capture
from more.core.errors import MoreError
from more.core.io import write_json_atomic
from more.sim.render_rig import RenderRigConfig, render_rig

Views = list[tuple[tuple[int, str], Detection]]


@dataclass
class Rig:
    name: str
    path: Path
    cap: Capture
    spec: BoardSpec
    truth: dict[str, np.ndarray]
    boards: list[np.ndarray]
    obs: Observations
    fit: list[int]
    t_detect: float
    t_detect_serial: float


def _errors(est: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> str:
    errs = pose_errors(est, truth, sorted(truth)[0]).values()
    pos = [1e3 * e["position_m"] for e in errs]
    rot = [e["rotation_deg"] for e in errs]
    return f"{np.mean(pos):.3f} / {max(pos):.3f} | {np.mean(rot):.4f} / {max(rot):.4f}"


def _load(path: Path, name: str) -> Rig:
    cap = open_capture(path)
    spec = load_spec(path / "board.yaml")
    gt = cap.ground_truth()
    if gt is None or "board_poses" not in gt:
        raise SystemExit(f"{path}: a rendered board capture with ground_truth.json is needed")
    truth = {s: np.asarray(gt["cameras"][s]["T_world_cam"]) for s in cap.serials}
    # The detection A/B: the same call in both arms, after an untimed one (first use of
    # the images and of cv2's detector), the parallel arm first and then the serial one.
    found = detect_all(cap, spec)
    t0 = time.perf_counter()
    detect_all(cap, spec)
    t_detect = time.perf_counter() - t0
    t0 = time.perf_counter()
    detect_all(cap, spec, workers=1)
    t_serial = time.perf_counter() - t0
    obs = drop_grazing_views(cap.cameras, spec, found, 70.0)
    fit = sorted({f for f, _ in obs.detections if not is_held_out(f, 5)})
    boards = [np.asarray(T) for T in gt["board_poses"]]
    return Rig(name, path, cap, spec, truth, boards, obs, fit, t_detect, t_serial)


def _solve(
    rig: Rig, views: Views, solver: str
) -> tuple[dict[str, np.ndarray], np.ndarray, float, float]:
    """The initial guess and one solver on ``views``; returns the poses, the residuals, the
    guess's time and the bundle adjustment's."""
    cams = dict(rig.cap.cameras)
    t0 = time.perf_counter()
    T_cam, T_board, world = board_world_guess(cams, rig.spec, Observations(dict(views)), rig.fit)
    views = [(k, d) for k, d in views if k[0] in T_board]
    t1 = time.perf_counter()
    if solver == "pycolmap":
        est, _, res, _ = solve_board_world_colmap(cams, rig.spec, views, T_cam, T_board, world)
    else:
        est, _, res, _ = solve_board_world(cams, rig.spec, Observations(dict(views)), T_cam,
                                           T_board, world)  # fmt: skip
    return est, res, t1 - t0, time.perf_counter() - t1


def _held_out(rig: Rig, est: dict[str, np.ndarray], tmp: Path) -> float:
    cfg = RigConfig(rig.path, rig.path / "board.yaml", tmp / f"{rig.name}.json")
    result = RigResult(dict(rig.cap.cameras), est, {}, {}, rig.fit, 0.0)
    write_json_atomic(cfg.out, rig_json(cfg, result, rig.spec))
    return float(check_rig(CheckConfig(rig.path, cfg.out)).get("held_out_rms_px", np.nan))


def _pnp_rows(rig: Rig) -> list[str]:
    """OpenCV's per-view PnP against pycolmap's, against the rendered board poses."""
    rows = []
    corners = rig.spec.corner_points()
    for name, fn in (("OpenCV IPPE + LM (pnp_points)", pnp_points), ("pycolmap LO-RANSAC + "
                     "refinement (pnp_colmap)", pnp_colmap)):  # fmt: skip
        pos, rot, fails = [], [], 0
        t0 = time.perf_counter()
        for (f, s), d in rig.obs.detections.items():
            T = fn(rig.cap.cameras[s], corners[d.ids], d.corners)
            if T is None:
                fails += 1
                continue
            true = invert(rig.truth[s]) @ rig.boards[f]
            pos.append(1e3 * np.linalg.norm(T[:3, 3] - true[:3, 3]))
            rot.append(rotation_angle_deg(T[:3, :3].T @ true[:3, :3]))
        ms = 1e3 * (time.perf_counter() - t0) / len(rig.obs.detections)
        p, r = np.percentile(pos, [50, 90]), np.percentile(rot, [50, 90])
        rows.append(f"| {rig.name} | {name} | {p[0]:.2f} / {p[1]:.2f} | {r[0]:.3f} / {r[1]:.3f} "
                    f"| {ms:.2f} | {fails} |")  # fmt: skip
    return rows


def _snapshots(rig: Rig) -> None:
    """Single-snapshot PnP per camera on the frames all cameras see (today's common practice)."""
    cap, obs, ref = rig.cap, rig.obs, sorted(rig.cap.serials)[0]
    shared = [f for f in sorted({f for f, _ in obs.detections})
              if all((f, s) in obs.detections for s in cap.serials)]  # fmt: skip
    if not shared:
        return
    det = Detector(rig.spec)
    markers = {(f, s): det.detect_markers(cap.color(s, f)) for f in shared for s in cap.serials}
    points = {
        "ChArUco corners": {k: (rig.spec.corner_points()[d.ids], d.corners)
                            for k, d in obs.detections.items() if k[0] in shared},
        "marker corners (estimatePoseBoard)": {k: m for k, m in markers.items() if m is not None},
    }  # fmt: skip
    print(f"\nsingle-snapshot PnP, {rig.name}, mean over the frames all cameras see\n")
    print("| points | distortion | frames | position (mm) | rotation (deg) |")
    print("|---|---|---|---|---|")
    for kind, pts in points.items():
        frames_ok = [f for f in shared if all((f, s) in pts for s in cap.serials)]
        for label, zero in (("factory", False), ("zeroed", True)):
            per_frame = []
            for f in frames_ok:
                est = {}
                for s, cam in cap.cameras.items():
                    c = CameraInfo(cam.width, cam.height, cam.K, "none") if zero else cam
                    T = pnp_points(c, *pts[(f, s)])
                    if T is None:
                        raise SystemExit(f"PnP failed on frame {f}, camera {s}")
                    est[s] = invert(T)
                errs = pose_errors(est, rig.truth, ref).values()
                per_frame.append([np.mean([1e3 * e["position_m"] for e in errs]),
                                  np.mean([e["rotation_deg"] for e in errs])])  # fmt: skip
            pos, rot = np.mean(per_frame, axis=0)
            print(f"| {kind} | {label} | {len(frames_ok)} | {pos:.3f} | {rot:.4f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--capture", type=Path, action="append", default=None)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--cameras", type=int, default=4)
    ap.add_argument("--poses", type=int, default=24)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="more-bench-calib-") as name:  # removed after
        _bench(args, Path(name))


def _bench(args: argparse.Namespace, tmp: Path) -> None:
    paths = [(p, p.name) for p in args.capture or []]
    for seed in [] if args.capture else args.seeds:
        path = tmp / f"seed{seed}"
        t0 = time.perf_counter()
        render_rig(RenderRigConfig("board", path, args.cameras, args.poses, seed=seed))
        print(f"rendered seed {seed}: {args.cameras} cameras x {args.poses} poses in "
              f"{time.perf_counter() - t0:.0f} s")  # fmt: skip
        paths.append((path, f"seed {seed}"))
    rigs = [_load(p, name) for p, name in paths]
    for solver in ("pycolmap", "scipy"):  # untimed: first calls (pycolmap's, Ceres') pay more
        _solve(rigs[0], sorted(rigs[0].obs.detections.items()), solver)
    solves, outliers, partial, speed, pnp = [], [], [], [], []
    for rig in rigs:
        views = sorted(rig.obs.detections.items())
        bad, moved = displace_corners(views, 0.02, (5.0, 20.0), np.random.default_rng(0))
        for solver in ("pycolmap", "scipy"):
            loss = "Cauchy" if solver == "pycolmap" else "soft-L1"
            est, _, guess, took = _solve(rig, views, solver)
            held = _held_out(rig, est, tmp)
            whole = rig.t_detect + guess + took
            solves.append(f"| {rig.name} | {solver}, {loss} | {guess:.2f} | {took:.3f} | "
                          f"{whole:.1f} | {_errors(est, rig.truth)} | {held:.3f} |")  # fmt: skip
            est, res, _, took = _solve(rig, bad, solver)
            fitted = np.isin([f for (f, _), d in bad for _ in d.ids], rig.fit)
            flagged = int(np.isnan(res[moved[fitted], 0]).sum())
            n = int(moved[fitted].sum())
            outliers.append(f"| {rig.name} | {solver}, {loss} | {took:.3f} | "
                            f"{_errors(est, rig.truth)} | {flagged} of {n} |")  # fmt: skip
        cut = partial_views([v for v in views if v[0][0] in rig.fit], sorted(rig.cap.serials))
        seen = {s: len({f for (f, ss), _ in cut if ss == s and f in rig.fit}) for s in rig.truth}
        all_cams = sum(1 for f in rig.fit if all(((f, s) in dict(cut)) for s in rig.truth))
        try:
            est, _, _, took = _solve(rig, cut, "pycolmap")
            outcome = f"{took:.3f} | {_errors(est, rig.truth)}"
        except MoreError as exc:
            outcome = f"refused: {exc} | - | -"
        partial.append(
            f"| {rig.name} | {', '.join(map(str, seen.values()))} | {all_cams} | {outcome} |"
        )
        speed.append(f"| {rig.name} | {len(rig.cap.frames) * len(rig.truth)} | "
                     f"{rig.t_detect_serial:.2f} | {rig.t_detect:.2f} |")  # fmt: skip
        pnp += _pnp_rows(rig)
    print(
        "\njoint bundle adjustment (errors relative to the first camera, mean / worst camera;"
        " whole = detection + guess + BA)\n"
    )
    print("| rig | solver, loss | guess (s) | BA (s) | whole (s) | position (mm) | rotation (deg) "
          "| held-out RMS (px) |\n|---|---|---|---|---|---|---|---|")  # fmt: skip
    print("\n".join(solves))
    print("\n2 % of the corners displaced by 5-20 px\n")
    print("| rig | solver, loss | BA (s) | position (mm) | rotation (deg) | displaced "
          "corners flagged (fitted frames) |\n|---|---|---|---|---|---|")  # fmt: skip
    print("\n".join(outliers))
    print("\npartial views (pycolmap): no board pose seen by all cameras, the last sees 3\n")
    print("| rig | fitted frames per camera | frames seen by all | BA (s) | position (mm) "
          "| rotation (deg) |\n|---|---|---|---|---|---|")  # fmt: skip
    print("\n".join(partial))
    print("\ndetection (ChArUco, every image), one thread against one per CPU core\n")
    print("| rig | images | 1 thread (s) | parallel (s) |\n|---|---|---|---|")
    print("\n".join(speed))
    print("\nper-view PnP against the rendered board poses (median / 90th percentile)\n")
    print("| rig | method | position (mm) | rotation (deg) | time per view (ms) | failed |")
    print("|---|---|---|---|---|---|")
    print("\n".join(pnp))
    if rigs:
        _snapshots(rigs[0])


if __name__ == "__main__":
    main()

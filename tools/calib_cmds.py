"""``more calib board``: a thin wrapper over more.calib.board.

more calib board --out board.pdf                    # the default 8x6 board; board.yaml beside it
more calib board --spec board.yaml --out board.pdf  # your own spec
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from more.calib.board import BoardSpec, load_spec, save_spec, write_pdf
from more.core.errors import MoreError
from more.core.io import check_file_target
from more.tools.args import parse


@dataclass
class BoardConfig:
    """Print a ChArUco board at true scale as a one-page PDF."""

    out: Path
    """the PDF to write"""
    spec: Path | None = None
    """board spec (YAML); without it the default board is used and its spec is written
    beside the PDF (OUT with .yaml), unless that file already exists"""


def board_cmd(argv: list[str]) -> int:
    cfg = parse(BoardConfig, argv, "more calib board")
    if cfg.out.suffix.lower() != ".pdf":
        raise MoreError(f"--out {cfg.out}: the board is written as a .pdf")
    check_file_target(cfg.out, "--out")  # before the spec beside it is written
    if cfg.spec is not None:
        spec = load_spec(cfg.spec)
    else:
        spec = BoardSpec()
        yaml_path = cfg.out.with_suffix(".yaml")
        if yaml_path.exists():
            existing = load_spec(yaml_path)
            if existing != spec:
                raise MoreError(f"{yaml_path} holds another board; pass it with --spec")
        else:
            save_spec(spec, yaml_path)
            print(f"wrote the board spec {yaml_path}")
    _, paper = write_pdf(spec, cfg.out)
    print(f"wrote {cfg.out}: {spec.describe()}; page {paper}; print at 100 % scale "
          f"(one square measures {spec.square_length * 1e3:.1f} mm)")  # fmt: skip
    return 0


def rig_cmd(argv: list[str]) -> int:
    from more.calib.rig import RigConfig, run_rig

    cfg = parse(RigConfig, argv, "more calib rig")
    rig = run_rig(cfg)
    res = rig["residuals"]
    print(f"wrote {cfg.out}: {len(rig['cameras'])} cameras, reprojection RMS "
          f"{res['rms_px']:.3f} px over {res['observations']} corners "
          f"({res['outliers']} rejected), solved in {rig['solve_seconds']:.1f} s")  # fmt: skip
    for s, c in res["per_camera"].items():
        print(f"  {s}: {c['rms_px']:.3f} px over {c['observations']} corners")
    for line in rig.get("warnings", []):
        print(f"warning: {line}")
    return 0


def check_cmd(argv: list[str]) -> int:
    from more.calib.rig import CheckConfig, check_rig

    cfg = parse(CheckConfig, argv, "more calib check")
    out = check_rig(cfg)
    if "held_out_rms_px" in out:
        print(f"held-out reprojection RMS: {out['held_out_rms_px']:.3f} px over "
              f"{out['held_out_frames']} frame(s), {out['held_out_corners']} corners "
              f"({out['held_out_outliers']} beyond the outlier limit left out)")  # fmt: skip
        for s, v in out["held_out_per_camera_rms_px"].items():
            print(f"  {s}: {'-' if v is None else f'{v:.3f} px'}")
    else:
        print("no held-out frames with board detections (the rig used every frame)")
    gt = out.get("ground_truth")
    if gt:
        print(f"against ground truth (poses relative to {gt['reference_camera']}): mean "
              f"position error {gt['mean_position_error_m'] * 1e3:.3f} mm, mean rotation "
              f"error {gt['mean_rotation_error_deg']:.4f} deg")  # fmt: skip
        for s, e in gt["per_camera"].items():
            print(f"  {s}: {e['position_m'] * 1e3:.3f} mm, {e['rotation_deg']:.4f} deg")
        for s, e in gt.get("T_base_cam", {}).items():
            print(f"  T_base_cam {s}: {e['position_m'] * 1e3:.3f} mm, {e['rotation_deg']:.4f} deg")
        if "T_flange_board" in gt:
            e = gt["T_flange_board"]
            print(f"  T_flange_board: {e['position_m'] * 1e3:.3f} mm, {e['rotation_deg']:.4f} deg")
    for line in out.get("warnings", []):
        print(f"warning: {line}")
    return 0


def export_cmd(argv: list[str]) -> int:
    from more.calib.export import ExportConfig, export_rig

    cfg = parse(ExportConfig, argv, "more calib export")
    fits = export_rig(cfg)
    print(f"wrote {cfg.out}: a COLMAP model (text and binary) of {len(fits)} cameras, 1 frame")
    for s, f in fits.items():
        print(f"  {s}: {f['model']}, largest pixel error of the model {f['fit_error_px']:.3f} px")
    if cfg.undistort is not None:
        print(f"wrote {cfg.out / 'images'}: the colour images of {cfg.undistort}, undistorted "
              "to the PINHOLE cameras")  # fmt: skip
    elif any(f["fit_error_px"] > 0.5 for f in fits.values()):
        print("  (OPENCV has no k3 and no inverse model: --undistort CAPTURE exports PINHOLE "
              "cameras with undistorted images, exactly)")  # fmt: skip
    return 0


def fuse_cmd(argv: list[str]) -> int:
    from more.calib.fusion import FuseConfig, fuse_capture

    cfg = parse(FuseConfig, argv, "more fuse")
    fused = fuse_capture(cfg)
    c = fused.centroid
    print(f"wrote {cfg.out}: {len(fused.points)} points from {fused.raw_points} back-projected; "
          f"centroid ({c[0]:.4f}, {c[1]:.4f}, {c[2]:.4f}) m")  # fmt: skip
    return 0

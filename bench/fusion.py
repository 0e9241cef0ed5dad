"""Cloud fusion: speed on 4 x 848x480 frames, and accuracy through a calibrated rig.

    python bench/fusion.py                     # renders a board rig and object scenes (minutes)
    OMP_NUM_THREADS=1 python bench/fusion.py   # the speed on one thread

Speed: ``fuse`` on 4 masked 848x480 depth frames to 512 points, against bare Open3D
``PointCloud.create_from_depth_image`` over the same four (full, unmasked) frames.
Open3D's outlier removal and FPS, and the baseline, run on OpenMP's threads (every
core unless ``OMP_NUM_THREADS`` says otherwise; the line says which). Accuracy: the rig
is calibrated from a rendered board capture (``more calib rig``, world = board), the
object frames of the same cameras are fused through it, mapped to the simulator's frame
by the board's true pose, and compared with the true object surface: the RMS of the
fused points' distances to the mesh (Open3D's ray-casting scene; the nearest of 30 000
surface samples, used before, read 0.3-0.7 mm for points on the surface).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d

from more.calib.fusion import FuseOptions, fuse
from more.calib.rig import RigConfig, read_rig, rig_cameras, run_rig
from more.core.capture import open_capture
from more.core.geometry import transform_points_np
from more.sim import assets as A
from more.sim.render_rig import RenderRigConfig, render_rig


def _timeit(fn: object, repeat: int = 20) -> float:
    assert callable(fn)
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def _mesh_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Each point's distance to the triangle mesh, by Open3D's ray-casting scene."""
    scene = o3d.t.geometry.RaycastingScene()
    legacy = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(vertices.astype(np.float64)),
        o3d.utility.Vector3iVector(faces.astype(np.int32)),
    )
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy))
    query = o3d.core.Tensor(points.astype(np.float32))  # type: ignore[call-overload]
    return np.asarray(scene.compute_distance(query).numpy())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=6, help="object scenes (1-3 objects each)")
    ap.add_argument("--seed", type=int, default=7)
    keep = "keep the rendered captures here (default: a temporary folder, removed after)"
    ap.add_argument("--workdir", type=Path, default=None, help=keep)
    args = ap.parse_args()
    if args.workdir is not None:  # kept, to look at
        _bench(args, args.workdir)
        return
    with tempfile.TemporaryDirectory(prefix="more-bench-fusion-") as name:  # removed after
        _bench(args, Path(name))


def _bench(args: argparse.Namespace, work: Path) -> None:
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    common: dict[str, Any] = dict(cameras=4, resolution="848x480", seed=args.seed, progress=False)
    board_cap, obj_cap = work / "board", work / "objects"
    render_rig(RenderRigConfig("board", board_cap, poses=20, **common))
    render_rig(RenderRigConfig("object", obj_cap, poses=args.frames, **common))
    rig_path = work / "rig.json"
    # The bench's own rig file: a rerun on the same --workdir solves it again.
    rig = run_rig(
        RigConfig(board_cap, board_cap / "board.yaml", rig_path, report=False, overwrite=True)
    )
    cams, poses = rig_cameras(read_rig(rig_path), str(rig_path))
    board_truth = open_capture(board_cap).ground_truth()
    assert board_truth is not None
    T_sim_world = np.asarray(board_truth["board_poses"][rig["residuals"]["world_frame"]])

    cap = open_capture(obj_cap)
    truth = cap.ground_truth()
    assert truth is not None
    rows: list[tuple[int, str, str, float | None, str]] = []
    timing_views = None
    for frame, objs in truth["objects"]["frames"].items():
        f = int(frame)
        for name, obj in objs.items():
            views = []
            for s in cap.serials:
                mask = cap.mask(s, f)
                assert mask is not None
                views.append((cams[s], poses[s], cap.depth(s, f), mask == obj["label"]))
            try:
                fused = fuse(views, FuseOptions())
            except Exception as exc:  # an object hidden behind another: say so, go on
                rows.append((f, name, obj["id"], None, str(exc)))
                continue
            timing_views = timing_views or views
            pts = transform_points_np(T_sim_world, fused.points.astype(np.float64))
            T = np.asarray(obj["T_world_obj"])
            mesh = A.load_rigid(obj["id"]).surface
            d = _mesh_distance(transform_points_np(T, np.asarray(mesh.vertices)),
                               np.asarray(mesh.faces), pts)  # fmt: skip
            rows.append((f, name, obj["id"], float(np.sqrt((d**2).mean())), ""))

    print(f"rig: {len(cams)} cameras, reprojection RMS {rig['residuals']['rms_px']:.3f} px\n")
    print("| frame | object | asset | RMS distance to true surface (mm) |")
    print("|---|---|---|---|")
    for f, name, asset, rms, why in rows:
        shown = f"{rms * 1e3:.2f}" if rms is not None else f"skipped: {why}"
        print(f"| {f} | {name} | {asset} | {shown} |")
    good = [float(r[3]) for r in rows if r[3] is not None]
    print(f"\nobjects fused: {len(good)}; mean RMS {1e3 * np.mean(good):.2f} mm, "
          f"max {1e3 * np.max(good):.2f} mm (goal <= 2 mm)")  # fmt: skip

    assert timing_views is not None
    t_fuse = _timeit(lambda: fuse(timing_views, FuseOptions()))
    cam0 = next(iter(cams.values()))
    intr = o3d.camera.PinholeCameraIntrinsic(
        cam0.width, cam0.height, cam0.K[0, 0], cam0.K[1, 1], cam0.K[0, 2], cam0.K[1, 2]
    )
    images = [o3d.geometry.Image(np.ascontiguousarray(v[2])) for v in timing_views]  # type: ignore[call-overload]

    def bare() -> None:
        for img in images:
            o3d.geometry.PointCloud.create_from_depth_image(img, intr, depth_scale=1000.0)

    t_o3d = _timeit(bare)
    threads = os.environ.get("OMP_NUM_THREADS", f"unset: {os.cpu_count()} cores")
    print(f"\nspeed (OpenMP threads: {threads}): fuse 4 x {cam0.width}x{cam0.height} -> 512 points "
          f"{t_fuse * 1e3:.1f} ms (goal <= 50 ms); bare Open3D create_from_depth_image on the "
          f"same 4 frames {t_o3d * 1e3:.1f} ms; ratio {t_fuse / t_o3d:.2f}")  # fmt: skip


if __name__ == "__main__":
    main()

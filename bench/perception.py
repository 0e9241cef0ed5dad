"""Real perception speed on 4 x 848x480 frames: align, segment, fuse, track.

    python bench/perception.py              # renders a 4-camera object scene (about 30 s)

The frames are a rendered object scene fed through software devices and the SDK's
syncer (``rs.software_device``), so ``rs.align`` runs on real SDK frame sets. Stages,
per frame set of 4 cameras:

- align: ``rs.align`` to colour and the numpy copies (the capture pipeline's step);
- segment: the geometric segmenter (crop, RANSAC, DBSCAN, masks in every view);
- fuse: masks -> ``calib.fusion.fuse`` (back-projection, outliers, FPS to 512);
- track: ``calib.fusion.Track.follow`` onto a next cloud: the object fused again from
  three of the cameras (other points of the same surface, as the next frame's fusion
  samples) and moved 3 mm, so ICP has no exact correspondences to start from.

The baseline, measured in the same run on the same frame sets: bare ``rs.align`` plus
Open3D ``PointCloud.create_from_depth_image`` of each aligned depth image.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import pyrealsense2 as rs

from more.calib.fusion import Track
from more.core.capture import open_capture
from more.real.perception import Perception
from more.real.realsense import VirtualDevice, _Aligner
from more.real.segment import GeometricSegmenter, View
from more.sim.render_rig import RenderRigConfig, render_rig


def _median_ms(fn: Callable[[], Any], repeat: int) -> float:
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(np.asarray(times)))


def _framesets(cap: Any, index: int) -> tuple[list[Any], list[Any]]:
    """One SDK frame set per camera (kept), from software devices fed the capture's frame."""
    devices, sets = [], []
    for s, cam in cap.cameras.items():
        sync = rs.syncer()
        dev = VirtualDevice(s, cam, 30, sync)
        got = None
        for n in range(2):  # frame 0 primes the syncer (it emits its first frame alone)
            dev.feed(n, cap.color(s, index), cap.depth(s, index), n * 1000 / 30, 0.0)
            ok, fs = sync.try_wait_for_frames(500)
            while ok:
                if fs.size() == 2:
                    fs.keep()
                    got = fs
                ok, fs = sync.try_wait_for_frames(50)
        assert got is not None, f"camera {s}: no paired frame set"
        devices.append(dev)
        sets.append(got)
    return devices, sets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--workdir", type=Path, default=None)
    args = ap.parse_args()
    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="more-bench-perception-"))
    render_rig(RenderRigConfig("object", work / "objects", cameras=4, poses=2,
                               resolution="848x480", seed=args.seed, progress=False))  # fmt: skip
    cap = open_capture(work / "objects")
    truth = cap.ground_truth()
    assert truth is not None
    poses = {s: np.asarray(c["T_world_cam"]) for s, c in truth["cameras"].items()}
    rig = {"cameras": {s: {**c.to_json(), "T_world_cam": poses[s].tolist()}
                       for s, c in cap.cameras.items()}}  # fmt: skip
    devices, sets = _framesets(cap, 0)
    serials = list(cap.cameras)
    aligner = _Aligner()
    align = rs.align(rs.stream.color)
    cam0 = cap.cameras[serials[0]]
    intr = o3d.camera.PinholeCameraIntrinsic(
        cam0.width, cam0.height, cam0.K[0, 0], cam0.K[1, 1], cam0.K[0, 2], cam0.K[1, 2]
    )

    def bare() -> None:
        for fs in sets:
            depth = align.process(fs).get_depth_frame()
            img = o3d.geometry.Image(np.asanyarray(depth.get_data()))
            o3d.geometry.PointCloud.create_from_depth_image(img, intr, depth_scale=1000.0)

    def aligned() -> list[Any]:
        return [aligner(fs) for fs in sets]

    frames = aligned()
    views = {
        s: View(cap.cameras[s], poses[s], f.colour, f.depth)
        for s, f in zip(serials, frames, strict=True)
    }
    seg = GeometricSegmenter()
    per = Perception(rig, seg)
    masks = seg.masks(views)
    from more.real.perception import fuse_masked

    cloud = fuse_masked(views, masks, per._fuse)
    # The next frame's cloud: other samples of the same surface (three of the four
    # views), moved; the same cloud moved would hand ICP exact correspondences.
    others = dict(list(views.items())[1:])
    moved = fuse_masked(others, masks, per._fuse) + np.array([0.003, 0.0, 0.0], np.float32)
    t_bare = _median_ms(bare, args.repeat)
    t_align = _median_ms(aligned, args.repeat)
    t_seg = _median_ms(lambda: seg.masks(views), args.repeat)
    t_fuse = _median_ms(lambda: fuse_masked(views, masks, per._fuse), args.repeat)
    first = Track.start(cloud)
    t_track = _median_ms(lambda: first.follow(moved), args.repeat)
    total = t_align + t_seg + t_fuse + t_track
    print(f"4 x {cam0.width}x{cam0.height} frames, median of {args.repeat} runs each\n")
    print("| stage | ms |")
    print("|---|---|")
    for name, t in (("align (rs.align + copies)", t_align), ("segment (geometric)", t_seg),
                    ("fuse (to 512 points)", t_fuse), ("track", t_track)):  # fmt: skip
        print(f"| {name} | {t:.1f} |")
    print(f"| **total** | **{total:.1f}** |")
    print(f"| bare rs.align + Open3D back-projection | {t_bare:.1f} |")
    print(f"\ntotal / bare = {total / t_bare:.2f}; goal: total <= 50 ms (20 Hz control)")
    for d in devices:
        d.close()


if __name__ == "__main__":
    main()

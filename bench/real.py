"""The real driver's control loop on the twin: latency and jitter.

    python bench/real.py                 # 200 periods at 20 Hz, 20 latency trials
    python bench/real.py --periods 400

Prints, measured in the same run on the arm's twin (sim/twin.py, at the SDK boundary)
with the real backend (real/arm.py: safety layer, unit conversion, every code checked):

- the time from an observation's return to the first waypoint reaching the SDK
  (``RealDriver.execute``: the planner's clip, the safety layer, FK read, conversion);
- the control loop's jitter at 20 Hz (``|interval - 50 ms|`` between consecutive
  ``set_servo_cartesian`` calls, wall clock) with the loop alone, and with the real
  perception (segmentation, fusion, tracking of four rendered 848x480 views, through
  the RealSense software devices) running flat out in another thread.
"""

from __future__ import annotations

import argparse
import threading
import time

import numpy as np

from more.plan.driver import Trajectory
from more.real import arm as A
from more.real.driver import RealDriver, RealDriverConfig
from more.real.perception import Perception
from more.real.realsense import FrameSet, VirtualSource
from more.real.segment import GeometricSegmenter
from more.sim import render as R
from more.sim.tasks import get_task
from more.sim.twin import TwinArm

HZ = 20.0


class Stamped:
    """Wraps the twin's servo call to stamp when each command reaches the SDK."""

    def __init__(self, twin: TwinArm) -> None:
        self.times: list[float] = []
        self._send = twin.set_servo_cartesian
        twin.set_servo_cartesian = self

    def __call__(self, *a: object, **k: object) -> int:
        self.times.append(time.perf_counter())
        return int(self._send(*a, **k))


class Latest:
    """A frame source that always has the one frame set (the loop, not the cameras)."""

    def __init__(self, fs: FrameSet) -> None:
        self.fs = fs

    def next(self) -> FrameSet:
        return self.fs

    def close(self) -> None:
        pass


def jitter(times: list[float]) -> np.ndarray:
    return np.abs(np.diff(times) - 1.0 / HZ) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=200)
    ap.add_argument("--latency-trials", type=int, default=20)
    args = ap.parse_args()

    cfg = A.XArmConfig(control_hz=HZ, realtime=True)
    rng = np.random.default_rng([0, 21])
    serials = [f"cam{k}" for k in range(4)]
    poses = R.sample_camera_poses(4, rng)
    cams = {s: R.d455_camera("848x480", "inverse_brown_conrady", rng) for s in serials}
    rig = {"world": "robot", "cameras": {s: {**cams[s].to_json(), "T_world_cam": P.tolist()}
                                         for s, P in zip(serials, poses, strict=True)}}  # fmt: skip
    with TwinArm(get_task("push-box"), seed=0, T_flange_tool=cfg.T_flange_tool) as twin:
        for s, P in zip(serials, poses, strict=True):
            twin.add_camera(s, cams[s], P)
        with VirtualSource(cams, twin.render, fps=30) as src:
            frameset = src.next()
        perception = Perception(rig, GeometricSegmenter())
        perception.observe(frameset)
        stamped = Stamped(twin)
        with A.XArm(twin, cfg) as arm:
            driver = RealDriver(arm, Latest(frameset), perception.observe,
                                lambda T, w: np.repeat(T[None, :3, 3], 100, axis=0),
                                RealDriverConfig(lockstep=True))  # fmt: skip
            # Observation -> first waypoint at the SDK.
            lat = []
            for k in range(args.latency_trials):
                driver.observe()
                t0 = time.perf_counter()
                n = len(stamped.times)
                P = driver.pose.copy()
                P[1, 3] += 0.004 * (1 if k % 2 else -1)
                driver.execute(Trajectory(P[None], None))
                lat.append((stamped.times[n] - t0) * 1e3)

            def circle() -> Trajectory:
                c = driver.pose.copy()
                a = np.linspace(0, 2 * np.pi, args.periods)
                P = np.repeat(c[None], args.periods, axis=0)
                P[:, 0, 3] += 0.02 * (np.cos(a) - 1.0)
                P[:, 1, 3] += 0.02 * np.sin(a)
                return Trajectory(P, None)

            rows = []
            for label, busy in (("loop alone", False), ("with perception", True)):
                stop = threading.Event()
                runs = [0]

                def perceive(stop: threading.Event = stop, runs: list[int] = runs) -> None:
                    while not stop.is_set():
                        perception.observe(frameset)
                        runs[0] += 1

                worker = threading.Thread(target=perceive, daemon=True)
                if busy:
                    worker.start()
                n = len(stamped.times)
                t0 = time.perf_counter()
                driver.execute(circle())
                took = time.perf_counter() - t0
                stop.set()
                if busy:
                    worker.join()
                j = jitter(stamped.times[n:])
                rows.append((label, j, runs[0] / took))
    print("\nobservation -> first waypoint at the SDK (ms), "
          f"{args.latency_trials} trials: p50 {np.percentile(lat, 50):.2f}, "
          f"p95 {np.percentile(lat, 95):.2f}, max {max(lat):.2f}")  # fmt: skip
    print(
        f"\n| 20 Hz control loop, {args.periods} periods | jitter p50 (ms) | p95 | max | "
        "perception (obs/s) |"
    )
    print("|---|---|---|---|---|")
    for label, j, rate in rows:
        print(
            f"| {label} | {np.percentile(j, 50):.2f} | {np.percentile(j, 95):.2f} | "
            f"{j.max():.2f} | {rate:.1f} |"
        )


if __name__ == "__main__":
    main()

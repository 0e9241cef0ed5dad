"""Data-generation throughput: episodes per minute per core, and pipeline overhead.

    python bench/datagen.py                 # all regimes and backends, 8 episodes each
    python bench/datagen.py --episodes 16 --regimes rigid_np --repeats 5

For each regime and backend it simulates episodes in one process (one core) with
the asset cache warm, and prints:

- ep/min/core: attempts per minute, whole pipeline (scene build, settle, planning,
  stepping, point tracking, checks), one process;
- kept/min/core: the episodes that pass the checks per minute, the rate a dataset
  grows at (a discarded attempt costs its time; ``more sim generate`` draws another);
- physics s/ep: wall time inside ``Scene.step`` alone, measured in the same run;
- pipeline/physics: the ratio of the two (the project's goal: <= 1.25, docs/scale.md);
- setup ms/ep: building each episode's fresh world and its bodies (the simulator's reset
  and collision shapes), the same run; (physics + setup) / physics is the floor
  that pipeline/physics could reach with no Python at all around the simulator;
- write ms/ep: the HDF5 shard write of those episodes, also the same run.

Each case runs its episodes ``--repeats`` times and shows the pass whose ratio
is the median (physics and pipeline from that same pass).

A cold asset cache (first use of an object: hull, tetgen, FPS of its surface
samples) is reported separately, since it is paid once per object and machine.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from more.core.episode import Episode, write_shard
from more.sim import assets as A
from more.sim.generate import EpisodeSpec, StepTimer, simulate_episode

CASES = (
    ("rigid_np", "pybullet"),
    ("rigid_np", "sapien"),
    ("deform_np", "pybullet"),
    ("deform_p", "pybullet"),
)


def _timed_pass(spec: EpisodeSpec, episodes: int) -> tuple[float, StepTimer, list[Episode]]:
    timer = StepTimer()
    kept: list[Episode] = []
    t0 = time.perf_counter()
    for j in range(episodes):
        r = simulate_episode(spec, j, 0, timer)
        if isinstance(r, Episode):
            kept.append(r)
    return time.perf_counter() - t0, timer, kept


def bench_case(regime: str, backend: str, episodes: int, repeats: int = 3) -> dict[str, float]:
    spec = EpisodeSpec(regime, backend, 0, 24, 512, 100, 20.0, "all")
    for j in range(episodes):  # warm the asset cache for exactly these episodes
        simulate_episode(spec, j)
    # The same episodes ``repeats`` times; the pass with the median ratio is
    # reported, since on a shared machine one pass's ratio moves by +-0.2.
    passes = sorted(
        (_timed_pass(spec, episodes) for _ in range(repeats)),
        key=lambda p: p[0] / p[1].physics_s,
    )
    total, timer, kept = passes[len(passes) // 2]
    with tempfile.TemporaryDirectory() as tmp:
        t1 = time.perf_counter()
        write_shard(Path(tmp) / "shard-00000.h5", kept)
        write_s = time.perf_counter() - t1
    pipeline = total + write_s
    return {
        "episodes": episodes,
        "kept": len(kept),
        "ep_per_min_core": 60.0 * episodes / pipeline,
        "kept_per_min_core": 60.0 * len(kept) / pipeline,
        "physics_s_per_ep": timer.physics_s / episodes,
        "pipeline_s_per_ep": pipeline / episodes,
        "ratio": pipeline / timer.physics_s,
        "setup_ms_per_ep": 1000.0 * timer.setup_s / episodes,
        "floor": (timer.physics_s + timer.setup_s) / timer.physics_s,
        "write_ms_per_ep": 1000.0 * write_s / max(len(kept), 1),
        "steps_per_ep": timer.steps / episodes,
    }


def cold_asset_cost() -> dict[str, float]:
    import os

    saved = os.environ.get("MORE_CACHE_DIR")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["MORE_CACHE_DIR"] = tmp
        A.load_rigid.cache_clear()
        A.load_deform.cache_clear()
        A.canonical_samples.cache_clear()
        t0 = time.perf_counter()
        for i in A.RIGID_IDS[:20]:
            A.canonical_samples(i, 512)
        rigid = (time.perf_counter() - t0) / 20
        t0 = time.perf_counter()
        for i in A.DEFORM_IDS:
            A.canonical_samples(i, 512)
        deform = (time.perf_counter() - t0) / len(A.DEFORM_IDS)
    if saved is None:
        os.environ.pop("MORE_CACHE_DIR", None)
    else:
        os.environ["MORE_CACHE_DIR"] = saved
    return {"rigid_s": rigid, "deform_s": deform}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--regimes", nargs="*", default=None)
    ap.add_argument("--repeats", type=int, default=3, help="timed passes; the median is shown")
    args = ap.parse_args()
    rows = [
        (r, b, bench_case(r, b, args.episodes, args.repeats))
        for r, b in CASES
        if args.regimes is None or r in args.regimes
    ]
    head = (
        f"{'regime':<10} {'backend':<9} {'eps':>4} {'kept':>4} {'ep/min/core':>11} "
        f"{'kept/min/core':>13} "
        f"{'physics s/ep':>12} {'pipeline s/ep':>13} {'pipe/phys':>9} {'setup ms/ep':>11} "
        f"{'floor':>5} {'write ms/ep':>11} "
        f"{'steps/ep':>8}"
    )
    print(head)
    print("-" * len(head))
    for r, b, m in rows:
        print(
            f"{r:<10} {b:<9} {m['episodes']:>4} {m['kept']:>4} {m['ep_per_min_core']:>11.1f} "
            f"{m['kept_per_min_core']:>13.1f} "
            f"{m['physics_s_per_ep']:>12.4f} {m['pipeline_s_per_ep']:>13.4f} "
            f"{m['ratio']:>9.2f} {m['setup_ms_per_ep']:>11.2f} {m['floor']:>5.2f} "
            f"{m['write_ms_per_ep']:>11.2f} {m['steps_per_ep']:>8.0f}"
        )
    cold = cold_asset_cost()
    print(
        f"\ncold asset cache, paid once per object: rigid {cold['rigid_s']:.3f} s, "
        f"deformable {cold['deform_s']:.3f} s (tetgen + FPS)"
    )


if __name__ == "__main__":
    main()

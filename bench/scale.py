"""Scale-out: episodes per minute on each executor with 1 and 2 workers, in one run.

    python bench/scale.py                  # deform_np, 8 episodes per case, 3 rounds (~10 min)
    python bench/scale.py --regime rigid_np --episodes 32 --repeats 1

Each case generates the same small dataset (same seed, shards of ``--shard-size``
episodes) into a fresh folder through :func:`more.sim.generate.generate` and times the
whole call. The cases run in rounds, every case once per round: each Ray case beside the
processes case of the same worker count (Ray first in every other round), and the
blocks rotated a place each round, so that a slow spell of a shared machine (or one
that slows under sustained load) falls on all of them and the two executors are
compared minutes apart at most. Each case's time is its median over the rounds,
printed with its range:

- in-process (``--workers 1``; its caches warm from the warm-up: a reference, in no
  ratio), local processes (1 and 2 spawned processes, spawn included: ``--workers 2``
  spawns two, and the 1-process row is the same executor with one, since ``--workers
  1`` runs in-process), Ray local (1 and 2 CPUs; a fresh instance for every case, so
  its workers start cold as the spawned processes do; its start-up, the median over the
  cases, is printed apart since a cluster pays it once per session);
- ep/min: episodes / wall time; speed-up: the 2-worker rate over the 1-worker rate
  of the same executor (medians); Ray overhead: in each round, Ray's wall time over
  that of the local processes case at the same worker count, which runs right
  before or after it, minus one; the median of the rounds, each round's printed
  below the table (goals: <= 10 % on deformable regimes, and 2 workers >= 1.8x one);
- every case's episodes are compared with the in-process case's: every array bit for
  bit, and the ids, parameters and seeds;
- last, the rigid regime's pipeline-to-physics ratio (``bench/datagen.py``'s case).

The asset cache is warmed first (a throw-away in-process run of the same episodes),
and the load average is printed before and after: the cores may be shared.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from more.core.episode import list_shards, read_shard
from more.sim.generate import GenerateConfig, generate

if not __package__:  # run as a script (python bench/scale.py): bench.datagen from the root
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _config(out: Path, args: argparse.Namespace, **kw: object) -> GenerateConfig:
    return GenerateConfig(regime=args.regime, episodes=args.episodes, out=out, seed=args.seed,
                          shard_size=args.shard_size, progress=False, **kw)  # fmt: skip


def _arrays(folder: Path) -> list[tuple[Any, ...]]:
    """Each episode's arrays and what it was drawn from, in shard order."""
    return [
        (e.object_points, e.tool_points, e.tool_poses, e.object_id, e.tool_id, e.params, e.seed)
        for p in list_shards(folder)
        for e in read_shard(p)
    ]


def _same(a: tuple[Any, ...], b: tuple[Any, ...]) -> bool:
    return all(
        np.array_equal(x, y) if isinstance(x, np.ndarray) or isinstance(y, np.ndarray) else x == y
        for x, y in zip(a, b, strict=True)
    )


@dataclass
class Case:
    wall: float
    episodes: int
    arrays: list[tuple[Any, ...]]


def _median(cs: list[Case]) -> Case:
    """The median wall time of a case's rounds (its first round's arrays)."""
    return Case(float(np.median([c.wall for c in cs])), cs[0].episodes, cs[0].arrays)


@contextlib.contextmanager
def _one_process() -> Iterator[None]:
    """``generate`` on one spawned process (``--workers 1`` would run in this one)."""
    from more.core.executor import LocalProcesses
    from more.sim import generate as G

    made = G.make_executor
    G.make_executor = lambda workers=0, ray=None: LocalProcesses(1)
    try:
        yield
    finally:
        G.make_executor = made


def _case(root: Path, name: str, args: argparse.Namespace, **kw: object) -> Case:
    out = root / name
    spawn_one = bool(kw.pop("spawn_one", False))
    t0 = time.perf_counter()
    with _one_process() if spawn_one else contextlib.nullcontext():
        res = generate(_config(out, args, **kw))
    wall = time.perf_counter() - t0
    arrays = _arrays(out)
    shutil.rmtree(out)
    return Case(wall, res.episodes_written, arrays)


def _round_order(cases: list[Any], k: int) -> list[Any]:
    """Round ``k``'s order: each Ray case right beside the processes case of its worker
    count, Ray first in every other round, and the in-process case and the two pairs
    rotated by one place a round. This machine's speed drifts by 10-20 % over minutes,
    more than the overhead measured, so the overhead is read within each pair."""
    inproc, p1, p2, r1, r2 = cases
    pairs = [[p1, r1], [p2, r2]] if k % 2 == 0 else [[r1, p1], [r2, p2]]
    blocks = [[inproc], *pairs]
    blocks = blocks[k % 3 :] + blocks[: k % 3]
    return [c for b in blocks for c in b]


def _per_round(runs: dict[tuple[str, int], list[Case]], a: tuple[str, int],
               b: tuple[str, int]) -> list[float]:  # fmt: skip
    """Each round's wall time of case ``a`` over case ``b``'s."""
    return [x.wall / y.wall for x, y in zip(runs[a], runs[b], strict=True)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--regime", default="deform_np")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shard-size", type=int, default=1,
                    help="episodes per shard: the unit of work a worker takes")  # fmt: skip
    ap.add_argument("--repeats", type=int, default=3, help="rounds of every case")
    ap.add_argument("--ratio-episodes", type=int, default=8,
                    help="rigid episodes for the pipeline/physics ratio (0: skip)")  # fmt: skip
    args = ap.parse_args()
    load0 = os.getloadavg()
    cases: list[tuple[str, int, dict[str, Any]]] = [
        ("in-process", 1, {"workers": 1}),
        ("processes", 1, {"workers": 1, "spawn_one": True}),
        ("processes", 2, {"workers": 2}),
        ("ray", 1, {"workers": 1, "ray": "local"}),
        ("ray", 2, {"workers": 2, "ray": "local"}),
    ]
    runs: dict[tuple[str, int], list[Case]] = {(ex, n): [] for ex, n, _ in cases}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        generate(_config(root / "warm", args))
        warm = time.perf_counter() - t0
        import ray

        starts = []
        for k in range(args.repeats):
            for ex, n, kw in _round_order(cases, k):
                if ex == "ray":  # a fresh instance per case: its workers start cold
                    t0 = time.perf_counter()
                    ray.init(address="local", num_cpus=2, include_dashboard=False,
                             configure_logging=False, log_to_driver=False,
                             object_store_memory=256 * 1024**2,
                             _node_ip_address="127.0.0.1")  # fmt: skip
                    starts.append(time.perf_counter() - t0)
                try:
                    runs[(ex, n)].append(_case(root, f"{ex}{n}-{k}", args, **dict(kw)))
                finally:
                    ray.shutdown()
        ray_start = float(np.median(starts))
    rows = [(ex, n, _median(runs[(ex, n)])) for ex, n, _ in cases]
    ref = rows[0][2].arrays
    wall = {(ex, n): r.wall for ex, n, r in rows}
    head = f"{'executor':<11} {'workers':>7} {'episodes':>8} {'wall s':>8} {'range s':>11} " \
           f"{'ep/min':>7} {'speed-up':>8} {'vs processes':>12} {'arrays':>7}"  # fmt: skip
    print(f"{args.regime}, {args.episodes} episodes per case, shards of {args.shard_size}, "
          f"median of {args.repeats} round(s); warm-up (cold asset cache) {warm:.1f} s; "
          f"Ray start {ray_start:.1f} s (median of its starts)")  # fmt: skip
    print(head)
    print("-" * len(head))
    per_round = {n: _per_round(runs, ("ray", n), ("processes", n)) for n in (1, 2)}
    for ex, n, r in rows:
        speed = f"{wall[(ex, 1)] / r.wall:.2f}x" if n == 2 else ""
        over = f"{100 * (float(np.median(per_round[n])) - 1):+.1f} %" if ex == "ray" else ""
        same = all(
            len(c.arrays) == len(ref)
            and all(_same(a, b) for a, b in zip(c.arrays, ref, strict=True))
            for c in runs[(ex, n)]
        )
        lo, hi = min(c.wall for c in runs[(ex, n)]), max(c.wall for c in runs[(ex, n)])
        print(f"{ex:<11} {n:>7} {r.episodes:>8} {r.wall:>8.1f} {f'{lo:.1f}-{hi:.1f}':>11} "
              f"{60 * r.episodes / r.wall:>7.1f} {speed:>8} {over:>12} "
              f"{'same' if same else 'DIFFER':>7}")  # fmt: skip
    print("\nRay's overhead round by round (Ray's wall time over that of the processes "
          "case run beside it, minus one; the column above is their median):")  # fmt: skip
    for n, per in per_round.items():
        print(f"  {n} worker(s): " + ", ".join(f"{100 * (x - 1):+.1f} %" for x in per))
    if args.ratio_episodes:
        from bench.datagen import bench_case

        m = bench_case("rigid_np", "pybullet", args.ratio_episodes)
        print(f"\nrigid_np pybullet, {args.ratio_episodes} episodes: pipeline/physics "
              f"{m['ratio']:.2f} ({m['pipeline_s_per_ep']:.3f} s vs "
              f"{m['physics_s_per_ep']:.3f} s per episode; "
              f"{m['ep_per_min_core']:.0f} ep/min/core); its floor, the physics and "
              f"each episode's fresh world alone: {m['floor']:.2f}")  # fmt: skip
    load1 = os.getloadavg()
    before, after = (" ".join(f"{x:.2f}" for x in la) for la in (load0, load1))
    print(f"load average (1, 5, 15 min): before {before}, after {after}; "
          f"{os.cpu_count()} cores")  # fmt: skip


if __name__ == "__main__":
    main()

"""The float32 replan with torch's large CPU tensors on huge pages and without, in paired processes.

    python bench/huge_pages.py                       # small and tiny, 6 rounds (~8 min)
    python bench/huge_pages.py --sizes small --rounds 4 --pinned

torch puts CPU tensors of 2 MiB and more on transparent huge pages when
``THP_MEM_ALLOC_ENABLE=1`` is in its environment, which it reads once, at a process's
first CPU allocation: so the two arms run in child processes, one with
``THP_MEM_ALLOC_ENABLE=1`` and one with ``0``. The toolkit leaves it to the user
(docs/model.md, Speed, has this machine's figures); this bench says whether it pays
on another. Each child makes ``bench/mpc.py``'s replan (48 push candidates x 10 steps
on push-box, fresh weights, traced, 2 torch threads) a few times to warm up, then
``--replans`` times, and reports the median replan, the CPU time in user and kernel
mode, and the minor page faults, per replan (``getrusage``).

The machine's speed drifts by 20-50 % over minutes, more than the effect measured,
so the arms are compared in pairs: in each round the two children run one after the
other, in alternating order (the planner's own two threads on the two cores), or with
``--pinned`` at the same time, each on a core of its own (``taskset``; the cores swap
every round), so that a drift falls on both. The table gives each arm's median over
the rounds and the median of the per-round ratios, each round's printed below it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

if not __package__:  # run as a script (python bench/huge_pages.py): bench.mpc from the root
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def child(sizes: list[str], replans: int, threads: int) -> dict[str, dict[str, float]]:
    import torch

    from bench.mpc import H, replan_inputs
    from more.model.config import model_config
    from more.model.world_model import build_model
    from more.plan import mpc as M

    torch.set_num_threads(threads)
    hist, cands, goal, cfg = replan_inputs()
    out = {}
    for size in sizes:
        torch.manual_seed(0)
        model = build_model(model_config(size, "more"))
        pred = M.ModelPredictor(model, H)
        pred.route = 0

        def replan(pred: M.ModelPredictor = pred) -> None:
            M.choose(M.cost(pred.predict(hist, cands), goal, cands, cfg))

        for _ in range(3):  # the second call records the trace
            replan()
        r0, times = resource.getrusage(resource.RUSAGE_SELF), []
        for _ in range(replans):
            t0 = time.perf_counter()
            replan()
            times.append(time.perf_counter() - t0)
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        out[size] = {
            "replan_s": float(np.median(times)),
            "user_s": (r1.ru_utime - r0.ru_utime) / replans,
            "sys_s": (r1.ru_stime - r0.ru_stime) / replans,
            "faults": (r1.ru_minflt - r0.ru_minflt) / replans,
        }
    return out


def _command(args: argparse.Namespace, core: int | None) -> list[str]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", "--sizes", *args.sizes,
           "--replans", str(args.replans), "--threads", str(args.threads)]  # fmt: skip
    return ["taskset", "-c", str(core), *cmd] if core is not None else cmd


def _start(args: argparse.Namespace, on: bool, core: int | None) -> subprocess.Popen[str]:
    """A child with torch's switch on or off, on ``core`` (or any)."""
    env = {**os.environ, "THP_MEM_ALLOC_ENABLE": "1" if on else "0"}
    return subprocess.Popen(_command(args, core), env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip


def _read(proc: subprocess.Popen[str]) -> dict[str, dict[str, float]]:
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"a child failed (exit {proc.returncode}): {err.strip()[-500:]}")
    result: dict[str, dict[str, float]] = json.loads(out.strip().splitlines()[-1])
    return result


def round_pair(args: argparse.Namespace, r: int) -> dict[bool, dict[str, dict[str, float]]]:
    """One round: both arms, in turn (alternating order) or at once on two cores."""
    order = (True, False) if r % 2 == 0 else (False, True)
    if args.pinned:
        procs = {on: _start(args, on, k) for k, on in enumerate(order)}
        return {on: _read(p) for on, p in procs.items()}
    return {on: _read(_start(args, on, None)) for on in order}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["small", "tiny"])
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--replans", type=int, default=4, help="timed replans per child")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--pinned", action="store_true", help="both arms at once, a core each")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args.sizes, args.replans, args.threads)))
        return
    if args.pinned and (shutil.which("taskset") is None or (os.cpu_count() or 1) < 2):
        raise SystemExit("--pinned needs taskset and two cores")
    rounds = []
    for r in range(args.rounds):
        rounds.append(round_pair(args, r))
        print(f"round {r + 1}/{args.rounds} done", file=sys.stderr, flush=True)
    how = "at once, a core each" if args.pinned else "in turn, alternating order"
    print(f"{args.rounds} rounds of paired children ({how}); {args.replans} replans each, "
          f"{args.threads} torch threads; load average "
          f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}\n")  # fmt: skip
    print("| size | huge pages | replan (s) | user s / replan | kernel s / replan | "
          "page faults / replan | on / off, median of rounds |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    per_round = {}
    for size in args.sizes:
        ratios = [x[True][size]["replan_s"] / x[False][size]["replan_s"] for x in rounds]
        per_round[size] = ratios
        for on in (True, False):
            m = {k: float(np.median([x[on][size][k] for x in rounds])) for k in rounds[0][on][size]}
            ratio = f"{np.median(ratios):.3f}" if on else ""
            print(f"| {size} | {'on' if on else 'off'} | {m['replan_s']:.3f} | {m['user_s']:.2f} | "
                  f"{m['sys_s']:.3f} | {m['faults']:.0f} | {ratio} |")  # fmt: skip
    print("\non / off round by round:")
    for size, ratios in per_round.items():
        faster = sum(x < 1.0 for x in ratios)
        print(f"  {size}: " + ", ".join(f"{x:.3f}" for x in ratios)
              + f" ({faster} of {len(ratios)} faster on)")  # fmt: skip


if __name__ == "__main__":
    main()

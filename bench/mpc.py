"""MPC replan latency on this machine, and batched against sequential candidate rollout.

    python bench/mpc.py                  # tiny and small, 2 threads
    python bench/mpc.py --sizes tiny --threads 1 --no-sequential
    python bench/mpc.py --device cuda    # the planner runs where the model is
    python bench/mpc.py --precisions bf16

One replan is what the executor does before each executed push: 48 push
candidates (16 contacts x 3 directions) on a push-box observation, each rolled out
over the push's 10 waypoints (480 next-cloud predictions), the Chamfer cost of
every step, and the choice. "batched" rolls the candidates out together (in
``ModelPredictor``'s chunks of 24) as the planner does, with its traced steps
(``more.model.traced``), after the replans that record them; "eager" is the same
without the traces; "MKL linear" is "batched" with the
float32 linear layers on MKL, as torch runs them, instead of oneDNN
(``more.model.encoders.linear``); the three alternate in each of ``--repeats`` rounds
and each shows its median; "sequential" rolls them out one
candidate at a time, as a planner without batching would. Weights are freshly
initialised: speed does not depend on them.
"FLOP floor" is the replan's matmul FLOPs (``torch.utils.flop_counter``) at the
dense matmul rate of the row's precision, measured in the same run (in float32 on a
CPU the fastest of torch's, oneDNN's and oneDNN's one per thread side by side, see
bench/model.py): no replan can be faster than that. ``bf16`` rows run the network
under bfloat16 autocast (geometry and the Chamfer cost stay float32; see
``more.model.device``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from more.model import encoders
from more.model.config import model_config
from more.model.device import DEVICE_HELP, PRECISION_DTYPES, PRECISIONS, resolve_device
from more.model.world_model import build_model, count_parameters
from more.plan import mpc as M
from more.sim.driver import SimDriver, SimDriverConfig
from more.sim.tasks import get_task

if not __package__:  # run as a script (python bench/mpc.py): bench.model from the root
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

H = 8


def _time(fn: Callable[[], object], repeats: int) -> float:
    """Median seconds of ``fn()`` over ``repeats`` calls, after one warm-up."""
    return _time_alternating({"": fn}, repeats)[""]


def _time_alternating(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median seconds of each ``fns[k]()`` over ``repeats`` rounds, after one warm-up
    each; a round calls every one in turn, so a drift of this machine's speed over the
    run reaches each of them alike (this VM's replan moved 0.46-0.94 s from one minute
    to the next)."""
    for f in fns.values():
        f()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


def replan_inputs() -> tuple[np.ndarray, M.Candidates, np.ndarray, M.MPCConfig]:
    """One replan's inputs: a push-box history at rest (``H`` frames), its 48 push
    candidates, a goal 3 cm along x, and the planner's config."""
    with SimDriver(SimDriverConfig(get_task("push-box"), 0)) as d:
        obs = d.observe()
        cfg = M.MPCConfig()
        rng = np.random.default_rng(0)
        cands = M.push_candidates(obs.object_points, obs.tool_pose, d.tool_points_at, cfg, H, rng)
    goal = obs.object_points + np.array([0.03, 0.0, 0.0], np.float32)
    return np.repeat(obs.object_points[None], H, axis=0), cands, goal, cfg


def replan_flops(pred: M.ModelPredictor, hist: np.ndarray, cands: M.Candidates) -> int:
    """Matmul FLOPs of one rollout of ``cands``, counted with the chunks in turn on this
    thread: ``FlopCounterMode`` sees only the thread it was entered in, and on a CPU
    with several threads ``ModelPredictor`` runs its chunks on others (it read 0); and
    with the linear layers on MKL: it counts ``aten`` products only."""
    with (
        M.intra_op_threads(1),
        encoders.onednn_linear(False),
        FlopCounterMode(display=False) as counter,
    ):
        pred.predict(hist, cands)
    return int(counter.get_total_flops())


def main() -> None:
    from bench.model import dense_matmul_rates, describe_rates

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=["tiny", "small"])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="auto", help=DEVICE_HELP)
    ap.add_argument("--precisions", nargs="+", default=list(PRECISIONS), choices=PRECISIONS)
    ap.add_argument("--no-sequential", action="store_true", help="skip the slow sequential column")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)

    hist, cands, goal, cfg = replan_inputs()
    b, steps = cands.poses.shape[:2]
    dense = {p: dense_matmul_rates(device, PRECISION_DTYPES[p]) for p in args.precisions}
    peaks = {p: max(r.values()) for p, r in dense.items()}
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    rates = describe_rates(dense) + " (the floor: the fastest)"
    print(f"{b} candidates x {steps} steps = {b * steps} predictions per replan; {device}, "
          f"{args.threads} thread(s), load average {load}; "
          f"dense matmul GFLOP/s: {rates}\n")  # fmt: skip
    print("| size | precision | params | replan, batched (s) | eager (s) | MKL linear (s) | "
          "FLOP floor (s) | replan, sequential (s) | batched / sequential |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for size in args.sizes:
        torch.manual_seed(0)
        model = build_model(model_config(size, "more")).to(device)
        for precision in args.precisions:
            model.precision = precision
            pred = M.ModelPredictor(model, H)
            plain = M.ModelPredictor(model, H, trace=False)
            pred.route = plain.route = 0
            floor = replan_flops(plain, hist, cands) / peaks[precision]

            def replan(sequential: bool, pred: M.ModelPredictor = pred) -> None:
                preds = pred.predict(hist, cands, sequential=sequential)
                M.choose(M.cost(preds, goal, cands, cfg))

            def on_mkl() -> None:
                with encoders.onednn_linear(False):  # traces of their own (a key holds the switch)
                    replan(False)

            def eager_replan(p: M.ModelPredictor = plain) -> None:
                replan(False, p)

            paths: dict[str, Callable[[], object]] = {
                "traced": lambda: replan(False),
                "eager": eager_replan,
            }
            if precision == "fp32" and device.type == "cpu" and encoders.ONEDNN_LINEAR:
                paths["mkl"] = on_mkl
            for f in paths.values():
                f()  # records the traces (a key is traced on its second call)
            medians = _time_alternating(paths, args.repeats)
            fast, eager = medians["traced"], medians["eager"]
            mkl_s = f"{medians['mkl']:.2f}" if "mkl" in medians else "—"
            if args.no_sequential:
                slow_s = ratio = "—"
            else:
                slow = _time(lambda: replan(True), max(1, args.repeats - 1))
                slow_s, ratio = f"{slow:.2f}", f"{fast / slow:.2f}"
            print(f"| {size} | {precision} | {count_parameters(model) / 1e6:.2f} M | {fast:.2f} | "
                  f"{eager:.2f} | {mkl_s} | {floor:.2f} | {slow_s} | {ratio} |")  # fmt: skip


if __name__ == "__main__":
    main()

"""World-model inference speed on this machine: predictions/s, FLOPs and matmul efficiency.

    python bench/model.py                 # tiny and small on the CPU
    python bench/model.py --sizes base    # any sizes; paper-1b runs only on a GPU
    python bench/model.py --precisions bf16

For each size: one "prediction" is one next-cloud forward pass of MoRE (512
object points, 100 tool points, history 8). It prints predictions/s at batch 1
and at batch 48, the FLOPs of one prediction (``torch.utils.flop_counter``,
which counts matmuls and convolutions, so FPS and pointwise ops are left out),
the achieved FLOP rate, and that rate as a fraction of a dense matmul's rate in the
row's precision (float32, or bfloat16 for ``bf16``: the layers under autocast,
geometry in float32), measured in the same run: timed in every round beside the rows,
each row's fraction the median over the rounds of its rate against that round's matmul.
In float32 on a CPU the dense matmul is timed twice, as torch's ``a @ b`` (MKL) and as
oneDNN's, and the faster is the rate.

"path": ``gate`` is the model's own forward (the gate routes); ``route, traced`` is
the planner's step, a route fixed by its probes, run as a TorchScript trace
(``more.model.traced``; on a CPU, and its FLOPs are those of the same step without
the gate); ``route, traced, MKL`` is that step with its float32 linear layers on
MKL, as torch runs them, instead of oneDNN (``more.model.encoders.linear``). The rows of
one size and precision are timed in alternating rounds (``--rounds``, 3), each row its
median.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from more.model import encoders
from more.model.config import model_config
from more.model.device import DEVICE_HELP, PRECISION_DTYPES, PRECISIONS, resolve_device
from more.model.traced import FixedRoute
from more.model.world_model import Prediction, WorldModel, build_model, count_parameters


def _inputs(b: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    obj = torch.randn(b, 8, 512, 3, generator=g) * 0.04
    tool = torch.randn(b, 9, 100, 3, generator=g) * 0.01 + 0.08
    return obj.to(device), tool.to(device)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _rate(fn: object, device: torch.device, min_seconds: float = 1.5) -> float:
    """Calls per second of ``fn()``, after one warm-up call."""
    assert callable(fn)
    fn()
    _sync(device)
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        _sync(device)
        dt = time.perf_counter() - t0
        if dt >= min_seconds and n >= 2:
            return n / dt


DENSE_N = 1024
"""The dense matmul's size."""


def dense_matmuls(
    device: torch.device, dtype: torch.dtype, n: int = DENSE_N
) -> dict[str, Callable[[], object]]:
    """A dense ``n x n`` matmul in ``dtype`` (``2 n^3`` FLOPs a call): torch's ``a @ b``
    and, in float32 on a CPU, oneDNN's (call it under ``inference_mode``). torch sends a
    float32 matmul to MKL, whose sgemm on an AMD CPU ran at half of oneDNN's rate
    (``more.model.encoders.linear``, which the model uses for that reason); the faster of
    the two is the rate a model's FLOPs are held against."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    calls: dict[str, Callable[[], object]] = {"torch": lambda: a @ b}
    if device.type == "cpu" and dtype == torch.float32 and encoders.ONEDNN_LINEAR:
        bt = b.t().contiguous()
        calls["oneDNN"] = lambda: encoders.linear(a, bt)
    return calls


def dense_matmul_rates(
    device: torch.device, dtype: torch.dtype, n: int = DENSE_N, min_seconds: float = 1.5
) -> dict[str, float]:
    """FLOP/s of each of :func:`dense_matmuls`."""
    with torch.inference_mode():
        return {
            k: _rate(f, device, min_seconds) * 2 * n**3
            for k, f in dense_matmuls(device, dtype, n).items()
        }


def describe_rates(dense: dict[str, dict[str, float]]) -> str:
    """``dense_matmul_rates`` per precision as one line, in GFLOP/s."""
    return "; ".join(
        f"{p} " + ", ".join(f"{k} {v / 1e9:.1f}" for k, v in r.items()) for p, r in dense.items()
    )


def _flops(step: Callable[[torch.Tensor, torch.Tensor], object], device: torch.device) -> int:
    """Matmul FLOPs of one prediction of ``step``, with the linear layers on MKL:
    ``FlopCounterMode`` counts ``aten`` products only, not oneDNN's. Under
    ``inference_mode``, as the timed calls run: with gradients on, the attention
    dispatches to a fused CPU kernel that the counter has no formula for (it read about
    8 % fewer FLOPs, every attention product left out)."""
    obj, tool = _inputs(1, device)
    with (
        torch.inference_mode(),
        encoders.onednn_linear(False),
        FlopCounterMode(display=False) as counter,
    ):
        step(obj, tool)
    return int(counter.get_total_flops())


def bench(size: str, device: torch.device, precision: str, rounds: int = 3) -> list[str]:
    # Seeded: on fresh weights the gate's argmax picks an expert at random, and the
    # experts' heads differ in FLOPs (a tiny gate forward read 74.8 or 70.3 MFLOP).
    torch.manual_seed(0)
    model = build_model(model_config(size)).to(device).eval()
    assert isinstance(model, WorldModel)
    model.precision = precision
    fixed = FixedRoute(model)

    def routed(o: torch.Tensor, t: torch.Tensor, m: Callable[..., Prediction]) -> Prediction:
        labels = torch.zeros(o.shape[0], dtype=torch.long, device=o.device)
        return m(o, t, "label", labels, False)

    def mkl(step: Callable[..., Prediction], o: torch.Tensor, t: torch.Tensor) -> Prediction:
        with encoders.onednn_linear(False):  # a trace key of its own
            return step(o, t, fixed)

    paths: list[tuple[str, Callable[..., object], int, tuple[int, ...]]] = [
        ("gate", model, _flops(model, device), (1, 48)),
    ]
    if device.type == "cpu":  # traces run on a CPU only
        flops = _flops(lambda o, t: routed(o, t, model), device)
        paths.append(("route, traced", lambda o, t: routed(o, t, fixed), flops, (48,)))
        if precision == "fp32" and encoders.ONEDNN_LINEAR:  # the same, linear layers on MKL
            paths.append(("route, traced, MKL", lambda o, t: mkl(routed, o, t), flops, (48,)))
    cases = [(path, step, flops, b) for path, step, flops, batches in paths for b in batches]
    rates: list[list[float]] = [[] for _ in cases]
    dense = dense_matmuls(device, PRECISION_DTYPES[precision])
    peaks: list[float] = []
    with torch.inference_mode():
        calls = []
        for _, step, _, b in cases:
            obj, tool = _inputs(b, device)
            calls.append(lambda o=obj, t=tool, f=step: f(o, t))
            step(obj, tool)  # a key is traced on its second call; _rate warms up once more
        # Rounds of every case in turn, each its median, and the dense matmul timed in
        # every round too: this machine's speed drifts over minutes (its matmul read
        # 170-405 GFLOP/s in one afternoon), and a row's rate is held against the
        # matmul rate of its own round.
        for _ in range(rounds):
            calls_s = max(_rate(f, device, ROUND_SECONDS) for f in dense.values())
            peaks.append(calls_s * 2 * DENSE_N**3)
            for rate, call in zip(rates, calls, strict=True):
                rate.append(_rate(call, device, min_seconds=ROUND_SECONDS))
    rows = []
    for (path, _, flops, b), rate in zip(cases, rates, strict=True):
        pred_s = float(np.median(rate)) * b
        achieved = pred_s * flops
        share = float(np.median([r * b * flops / p for r, p in zip(rate, peaks, strict=True)]))
        rows.append(
            f"| {size} | {precision} | {path} | {count_parameters(model) / 1e6:.2f} M | "
            f"{b} | {pred_s:.1f} | "
            f"{flops / 1e6:.1f} | {achieved / 1e9:.2f} | {share:.1%} | "
            f"{min(peaks) / 1e9:.0f}-{max(peaks) / 1e9:.0f} |"
        )
    return rows


ROUND_SECONDS = 0.5
"""Time each row takes in one round (at least two calls), for rounds of every row of one
size and precision in turn (``--rounds``)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=["tiny", "small"])
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--device", default="auto", help=DEVICE_HELP)
    ap.add_argument("--precisions", nargs="+", default=list(PRECISIONS), choices=PRECISIONS)
    ap.add_argument("--rounds", type=int, default=3, help="alternated rounds; each row's median")
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error("--rounds must be at least 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    sizes = list(args.sizes)
    if device.type == "cuda" and "paper-1b" not in sizes:
        sizes.append("paper-1b")
    if device.type == "cpu" and "paper-1b" in sizes:
        sizes.remove("paper-1b")
        print("paper-1b: skipped (its forward pass needs a GPU)")
    dense = {p: dense_matmul_rates(device, PRECISION_DTYPES[p]) for p in args.precisions}
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"device: {device}, torch threads {torch.get_num_threads()}, load average {load}")
    print(f"dense matmul ({DENSE_N}^3) at the start, GFLOP/s: {describe_rates(dense)}; "
          "\"of matmul\": each round's rate over the faster matmul's timed in that round, "
          "the median of the rounds; \"matmul\": that rate's range over the rounds\n")  # fmt: skip
    print("| config | precision | path | params | batch | predictions/s | MFLOP/prediction | "
          "GFLOP/s | of matmul | matmul GFLOP/s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for size in sizes:
        for precision in args.precisions:
            for row in bench(size, device, precision, args.rounds):
                print(row, flush=True)


if __name__ == "__main__":
    main()

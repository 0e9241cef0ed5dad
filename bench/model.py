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
geometry in float32), measured in the same moments: each row is timed in turns with
the dense matmul (``_paired``), and its fraction is the median over the rounds. In
float32 on a CPU the dense matmul is timed as torch's ``a @ b`` (MKL), as oneDNN's and
as oneDNN's one per thread side by side, and the fastest at the start is the one timed
beside the rows.

"matmuls alone" (float32 on a CPU, the ``route, traced`` row): the fraction that step
would reach if it were only its products, each timed alone at its shapes (in turns with
the dense matmul too) and nothing between them: the most "of matmul" that step's
shapes allow on this machine (``matmul_ceiling``).

"path": ``gate`` is the model's own forward (the gate routes); ``route, traced`` is
the planner's step, a route fixed by its probes, run as a TorchScript trace
(``more.model.traced``; on a CPU, and its FLOPs are those of the same step without
the gate); ``route, traced, N side by side`` is that step run as the planner runs its
candidates with N torch threads, the batch in N chunks, one per Python thread, each op
on one core (``more.plan.mpc.side_by_side``); ``route, traced, MKL`` is that step with
its float32 linear layers on MKL, as torch runs them, instead of oneDNN
(``more.model.encoders.linear``). The rows of
one size and precision are timed in alternating rounds (``--rounds``, 3), each row its
median.
"""

from __future__ import annotations

import argparse
import os
import time
from collections import Counter
from collections.abc import Callable

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from more.model import encoders
from more.model.config import model_config
from more.model.device import DEVICE_HELP, PRECISION_DTYPES, PRECISIONS, resolve_device
from more.model.traced import FixedRoute
from more.model.world_model import Prediction, WorldModel, build_model, count_parameters
from more.plan.mpc import side_by_side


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


def _paired(
    fn: Callable[[], object],
    dense: Callable[[], object],
    device: torch.device,
    min_seconds: float,
) -> tuple[float, float]:
    """Calls per second of ``fn()`` and of ``dense()``, timed in turns: ``fn`` for a
    turn of at least :data:`TURN_SECONDS` (one call, or as many as one turn takes),
    then ``dense`` for about as long, until ``fn`` has run ``min_seconds`` (and at least
    twice). This machine's speed moves within seconds (its dense matmul read 195-378
    GFLOP/s in one minute), so a rate is held against the matmul's of the same moments,
    not against one timed before or after."""

    def burst(f: Callable[[], object], k: int) -> float:
        t0 = time.perf_counter()
        for _ in range(k):
            f()
        _sync(device)
        return time.perf_counter() - t0

    k = max(1, int(TURN_SECONDS / max(burst(fn, 1), 1e-6)))
    k_dense = max(1, int(TURN_SECONDS / max(burst(dense, 1), 1e-6)))
    spent = dense_spent = 0.0
    n = dense_n = 0
    while n < 2 or spent < min_seconds:
        spent += burst(fn, k)
        n += k
        while dense_spent < spent or dense_n == 0:
            dense_spent += burst(dense, k_dense)
            dense_n += k_dense
    return n / spent, dense_n / dense_spent


TURN_SECONDS = 0.02
"""The shortest turn of one side in :func:`_paired`."""


DENSE_N = 1024
"""The dense matmul's size."""


def dense_matmuls(
    device: torch.device, dtype: torch.dtype, n: int = DENSE_N
) -> dict[str, tuple[Callable[[], object], float]]:
    """A dense ``n x n`` matmul in ``dtype`` and its FLOPs a call (``2 n^3``): torch's
    ``a @ b`` and, in float32 on a CPU, oneDNN's (call it under ``inference_mode``), also
    one per torch thread side by side, one core each, as the planner runs its chunks
    (``side_by_side``). torch sends a float32 matmul to MKL, whose sgemm on an AMD CPU ran
    at half of oneDNN's rate (``more.model.encoders.linear``, which the model uses for
    that reason); the fastest is the rate a model's FLOPs are held against."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    flops = 2.0 * n**3
    calls: dict[str, tuple[Callable[[], object], float]] = {"torch": (lambda: a @ b, flops)}
    if device.type == "cpu" and dtype == torch.float32 and encoders.ONEDNN_LINEAR:
        bt = b.t().contiguous()
        calls["oneDNN"] = (lambda: encoders.linear(a, bt), flops)
        threads = torch.get_num_threads()
        if threads >= 2:
            xs = [torch.randn(n, n, dtype=dtype) for _ in range(threads)]

            def one(x: torch.Tensor) -> torch.Tensor:
                return encoders.linear(x, bt)

            calls["oneDNN side by side"] = (lambda: side_by_side(one, xs, threads), threads * flops)
    return calls


def dense_matmul_rates(
    device: torch.device, dtype: torch.dtype, n: int = DENSE_N, min_seconds: float = 1.5
) -> dict[str, float]:
    """FLOP/s of each of :func:`dense_matmuls`."""
    with torch.inference_mode():
        return {
            k: _rate(f, device, min_seconds) * flops
            for k, (f, flops) in dense_matmuls(device, dtype, n).items()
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


MATMUL_OPS = ("mkldnn::_linear_pointwise", "aten::bmm", "aten::mm", "aten::addmm")
"""The products a step's matmul FLOPs are in: oneDNN's linear layers (with or without a
fused post-op), torch's batched and plain products."""


def _matmul_calls(call: Callable[[], object]) -> Counter[tuple[str, tuple[tuple[int, ...], ...]]]:
    """How often one ``call()`` runs each of :data:`MATMUL_OPS` on each input shape."""
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        call()
    return Counter(
        (e.name, tuple(tuple(x) for x in e.input_shapes))
        for e in prof.events()
        if e.name in MATMUL_OPS
    )


def _product(
    name: str, shapes: tuple[tuple[int, ...], ...], device: torch.device
) -> tuple[Callable[[], object], int]:
    """One of :func:`_matmul_calls`' products on random inputs of its shapes, as a plain
    product (a linear layer's fused GELU or residual add left out), and its FLOPs."""
    g = torch.Generator().manual_seed(0)

    def rand(shape: tuple[int, ...]) -> torch.Tensor:
        return torch.randn(*shape, generator=g).to(device)

    if name == "mkldnn::_linear_pointwise":  # (X, W, B, ...) or (X, other, W, B, ...)
        tensors = [x for x in shapes if x]
        w = next(x for x in tensors[1:] if len(x) == 2)
        x = next(x for x in tensors if x[-1] == w[1])
        xt, wt, bt = rand(x), rand(w), rand(w[:1])
        rows = int(np.prod(x[:-1]))
        return lambda: encoders.linear(xt, wt, bt), 2 * rows * w[0] * w[1]
    if name == "aten::addmm":  # (bias, a, b)
        shapes = shapes[1:]
    a, b = rand(shapes[0]), rand(shapes[1])
    batch = shapes[0][0] if len(shapes[0]) == 3 else 1
    flops = 2 * batch * shapes[0][-2] * shapes[0][-1] * shapes[1][-1]
    return (lambda: torch.bmm(a, b)) if a.ndim == 3 else (lambda: a @ b), flops


def matmul_ceiling(
    call: Callable[[], object],
    matmul: Callable[[], object],
    matmul_flops: float,
    device: torch.device,
) -> float:
    """The fraction of the dense matmul's rate that ``call()`` would reach if it were
    only its matmuls (:data:`MATMUL_OPS`), each run alone at its own shapes as a plain
    product, and nothing else: every product's rate held against the dense matmul's in
    the same moments (:func:`_paired`), weighted by its FLOPs. The highest "of matmul" a
    step of these shapes can show on this machine, however fast everything between its
    products becomes."""
    flops = spent = 0.0  # spent: seconds at the dense matmul's rate of each moment
    for (name, shapes), n in _matmul_calls(call).items():
        product, f = _product(name, shapes, device)
        r, m = _paired(product, matmul, device, 0.1)
        share = f * r / (m * matmul_flops)  # this product's rate over the matmul's
        flops += n * f
        spent += n * f / share
    return flops / spent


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

    threads = torch.get_num_threads()

    def side(o: torch.Tensor, t: torch.Tensor) -> list[Prediction]:
        """The batch in one chunk per thread, side by side, as the planner runs it."""
        size = -(-o.shape[0] // threads)

        def part(i: int) -> Prediction:
            return routed(o[i : i + size], t[i : i + size], fixed)

        return side_by_side(part, range(0, o.shape[0], size), threads)

    paths: list[tuple[str, Callable[..., object], int, tuple[int, ...]]] = [
        ("gate", model, _flops(model, device), (1, 48)),
    ]
    if device.type == "cpu":  # traces run on a CPU only
        flops = _flops(lambda o, t: routed(o, t, model), device)
        paths.append(("route, traced", lambda o, t: routed(o, t, fixed), flops, (48,)))
        if threads >= 2:
            paths.append((f"route, traced, {threads} side by side", side, flops, (48,)))
        if precision == "fp32" and encoders.ONEDNN_LINEAR:  # the same, linear layers on MKL
            paths.append(("route, traced, MKL", lambda o, t: mkl(routed, o, t), flops, (48,)))
    cases = [(path, step, flops, b) for path, step, flops, batches in paths for b in batches]
    ceilings: dict[int, float] = {}
    rates: list[list[float]] = [[] for _ in cases]
    peaks: list[list[float]] = [[] for _ in cases]
    with torch.inference_mode():
        calls = []
        for _, step, _, b in cases:
            obj, tool = _inputs(b, device)
            calls.append(lambda o=obj, t=tool, f=step: f(o, t))
            step(obj, tool)  # a key is traced on its second call; _rate warms up once more
        # The fastest dense matmul here, timed in turns with each case (_paired), in
        # rounds of every case in turn, each row its median.
        dense = dense_matmuls(device, PRECISION_DTYPES[precision])
        best = max(dense, key=lambda k: _rate(dense[k][0], device, 0.5) * dense[k][1])
        matmul, matmul_flops = dense[best]
        for _ in range(rounds):
            for rate, peak, call in zip(rates, peaks, calls, strict=True):
                r, m = _paired(call, matmul, device, ROUND_SECONDS)
                rate.append(r)
                peak.append(m * matmul_flops)
        if precision == "fp32" and device.type == "cpu":  # products of known dtypes
            at = next(i for i, (path, *_) in enumerate(cases) if path == "route, traced")
            ceilings[at] = matmul_ceiling(calls[at], matmul, matmul_flops, device)
    everything = [p for peak in peaks for p in peak]
    rows = []
    for i, ((path, _, flops, b), rate, peak) in enumerate(zip(cases, rates, peaks, strict=True)):
        pred_s = float(np.median(rate)) * b
        achieved = pred_s * flops
        share = float(np.median([r * b * flops / p for r, p in zip(rate, peak, strict=True)]))
        rows.append(
            f"| {size} | {precision} | {path} | {count_parameters(model) / 1e6:.2f} M | "
            f"{b} | {pred_s:.1f} | "
            f"{flops / 1e6:.1f} | {achieved / 1e9:.2f} | {share:.1%} | "
            f"{f'{ceilings[i]:.1%}' if i in ceilings else '-'} | "
            f"{min(everything) / 1e9:.0f}-{max(everything) / 1e9:.0f} ({best}) |"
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
          "\"of matmul\": a row's rate over the fastest matmul's timed in turns with it, "
          "the median of the rounds; \"matmul\": that matmul's range\n")  # fmt: skip
    print("| config | precision | path | params | batch | predictions/s | MFLOP/prediction | "
          "GFLOP/s | of matmul | matmuls alone | matmul GFLOP/s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for size in sizes:
        for precision in args.precisions:
            for row in bench(size, device, precision, args.rounds):
                print(row, flush=True)


if __name__ == "__main__":
    main()

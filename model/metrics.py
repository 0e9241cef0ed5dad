"""``more eval``: the paper's metrics for any set of trained runs and the heuristic.

For every episode of the chosen split and every method:

- **n-step prediction** (S = the config's horizon, 3): from every window of the
  episode, roll the model out S steps from the true history; RMSE, Chamfer
  distance, rigidity error and Laplacian error are averaged over the S
  predicted frames and over the windows;
- **long rollout**: from the first frame with a full history to the episode's
  end, feeding predictions back; the same metrics averaged over all the steps,
  plus the per-step curves that the PNG shows;
- **gate accuracy**: the share of windows whose hard gate choice at the first
  step is the episode's regime (gated methods only);
- **mixture weights** (implicit-router, which mixes its experts by the gate's
  softmax instead of choosing one): the largest weight and the weight of the
  episode's own regime's expert at the first step, averaged over the windows.
  A router that routes puts about 1 on one expert; an average of the three, 1/3.

Units in the JSON: metres (RMSE, rigidity, Laplacian) and m^2 (Chamfer,
the squared bidirectional variant). The markdown shows mm and mm^2.
Definitions: RMSE = sqrt(mean_i |p_i - y_i|^2) with correspondence; rigidity
= :func:`~more.core.geometry.rigidity_error` of the prediction against the
current cloud (the residual after the best rigid fit, 0 for a rigid motion),
reported on the rigid regime; Laplacian = :func:`~more.core.geometry.laplacian_error`
against the true cloud, reported on the deformable regimes.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from more.core.episode import REGIMES
from more.core.errors import MoreError
from more.core.executor import (
    InProcess,
    check_parallel,
    make_executor,
)
from more.core.figures import pyplot, save_figure
from more.core.folders import require_kind
from more.core.geometry import chamfer_distance, laplacian_error, rigidity_error
from more.core.io import atomic_path, check_file_target, read_json, write_json_atomic
from more.model.checkpoint import check_ckpt, load_model
from more.model.config import ModelConfig, model_config
from more.model.data import (
    SPLITS,
    EpisodeRef,
    point_counts,
    scan,
)
from more.model.device import check_device, check_precision, resolve_device
from more.model.world_model import Model, build_model

METRICS = ("rmse", "cd", "rigidity", "laplacian")
MIX_TOP, MIX_OWN = "mix_top", "mix_own"
"""Running-sum names of the mixture weights (the largest, and the episode's regime's)."""
HEURISTIC = "heuristic"


@dataclass
class EvalConfig:
    """``more eval``: compare runs (and ``heuristic``) on a dataset split."""

    ckpt: list[str]
    """Run folders from ``more train``; the word ``heuristic`` adds that baseline."""
    data: Path
    """Dataset folder, or a parent of several."""
    split: str = "test"
    """train | val | test | test-tools | all: the episodes of that held-out split (test-tools:
    episodes whose tool is held out)."""
    json: Path | None = None
    """Write the results here; the markdown (.md) and the error-per-step PNG go beside it."""
    max_episodes: int = 0
    """Evaluate at most this many episodes per regime (0: all), taken in dataset order."""
    batch_episodes: int = 8
    """Episodes evaluated together in one batch (their windows and long rollouts)."""
    device: str = "cpu"
    """auto, cpu, cuda or cuda:N."""
    precision: str = "fp32"
    """fp32, or bf16: the networks' matrix products in bfloat16, geometry in float32
    (docs/model.md: its speed and its effect on the metrics)."""
    threads: int = 0
    """torch CPU threads (0: torch's default)."""
    workers: int = 0
    """Tasks at once: 0 or 1 evaluates here, N > 1 in N processes; with --ray, the most
    tasks in flight (0: every CPU of the cluster)."""
    ray: str | None = None
    """Split the episodes across Ray tasks: local, auto or HOST:PORT (docs/scale.md)."""
    progress: bool = True
    """Show a progress bar."""

    def __post_init__(self) -> None:
        self.data = Path(self.data)
        check_parallel(self.workers, self.ray)
        if not self.ckpt:
            raise MoreError("--ckpt needs at least one run folder (or 'heuristic')")
        if self.batch_episodes < 1:
            raise MoreError("--batch-episodes must be >= 1")
        if self.max_episodes < 0:
            raise MoreError("--max-episodes must be >= 0")
        if self.threads < 0:
            raise MoreError("--threads must be >= 0")
        if self.split not in SPLITS:
            raise MoreError(f"unknown split {self.split!r}; choose one of {', '.join(SPLITS)}")
        check_device(self.device)
        check_precision(self.precision)
        if self.json is not None and Path(self.json).suffix.lower() != ".json":
            raise MoreError(f"--json {self.json}: the results file ends in .json")
        if self.json is not None:  # before the evaluation, not after it
            check_file_target(Path(self.json), "--json")


@dataclass
class _Acc:
    """Running sums for one (method, regime)."""

    sums: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    long_sums: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    long_counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    per_step: dict[str, list[list[float]]] = field(default_factory=lambda: defaultdict(list))
    gate_hits: int = 0
    gate_total: int = 0

    def add(self, name: str, values: torch.Tensor, long: bool = False) -> None:
        s, c = (self.long_sums, self.long_counts) if long else (self.sums, self.counts)
        s[name] += float(values.sum())
        c[name] += values.numel()

    def mean(self, name: str, long: bool = False) -> float | None:
        s, c = (self.long_sums, self.long_counts) if long else (self.sums, self.counts)
        return s[name] / c[name] if c[name] else None


def step_metrics(
    pred: torch.Tensor, target: torch.Tensor, current: torch.Tensor, regime: str
) -> dict[str, torch.Tensor]:
    """Per-frame metrics of ``pred (..., N, 3)`` against ``target``; float64."""
    pred, target, current = pred.double(), target.double(), current.double()
    out = {
        "rmse": (pred - target).square().sum(-1).mean(-1).sqrt(),
        "cd": chamfer_distance(pred, target, reduction="none"),
    }
    if regime == "rigid_np":
        out["rigidity"] = rigidity_error(current.expand_as(pred), pred)
    else:
        out["laplacian"] = laplacian_error(pred, target)
    return out


def _load(spec: str, like: ModelConfig | None, data: Path) -> tuple[str, Model, ModelConfig, str]:
    if spec == HEURISTIC:
        if like is None:  # no learned run to copy: take the dataset's point counts
            n, m = point_counts(data)
            cfg = model_config("tiny", HEURISTIC, object_points=n, tool_points=m)
        else:
            cfg = replace(like, method=HEURISTIC)
        return HEURISTIC, build_model(cfg), cfg, HEURISTIC
    check_ckpt(spec, "--ckpt")  # a run folder or a shipped name
    model, cfg, _ = load_model(spec)
    return cfg.method, model, cfg, spec


def evaluate(cfg: EvalConfig) -> dict[str, Any]:
    """Run every method over the split; returns the ``out.json`` dictionary."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    # Learned runs first: the heuristic takes their point counts and horizon.
    require_kind(cfg.data, "dataset", "--data")
    learned = {s: _load(s, None, cfg.data) for s in cfg.ckpt if s != HEURISTIC}
    like = next(iter(learned.values()))[2] if learned else None
    methods = [learned[s] if s in learned else _load(s, like, cfg.data) for s in cfg.ckpt]
    names: list[str] = []
    for method, _, _, spec in methods:
        key = method if method not in names else f"{method}@{Path(spec).name}"
        k = 2
        while key in names:  # two runs of one folder name (x/run, y/run): rows of their own
            key = f"{method}@{Path(spec).name}#{k}"
            k += 1
        names.append(key)
    shapes = {(m[2].object_points, m[2].tool_points, m[2].history, m[2].horizon) for m in methods}
    if len(shapes) > 1:
        raise MoreError("the runs were trained for different point counts or horizons")
    ref_cfg = methods[0][2]
    every = scan(cfg.data, "all", ref_cfg)
    refs = [r for r in every if cfg.split in ("all", r.split)]
    if not refs:
        what = "with a held-out tool" if cfg.split == "test-tools" else f"of a {cfg.split} object"
        raise MoreError(f"{cfg.data}: the {cfg.split} split is empty (no episode {what})")
    held = {g: sum(r.regime == g for r in every) for g in REGIMES}
    gaps = {g: n for g, n in held.items() if not any(r.regime == g for r in refs)}
    if cfg.max_episodes:
        per: dict[str, int] = defaultdict(int)
        kept = []
        for r in refs:
            if per[r.regime] < cfg.max_episodes:
                per[r.regime] += 1
                kept.append(r)
        refs = kept
    bar = tqdm(total=len(refs), desc=f"eval {cfg.split}", unit="episode", disable=not cfg.progress)
    from more.model.eval_tasks import EvalJob, eval_chunks, merge, split, value, weights

    chunks = _chunks(refs, cfg.batch_episodes)
    device = str(resolve_device(cfg.device))  # refused here, before any task, if absent
    with make_executor(cfg.workers, cfg.ray) as ex:
        if ex.distributed:  # each node resolves --device itself (a GPU driver, CPU nodes)
            device = cfg.device
        if isinstance(ex, InProcess):
            jobs = [EvalJob(methods, names, chunks, device, cfg.precision)]
        else:  # the weights go once to the tasks; a few chunk groups per worker
            shipped = ex.share([(m[0], None, m[2], m[3], weights(m[1])) for m in methods])
            groups = split(chunks, 2 * ex.workers)
            jobs = [EvalJob(shipped, names, c, device, cfg.precision) for c in groups]
        parts = {o.index: value(o) for o in ex.map(eval_chunks, jobs, progress=bar.update)}
    bar.close()
    acc = merge([parts[i] for i in range(len(jobs))], names)
    out = _results(cfg, names, methods, acc, len(refs))
    out["gaps"] = gaps
    return out


def _chunks(refs: list[EpisodeRef], size: int) -> list[list[EpisodeRef]]:
    """Consecutive groups of up to ``size`` episodes sharing a regime and a frame count."""
    out: list[list[EpisodeRef]] = []
    for r in refs:
        last = out[-1] if out else None
        if last and len(last) < size and (last[0].regime, last[0].frames) == (r.regime, r.frames):
            last.append(r)
        else:
            out.append([r])
    return out


def _results(
    cfg: EvalConfig,
    names: list[str],
    methods: list[tuple[str, Model, ModelConfig, str]],
    acc: dict[str, dict[str, _Acc]],
    episodes: int,
) -> dict[str, Any]:
    out: dict[str, Any] = {
        "methods": {},
        "gate_accuracy": {},
        "split": cfg.split,
        "precision": cfg.precision,
        "episodes": episodes,
        "horizon": methods[0][2].horizon,
        "long": {},
        "per_step": {},
        "gate_accuracy_by_method": {},
        "mixture_by_method": {},
        "runs": {n: m[3] for n, m in zip(names, methods, strict=True)},
        "units": {"rmse": "m", "cd": "m^2", "rigidity": "m", "laplacian": "m"},
    }
    for name, (_, _, mcfg, _) in zip(names, methods, strict=True):
        out["methods"][name] = {}
        out["long"][name] = {}
        out["per_step"][name] = {}
        for regime in REGIMES:
            if regime not in acc[name]:
                continue
            a = acc[name][regime]
            out["methods"][name][regime] = {k: a.mean(k) for k in METRICS}
            out["long"][name][regime] = {k: a.mean(k, long=True) for k in METRICS}
            out["per_step"][name][regime] = {k: _mean_curve(v) for k, v in a.per_step.items()}
            if mcfg.gated and a.gate_total:
                out["gate_accuracy_by_method"].setdefault(name, {})[regime] = (
                    a.gate_hits / a.gate_total
                )
            if a.counts.get(MIX_TOP):
                out["mixture_by_method"].setdefault(name, {})[regime] = {
                    "largest": a.mean(MIX_TOP),
                    "own_regime": a.mean(MIX_OWN),
                }
    gated = [n for n in names if n in out["gate_accuracy_by_method"]]
    if gated:
        first = "more" if "more" in gated else gated[0]
        out["gate_accuracy"] = out["gate_accuracy_by_method"][first]
    return out


def _mean_curve(curves: list[list[float]]) -> list[float]:
    longest = max(len(c) for c in curves)
    out = []
    for i in range(longest):
        vals = [c[i] for c in curves if len(c) > i]
        out.append(float(np.mean(vals)))
    return out


def _fmt(x: float | None, scale: float, digits: int = 3) -> str:
    return "—" if x is None else f"{x * scale:.{digits}g}"


def markdown(res: dict[str, Any]) -> str:
    lines = [
        f"# Evaluation on the {res['split']} split ({res['episodes']} episodes)",
        "",
        f"n-step = mean over the first {res['horizon']} predicted steps from every window; "
        "long = rollout from the first full history to the episode's end. "
        "RMSE, rigidity and Laplacian in mm, Chamfer (squared) in mm².",
    ]
    if res.get("precision", "fp32") != "fp32":
        lines[-1] += f" The networks ran in {res['precision']} (geometry in float32)."
    gaps: dict[str, int] = res.get("gaps", {})
    for regime in REGIMES:
        if regime in gaps:
            held = gaps[regime]
            lines += ["", f"## {regime}", "", f"No {res['split']} episode of this regime "
                      f"(the dataset holds {held} of it in other splits): no row."
                      if held else "No episode of this regime in the dataset: no row."]  # fmt: skip
            continue
        if not any(regime in v for v in res["methods"].values()):
            continue
        lines += [
            "",
            f"## {regime}",
            "",
            "| method | RMSE | CD | rigidity | Laplacian | long RMSE | long CD | gate acc. |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name, per in res["methods"].items():
            if regime not in per:
                continue
            m, lg = per[regime], res["long"][name][regime]
            gate = res["gate_accuracy_by_method"].get(name, {}).get(regime)
            lines.append(
                f"| {name} | {_fmt(m['rmse'], 1e3)} | {_fmt(m['cd'], 1e6)} | "
                f"{_fmt(m['rigidity'], 1e3)} | {_fmt(m['laplacian'], 1e3)} | "
                f"{_fmt(lg['rmse'], 1e3)} | {_fmt(lg['cd'], 1e6)} | "
                f"{'—' if gate is None else f'{100 * gate:.1f}%'} |"
            )
        for name, per in res.get("mixture_by_method", {}).items():
            if regime in per:
                top, own = per[regime]["largest"], per[regime]["own_regime"]
                lines += [
                    "",
                    f"{name} mixes its experts by weights whose largest is {top:.2f} on "
                    f"average; the {regime} expert's weight is {own:.2f} (1 would be "
                    "routing, 1/3 an even mix).",
                ]
    return "\n".join(lines) + "\n"


def plot(res: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    regimes = [r for r in REGIMES if any(r in v for v in res["per_step"].values())]
    fig, axes = plt.subplots(1, len(regimes), figsize=(4.5 * len(regimes), 3.6), squeeze=False)
    for ax, regime in zip(axes[0], regimes, strict=True):
        for name, per in res["per_step"].items():
            if regime in per:
                curve = np.asarray(per[regime]["rmse"]) * 1e3
                ax.plot(np.arange(1, len(curve) + 1), curve, label=name, marker=".")
        ax.set_title(regime)
        ax.set_xlabel("rollout step")
        ax.set_ylabel("RMSE (mm)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"error against rollout step ({res['split']} split)")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def gap_notes(res: dict[str, Any]) -> list[str]:
    """One line per regime the split has no episode of (the rows eval.md leaves empty)."""
    return [
        f"note: no {res['split']} episode of {g} "
        f"({f'the dataset holds {n} in other splits' if n else 'none in the dataset'}); no row"
        for g, n in res.get("gaps", {}).items()
    ]


def run_eval(cfg: EvalConfig) -> tuple[dict[str, Any], str]:
    res = evaluate(cfg)
    md = markdown(res)
    if cfg.json is not None:
        path = Path(cfg.json)
        write_json_atomic(path, res)
        with atomic_path(path.with_suffix(".md")) as tmp:
            tmp.write_text(md)
        plot(res, path.with_name(path.stem + "_steps.png"))
    return res, md


def load_results(path: Path) -> dict[str, Any]:
    res = read_json(path, "an eval result")
    if not isinstance(res, dict) or "methods" not in res:
        raise MoreError(f"{path}: not an eval result (no 'methods')")
    return res

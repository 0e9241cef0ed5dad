"""``more paper --data DIR --out DIR``: the seed paper's comparisons at equal training.

Data flow (every stage resumes; a rerun after an interruption skips what is done):

    DIR --train--> OUT/runs/<method>     every --method, the same recipe, data and budget
                                         (a finished run is skipped, a partial one resumed
                                         from its newest checkpoint)
        --eval---> OUT/eval.json         the test split (objects unseen in training), the
                                         heuristic as a row (reused while the checkpoints
                                         and data are those of OUT/eval_inputs.json)
        --MPC----> OUT/mpc/<task>/...    probe-then-MPC trials of MoRE, single-expert
                                         (Vanilla), the heuristic and the oracle on the same
                                         seeds (a finished trial is skipped)
        --report-> OUT/paper.md, paper.json, mpc.json, <task>_success.png, <task>_cd_steps.png

``paper.md`` holds Table II (RMSE, CD, rigidity or Laplacian per regime and method),
Table III (gate accuracy per regime, long rollouts), the checks of the paper's
comparisons on these numbers (:func:`claims`: met or missed, with the figures) and
the Fig. 4 table: success rate with its 95 % Wilson interval and the final Chamfer
distance per task and method. Only :mod:`more.plan` and :mod:`more.model` are used here;
the command wires in the simulator's drivers (``factories``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from more.core.episode import MANIFEST_NAME, REGIMES
from more.core.errors import MoreError
from more.core.io import atomic_path, read_json, write_json_atomic
from more.model.checkpoint import latest
from more.model.config import METHODS
from more.model.data import point_counts
from more.model.metrics import EvalConfig, run_eval
from more.model.train import TrainConfig, train
from more.plan.episode import EpisodeConfig
from more.plan.report import ReportConfig, report
from more.plan.trials import Factories, RunConfig, run_trials

LEARNED = tuple(m for m in METHODS if m != "heuristic")
BUDGETS: dict[str, dict[str, Any]] = {
    # The recipe of docs/model.md (more train --recipe small-v1) and Fig. 4's 20 trials.
    "small-v1": {
        "config": "small",
        "steps": 3000,
        "batch_size": 16,
        "trials": 20,
        "probes": 2,
        "max_steps": 6,
        "eval_episodes": 0,
    },
    # End to end in minutes on 2 cores: the chain, not the numbers.
    "tiny": {
        "config": "tiny",
        "steps": 30,
        "batch_size": 4,
        "trials": 2,
        "probes": 1,
        "max_steps": 2,
        "eval_episodes": 2,
    },
}
WILSON_Z = 1.959963984540054
"""The standard normal's 97.5 % quantile: a two-sided 95 % interval."""


@dataclass
class PaperConfig:
    """``more paper``: train every method alike, evaluate, plan, and write the paper's tables."""

    data: Path
    """The dataset (a folder or a parent of several), as for more train."""
    out: Path
    """OUT/runs/<method>, OUT/eval.json, OUT/mpc/, OUT/paper.md; a rerun resumes."""
    budget: str = "small-v1"
    """small-v1 (the documented recipe, 20 trials) or tiny (minutes, for a first look)."""
    steps: int | None = None
    """Override the budget's training steps (every method gets the same)."""
    trials: int | None = None
    """Override the budget's MPC trials per task and method."""
    tasks: tuple[str, ...] = ("push-box", "manipulate-toy")
    oracle_tasks: tuple[str, ...] = ("push-box",)
    """Tasks the oracle (the simulator as the model) can serve: rigid ones only."""
    methods: tuple[str, ...] = LEARNED
    seed: int = 0
    """First trial's scene seed (the same seeds for every method)."""
    device: str = "auto"
    """Where training, evaluation and planning run: auto, cpu, cuda or cuda:N."""
    progress: bool = True

    def __post_init__(self) -> None:
        self.data, self.out = Path(self.data), Path(self.out)
        if self.budget not in BUDGETS:
            raise MoreError(f"unknown budget {self.budget!r}; choose one of {', '.join(BUDGETS)}")
        bad = [m for m in self.methods if m not in LEARNED]
        if bad or not self.methods:
            raise MoreError(f"--methods: choose among {', '.join(LEARNED)} (got {bad or 'none'})")
        for name in ("steps", "trials"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise MoreError(f"--{name} must be >= 1")

    def setting(self, key: str) -> Any:
        over = {"steps": self.steps, "trials": self.trials}
        return over[key] if over.get(key) is not None else BUDGETS[self.budget][key]


def train_all(cfg: PaperConfig) -> dict[str, Path]:
    """Train (or resume, or skip) every method with the same recipe; method -> run folder."""
    n, m = point_counts(cfg.data)
    runs = {}
    for method in cfg.methods:
        run = cfg.out / "runs" / method
        found = latest(run) if (run / "config.json").is_file() else None
        steps = int(cfg.setting("steps"))
        runs[method] = run
        if found is not None and found[0] >= steps:
            print(f"paper: {method}: trained ({found[0]} steps), skipped")
            continue
        train(
            TrainConfig(
                data=cfg.data,
                out=run,
                config=cfg.setting("config"),
                method=method,
                steps=steps,
                batch_size=int(cfg.setting("batch_size")),
                resume=found is not None,
                object_points=n,
                tool_points=m,
                workers=0,
                device=cfg.device,
                progress=cfg.progress,
            )
        )
    return runs


def _file_stamp(path: Path) -> list[int] | None:
    return [(st := path.stat()).st_mtime_ns, st.st_size] if path.is_file() else None


def _eval_inputs(cfg: PaperConfig, runs: dict[str, Path]) -> dict[str, Any]:
    """What an evaluation is made from: each run's newest checkpoint (its step, and the
    weights file's time and size, so a run trained again to the same step differs),
    the dataset's manifests and the episode cap."""
    ckpts = {}
    for method, run in runs.items():
        found = latest(run)
        ckpts[method] = None if found is None else {
            "step": found[0], "weights": _file_stamp(found[1] / "model.safetensors")}  # fmt: skip
    data = cfg.data.resolve()
    manifests = {
        str(p.relative_to(data)): _file_stamp(p) for p in sorted(data.rglob(MANIFEST_NAME))
    }
    return {"data": str(data), "manifests": manifests, "checkpoints": ckpts,
            "max_episodes": cfg.setting("eval_episodes")}  # fmt: skip


def _reusable(done: Path, marker: Path, inputs: dict[str, Any]) -> dict[str, Any] | None:
    """The evaluation ``done`` (OUT/eval.json) when ``marker`` (OUT/eval_inputs.json) says
    it was made from ``inputs`` and the file is the one written then (not replaced since
    by hand); else None."""
    try:
        saved = read_json(marker, "eval inputs") if marker.is_file() else None
        if not isinstance(saved, dict) or saved.get("inputs") != inputs:
            return None
        if saved.get("eval_json") != _file_stamp(done):
            return None
        ev = read_json(done, "an evaluation")
    except MoreError:  # unreadable: evaluated again
        return None
    return ev if isinstance(ev, dict) and "methods" in ev else None


def evaluate_all(cfg: PaperConfig, runs: dict[str, Path]) -> dict[str, Any]:
    """The test-split evaluation; a rerun reuses OUT/eval.json when it was made from the
    same checkpoints and data (OUT/eval_inputs.json records them)."""
    inputs = _eval_inputs(cfg, runs)
    done, marker = cfg.out / "eval.json", cfg.out / "eval_inputs.json"
    if (ev_done := _reusable(done, marker, inputs)) is not None:
        print("paper: the evaluation of these checkpoints is done, skipped")
        return ev_done
    marker.unlink(missing_ok=True)  # the eval.json about to be written is not of it yet
    ev = EvalConfig(
        ckpt=[*map(str, runs.values()), "heuristic"],
        data=cfg.data,
        split="test",
        json=done,
        max_episodes=int(cfg.setting("eval_episodes")),
        device=cfg.device,
        progress=cfg.progress,
    )
    result = run_eval(ev)[0]
    write_json_atomic(marker, {"inputs": inputs, "eval_json": _file_stamp(done)})
    return result


def plan_all(
    cfg: PaperConfig, runs: dict[str, Path], factories: Callable[[RunConfig], Factories]
) -> dict[str, Any]:
    """Fig. 4's trials: every planner on the same seeds of every task, then the report."""
    n, m = point_counts(cfg.data)
    episode = EpisodeConfig(
        probes=int(cfg.setting("probes")), max_steps=int(cfg.setting("max_steps")), seed=cfg.seed
    )
    mpc = cfg.out / "mpc"
    for task in cfg.tasks:
        planners: list[tuple[Path | None, str | None]] = [(runs.get("more"), None)]
        if "single-expert" in runs:
            planners.append((runs["single-expert"], "single-expert"))
        planners.append((runs.get("more"), "heuristic"))
        if task in cfg.oracle_tasks:
            planners.append((None, "oracle"))
        for ckpt, baseline in planners:
            if ckpt is None and baseline != "oracle":
                continue
            rc = RunConfig(
                task=task,
                out=mpc,
                ckpt=ckpt,
                baseline=baseline,
                trials=int(cfg.setting("trials")),
                object_points=n,
                tool_points=m,
                episode=dataclasses.replace(episode),
                device=cfg.device,
                progress=cfg.progress,
            )
            run_trials(rc, factories(rc))
    return report(ReportConfig(dirs=[mpc], out=cfg.out))


def wilson(successes: int, trials: int, z: float = WILSON_Z) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % by default); (0, 1) for no trials."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z / (1 + z * z / trials) * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials**2))
    return max(0.0, centre - half), min(1.0, centre + half)


def _mm(x: float | None, scale: float = 1e3, digits: int = 3) -> str:
    return (
        "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x * scale:.{digits}g}"
    )


ABLATIONS = ("implicit-router", "implicit-moe", "no-self-rollout")
GATE_ACCURACY_MIN = 0.97
RIGID_EXACT_M = 1e-6


def _regime_rows(
    ev: dict[str, Any], table: str, cells: Callable[[str, str, dict[str, Any]], str]
) -> list[str]:
    """One markdown row per regime and method that ``ev[table]`` holds."""
    return [
        f"| {regime} | {name} | {cells(regime, name, row)} |"
        for regime in REGIMES
        for name in ev["methods"]
        if (row := ev[table].get(name, {}).get(regime)) is not None
    ]


def _lower(ev: dict[str, Any], a: str, b: str, metric: str) -> list[str]:
    """Regimes where ``a``'s 3-step ``metric`` is below ``b``'s (both must have it)."""
    ma, mb = ev["methods"].get(a, {}), ev["methods"].get(b, {})
    return [r for r in REGIMES if r in ma and r in mb and ma[r][metric] < mb[r][metric]]


def _pairs(ev: dict[str, Any], a: str, b: str, metric: str) -> str:
    """``a``'s and ``b``'s ``metric`` per regime, in mm (RMSE) or mm² (CD)."""
    scale = 1e6 if metric == "cd" else 1e3
    ma, mb = ev["methods"][a], ev["methods"][b]
    return ", ".join(
        f"{r} {_mm(ma[r][metric], scale)} vs {_mm(mb[r][metric], scale)}"
        for r in REGIMES
        if r in ma and r in mb
    )


def claims(ev: dict[str, Any]) -> list[str]:
    """The comparisons the seed paper's tables make, checked on this evaluation: one line
    each, met or missed, with the figures it rests on.

    "Below" and "worse" compare the 3-step figures of Table II per regime; an ablation
    is worse than MoRE where its CD is higher (the planner's cost). A regime that one
    of the two methods lacks counts as not below, and so does a NaN.
    """
    m = ev["methods"]
    if "more" not in m:
        return []
    n = len(REGIMES)
    out = ["", "## Checks on these numbers", ""]

    def line(ok: bool, text: str) -> None:
        out.append(f"- {'met' if ok else '**missed**'}: {text}")

    if "heuristic" in m:
        r = _lower(ev, "more", "heuristic", "rmse")
        c = _lower(ev, "more", "heuristic", "cd")
        figures = _pairs(ev, "more", "heuristic", "rmse")
        line(
            len(r) == len(c) == n,
            f"MoRE below the heuristic in RMSE and CD on every regime (RMSE on {len(r)} "
            f"of {n}, CD on {len(c)} of {n}; RMSE mm: {figures})",
        )
    if "single-expert" in m:
        c = _lower(ev, "more", "single-expert", "cd")
        figures = _pairs(ev, "more", "single-expert", "cd")
        line(
            len(c) >= 2,
            f"MoRE below single-expert in CD on at least 2 of {n} regimes ({len(c)} of {n}; "
            f"CD mm²: {figures})",
        )
    for ab in (a for a in ABLATIONS if a in m):
        worse = _lower(ev, "more", ab, "cd")
        rm = _lower(ev, "more", ab, "rmse")
        figures = _pairs(ev, "more", ab, "cd")
        bend = [m[k].get("rigid_np", {}).get("rigidity") for k in ("more", ab)]
        if None not in bend:  # what a soft mixture costs a rigid object, beside the errors
            figures += f"; rigidity on rigid_np {_mm(bend[0])} vs {_mm(bend[1])} mm"
        line(
            len(worse) >= 2,
            f"{ab} worse than MoRE on at least 2 of {n} regimes (CD on {len(worse)} of {n}, "
            f"RMSE on {len(rm)}; CD mm²: {figures})",
        )
    rigid = m["more"].get("rigid_np", {}).get("rigidity")
    shown = "—" if rigid is None else f"{rigid:.2g} m"
    line(
        rigid is not None and rigid <= RIGID_EXACT_M,
        f"the rigid expert exact: MoRE's rigidity error on rigid_np {shown} "
        f"(<= {RIGID_EXACT_M:g} m)",
    )
    gates = ev["gate_accuracy_by_method"].get("more", {})
    shown = ", ".join(f"{r} {100 * gates[r]:.1f} %" if r in gates else f"{r} —" for r in REGIMES)
    line(
        all(gates.get(r, 0.0) >= GATE_ACCURACY_MIN for r in REGIMES),
        f"MoRE's gate accuracy >= {100 * GATE_ACCURACY_MIN:.0f} % per regime ({shown})",
    )
    return out


def tables(ev: dict[str, Any], mpc: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """Table II, Table III, the claims and the Fig. 4 table as markdown, and Fig. 4's numbers."""

    def table2(regime: str, name: str, row: dict[str, Any]) -> str:
        return (f"{_mm(row['rmse'])} | {_mm(row['cd'], 1e6)} | {_mm(row['rigidity'])} | "
                f"{_mm(row['laplacian'])}")  # fmt: skip

    def table3(regime: str, name: str, long: dict[str, Any]) -> str:
        gate = ev["gate_accuracy_by_method"].get(name, {}).get(regime)
        shown = "—" if gate is None else f"{100 * gate:.1f} %"
        return f"{shown} | {_mm(long['rmse'])} | {_mm(long['cd'], 1e6)}"

    lines = [
        f"# The paper's comparisons ({ev['split']} split, {ev['episodes']} episodes)",
        "",
        "## Table II: prediction error, 3-step (RMSE and rigidity or Laplacian in mm, CD in mm²)",
        "",
        "| regime | method | RMSE | CD | rigidity | Laplacian |",
        "|---|---|---|---|---|---|",
        *_regime_rows(ev, "methods", table2),
        "",
        "## Table III: routing and long rollouts",
        "",
        "| regime | method | gate accuracy | long RMSE (mm) | long CD (mm²) |",
        "|---|---|---|---|---|",
        *_regime_rows(ev, "long", table3),
        *claims(ev),
    ]
    fig4: dict[str, Any] = {}
    lines += [
        "",
        f"## Fig. 4: MPC success (threshold {mpc['threshold'] * 1e3:.0f} mm, 95 % "
        "Wilson interval) and final Chamfer distance",
        "",
        "| task | method | trials | success | 95 % interval | final CD mean (mm) |",
        "|---|---|---|---|---|---|",
    ]
    for task, rows in mpc["tasks"].items():
        for name, r in rows.items():
            wins = round(r["success_rate"] * r["trials"])
            lo, hi = wilson(wins, r["trials"])
            fig4.setdefault(task, {})[name] = {**r, "successes": wins, "wilson95": [lo, hi]}
            lines.append(
                f"| {task} | {name} | {r['trials']} | {100 * r['success_rate']:.0f} % | "
                f"{100 * lo:.0f}–{100 * hi:.0f} % | {_mm(r['final_cd_mean'], 1e3, 3)} |"
            )
    lines += [
        "",
        "Plots: `<task>_success.png` (success against threshold) and "
        "`<task>_cd_steps.png` (Chamfer distance against planning step).",
    ]
    return "\n".join(lines) + "\n", fig4


def run_paper(cfg: PaperConfig, factories: Callable[[RunConfig], Factories]) -> dict[str, Any]:
    """Everything above in order; writes OUT/paper.md and OUT/paper.json, returns the latter."""
    runs = train_all(cfg)
    ev = evaluate_all(cfg, runs)
    mpc = plan_all(cfg, runs, factories) if cfg.tasks else {"tasks": {}, "threshold": 0.01}
    md, fig4 = tables(ev, mpc)
    out: dict[str, Any] = {
        "budget": cfg.budget,
        "steps": cfg.setting("steps"),
        "trials": cfg.setting("trials"),
        "eval": "eval.json",
        "fig4": fig4,
        "runs": {k: f"runs/{k}" for k in runs},
    }
    with atomic_path(cfg.out / "paper.md") as tmp:
        tmp.write_text(md)
    write_json_atomic(cfg.out / "paper.json", out)
    return {**out, "markdown": md}

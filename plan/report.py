"""``more report``: the paper's Fig. 4 plots and a summary table from ``more run`` folders.

It reads every ``<task>/<method>/trial_*.json`` under the given folders and writes,
into ``--out``:

- ``mpc.json``: ``{"tasks": {TASK: {METHOD: {"success_rate", "final_cd_mean",
  "final_cd_median", "trials", "faults"}}}, "threshold": f}`` (distances in metres;
  ``faults``: trials stopped by a driver fault, counted as failures);
- ``mpc.md``: the same as a table (distances in mm);
- ``<task>_cd_steps.png``: mean Chamfer distance to the goal against planning step,
  one line per method (a trial that stopped early keeps its last value);
- ``<task>_success.png``: success rate against the error threshold, one line per method.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import tyro

from more.core.errors import MoreError
from more.core.io import atomic_path, write_json_atomic
from more.plan.trials import summarise


@dataclass
class ReportConfig:
    dirs: Annotated[list[Path], tyro.conf.Positional, tyro.conf.arg(metavar="DIR")] = field(
        default_factory=list
    )
    out: Path | None = None
    """Where the report goes (default: the first DIR)."""
    threshold: float | None = None
    """Success threshold, metres (default: the one the trials ran with)."""


def collect(dirs: list[Path]) -> dict[str, dict[str, list[dict[str, Any]]]]:
    found: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for d in dirs:
        if not Path(d).is_dir():
            raise MoreError(f"{d}: no such folder")
        for path in sorted(Path(d).glob("*/*/trial_*.json")):
            try:
                t = json.loads(path.read_text())
                task, method = str(t["task"]), str(t["method"])
            except (ValueError, KeyError) as exc:
                raise MoreError(f"{path}: not a trial summary ({exc!r})") from None
            found.setdefault(task, {}).setdefault(method, []).append(t)
    if not found:
        raise MoreError(
            f"no trials (<task>/<method>/trial_*.json) under {', '.join(map(str, dirs))}"
        )
    return found


def curve(trials: list[dict[str, Any]]) -> np.ndarray:
    """Mean CD after probing (step 0) and after each planning step, padded by last value."""
    runs = [t["cd_per_step"] for t in trials if t.get("cd_per_step")]
    n = max(len(r) for r in runs)
    return np.array([r + [r[-1]] * (n - len(r)) for r in runs]).mean(axis=0)


def report(cfg: ReportConfig) -> dict[str, Any]:
    if not cfg.dirs:
        raise MoreError("give at least one run folder: more report DIR [DIR ...]")
    found = collect(cfg.dirs)
    out = cfg.out or cfg.dirs[0]
    thresholds = {t["threshold"] for m in found.values() for ts in m.values() for t in ts}
    threshold = cfg.threshold if cfg.threshold is not None else max(thresholds)
    res: dict[str, Any] = {"tasks": {}, "threshold": threshold}
    for task, methods in sorted(found.items()):
        res["tasks"][task] = {m: summarise(ts, threshold) for m, ts in sorted(methods.items())}
        _plots(task, methods, threshold, Path(out))
    write_json_atomic(Path(out) / "mpc.json", res)
    with atomic_path(Path(out) / "mpc.md") as tmp:
        tmp.write_text(markdown(res))
    return res


def markdown(res: dict[str, Any]) -> str:
    lines = [f"Success: final Chamfer distance (L2, bidirectional) under "
             f"{res['threshold'] * 1e3:g} mm.", "",
             "| task | method | trials | faults | success | final CD mean (mm) | median (mm) |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for task, methods in res["tasks"].items():
        for m, r in methods.items():
            lines.append(
                f"| {task} | {m} | {r['trials']} | {r['faults']} | "
                f"{r['success_rate'] * 100:.0f} % | {r['final_cd_mean'] * 1e3:.1f} | "
                f"{r['final_cd_median'] * 1e3:.1f} |"
            )
    return "\n".join(lines) + "\n"


def _plots(
    task: str, methods: dict[str, list[dict[str, Any]]], threshold: float, out: Path
) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for m, ts in sorted(methods.items()):
        done = [t for t in ts if t.get("cd_per_step")]
        if not done:
            continue
        c = curve(done) * 1e3
        ax.plot(np.arange(len(c)), c, marker="o", label=f"{m} ({len(done)} trials)")
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_xlabel("planning step (0: after probing)")
    ax.set_ylabel("Chamfer distance to goal (mm)")
    ax.set_title(task)
    ax.legend()
    fig.tight_layout()
    _save(fig, out / f"{task}_cd_steps.png")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 3.5))
    finals = {m: np.array([t["final_cd"] for t in ts if t.get("final_cd") is not None])
              for m, ts in methods.items()}  # fmt: skip
    top = max(3 * threshold, max(float(f.max()) for f in finals.values() if len(f)))
    grid = np.linspace(0.0, top, 100)
    for m, f in sorted(finals.items()):
        ax.plot(grid * 1e3, [(f < g).mean() if len(f) else 0 for g in grid], label=m)
    ax.axvline(threshold * 1e3, color="grey", ls="--", lw=0.8)
    ax.set_xlabel("error threshold: final Chamfer distance (mm)")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1.02)
    ax.set_title(task)
    ax.legend()
    fig.tight_layout()
    _save(fig, out / f"{task}_success.png")
    plt.close(fig)


def _save(fig: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)

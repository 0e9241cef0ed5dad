"""``more report``: the paper's Fig. 4 plots and a summary table from ``more run`` folders.

It reads every ``<task>/<method>/trial_*.json`` under the given folders and writes,
into ``--out``:

- ``mpc.json``: ``{"tasks": {TASK: {METHOD: {"success_rate", "final_cd_mean",
  "final_cd_median", "trials", "faults"}}}, "threshold": f}`` (distances in metres;
  ``faults``: trials stopped by a driver fault, counted as failures), plus
  ``"sources"`` (the folder each row came from) and ``"notes"``;
- ``mpc.md``: the same as a table (distances in mm), with each row's folder.

Rows never mix settings: a task and method run in several folders with other
settings (goal, model, planner options, perception: ``trials.SETTINGS``) get one
row per folder, labelled ``method@folder``, and a note names what differs.
- ``<task>_cd_steps.png``: mean Chamfer distance to the goal against planning step,
  one line per method (a trial that stopped early keeps its last value);
- ``<task>_success.png``: success rate against the error threshold, one line per method.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, NamedTuple

import numpy as np
import tyro

from more.core.errors import MoreError
from more.core.figures import pyplot, save_figure
from more.core.folders import describe_kind, folder_kind, require_kind
from more.core.io import atomic_path, read_json, write_json_atomic
from more.plan.trials import SETTINGS, settings_differ, success_finals, summarise


@dataclass
class ReportConfig:
    """``more report``: tabulate and plot the trials of one or more ``more run`` folders."""

    dirs: Annotated[
        list[Path],
        tyro.conf.Positional,
        tyro.conf.arg(metavar="DIR [DIR ...]", help="one or more more-run folders (--out)"),
    ] = field(default_factory=list)
    out: Path | None = None
    """Where the report goes (default: the first DIR)."""
    threshold: float | None = None
    """Success threshold, metres (default: the one the trials ran with)."""

    def __post_init__(self) -> None:
        if self.threshold is not None and not self.threshold > 0:
            raise MoreError(f"--threshold must be > 0 metres, got {self.threshold}")
        kind = folder_kind(self.out) if self.out is not None else None
        if kind not in (None, "trials"):  # a report beside trials or in a folder of its own
            raise MoreError(f"--out {self.out} holds {describe_kind(kind)}; "
                            "choose another --out")  # fmt: skip


Trials = dict[str, dict[str, list[dict[str, Any]]]]


class Collected(NamedTuple):
    trials: Trials
    """task -> row label (the method, or method@folder when settings differ) -> trials"""
    sources: dict[str, dict[str, list[str]]]
    """task -> row label -> the folders its trials came from"""
    notes: list[str]
    """One line per task and method split into rows, naming the settings that differ."""


def _settings(folder: Path) -> dict[str, Any]:
    """What a <task>/<method> folder's trials share (its config.json), for the mixing check."""
    path = folder / "config.json"
    if not path.is_file():
        return {}  # trials from before configs were kept: nothing to compare
    cfg = read_json(path, "a trials config")
    if not isinstance(cfg, dict):
        raise MoreError(f"{path}: a trials config is a JSON object")
    return {k: cfg.get(k) for k in SETTINGS if k in cfg}


def collect(dirs: list[Path]) -> Collected:
    """Every trial summary under ``dirs``, grouped so that no row mixes settings.

    Trials of one task and method from several folders share a row when their
    settings (goal, model, planner options, perception, ...) are the same; otherwise
    each folder gets its own row, labelled ``method@folder``. A scene seed that two
    folders both ran with the same settings would count one trial twice: refused.
    """
    groups: dict[tuple[str, str], list[tuple[Path, dict[str, Any], list[dict[str, Any]]]]] = {}
    for d in dirs:
        if not Path(d).is_dir():
            raise MoreError(f"{d}: no such folder")
        require_kind(Path(d), "trials", "more report")
        for folder in sorted(p for p in Path(d).glob("*/*") if p.is_dir()):
            paths = sorted(folder.glob("trial_*.json"))
            if not paths:
                continue
            trials = [_trial(p) for p in paths]
            task, method = trials[0]["task"], trials[0]["method"]
            groups.setdefault((task, method), []).append((Path(d), _settings(folder), trials))
    if not groups:
        raise MoreError(
            f"no trials (<task>/<method>/trial_*.json) under {', '.join(map(str, dirs))}"
        )
    found: Trials = {}
    sources: dict[str, dict[str, list[str]]] = {}
    notes = []
    for (task, method), parts in sorted(groups.items()):
        first = parts[0][1]
        differ = sorted({k for _, s, _ in parts for k in settings_differ(s, first)})
        same = not differ
        if differ:
            notes.append(f"{task}/{method}: one row per folder; they differ in {', '.join(differ)}")
        for d, _, trials in parts:
            label = method if same else f"{method}@{d}"
            rows = found.setdefault(task, {}).setdefault(label, [])
            seen = {t.get("seed") for t in rows}
            twice = sorted(s for s in {t.get("seed") for t in trials} & seen if s is not None)
            if twice:
                raise MoreError(
                    f"{task}/{method}: seed {twice[0]} was run in more than one of "
                    f"{', '.join(str(p[0]) for p in parts)} with the same settings; "
                    "give each trial's folder once"
                )
            rows.extend(trials)
            sources.setdefault(task, {}).setdefault(label, []).append(str(d))
    return Collected(found, sources, notes)


def _trial(path: Path) -> dict[str, Any]:
    t = read_json(path, "a trial summary")
    if not isinstance(t, dict) or not isinstance(t.get("task"), str) or "method" not in t:
        raise MoreError(f"{path}: not a trial summary (no task and method)")
    return t


def curve(trials: list[dict[str, Any]]) -> np.ndarray:
    """Mean CD after probing (step 0) and after each planning step, padded by last value."""
    runs = [t["cd_per_step"] for t in trials if t.get("cd_per_step")]
    n = max(len(r) for r in runs)
    return np.array([r + [r[-1]] * (n - len(r)) for r in runs]).mean(axis=0)


def report(cfg: ReportConfig) -> dict[str, Any]:
    if not cfg.dirs:
        raise MoreError("give at least one run folder: more report DIR [DIR ...]")
    found, sources, notes = collect(cfg.dirs)
    out = cfg.out or cfg.dirs[0]
    thresholds = {t["threshold"] for m in found.values() for ts in m.values() for t in ts}
    threshold = cfg.threshold if cfg.threshold is not None else max(thresholds)
    if len(thresholds) > 1 or threshold not in thresholds:
        ran = ", ".join(f"{t * 1e3:g}" for t in sorted(thresholds))
        notes.append(f"the trials ran at success thresholds of {ran} mm (each stopped at its "
                     f"own); every row here is judged at {threshold * 1e3:g} mm")  # fmt: skip
    res: dict[str, Any] = {"tasks": {}, "threshold": threshold, "sources": sources,
                           "notes": notes}  # fmt: skip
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
             "| task | method | trials | faults | success | final CD mean (mm) | median (mm) "
             "| folder |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    sources = res.get("sources", {})
    for task, methods in res["tasks"].items():
        for m, r in methods.items():
            where = ", ".join(sources.get(task, {}).get(m, []))
            lines.append(
                f"| {task} | {m} | {r['trials']} | {r['faults']} | "
                f"{r['success_rate'] * 100:.0f} % | {r['final_cd_mean'] * 1e3:.1f} | "
                f"{r['final_cd_median'] * 1e3:.1f} | {where} |"
            )
    notes = res.get("notes", [])
    return "\n".join(lines + (["", *notes] if notes else [])) + "\n"


def _plots(
    task: str, methods: dict[str, list[dict[str, Any]]], threshold: float, out: Path
) -> None:
    _cd_steps_plot(task, methods, out / f"{task}_cd_steps.png")
    _success_plot(task, methods, threshold, out / f"{task}_success.png")


def _cd_steps_plot(task: str, methods: dict[str, list[dict[str, Any]]], path: Path) -> None:
    import matplotlib.ticker

    fig, ax = pyplot().subplots(figsize=(5, 3.5))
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
    save_figure(fig, path, dpi=120)


def _success_plot(
    task: str, methods: dict[str, list[dict[str, Any]]], threshold: float, path: Path
) -> None:
    fig, ax = pyplot().subplots(figsize=(5, 3.5))
    finals = {m: success_finals(ts) for m, ts in methods.items()}
    top = max(3 * threshold, max((float(f.max()) for f in finals.values() if len(f)), default=0))
    grid = np.linspace(0.0, top, 100)
    for m, f in sorted(finals.items()):
        # Trials without a final distance (a fault before any) count as failures.
        n = summarise(methods[m], threshold)["trials"]
        rate = [(f < g).sum() / n if n else 0.0 for g in grid]
        ax.plot(grid * 1e3, rate, label=f"{m} ({n} trials)")
    ax.axvline(threshold * 1e3, color="grey", ls="--", lw=0.8,
               label=f"success threshold ({threshold * 1e3:g} mm)")  # fmt: skip
    ax.set_xlabel("error threshold: final Chamfer distance (mm)")
    ax.set_ylabel("success rate (share of trials)")
    ax.set_ylim(0, 1.02)
    ax.set_title(task)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)

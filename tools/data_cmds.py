"""``more data info | check | show | import-runs``: thin wrappers over core.episode,
core.show and plan.import_runs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from more.core.episode import check_dataset, episode_at, summarise
from more.core.errors import MoreError
from more.tools.args import parse

TOP_OBJECTS = 20

# The dataset folder argument: a dataset (holds manifest.json) or a parent of several.
DatasetDir = Annotated[
    Path,
    tyro.conf.Positional,
    tyro.conf.arg(metavar="DIR", help="dataset folder, or a parent folder of several"),
]


@dataclass
class InfoConfig:
    """Summarise a dataset folder, or a parent folder holding several datasets."""

    dir: DatasetDir


@dataclass
class CheckConfig:
    """Validate every shard (every array read and checked) and the manifest counts."""

    dir: DatasetDir
    progress: bool = True
    """A bar over the shards, on stderr."""


@dataclass
class ShowConfig:
    """Plot one episode as a PNG strip, or record it for the rerun viewer (.rrd)."""

    dir: DatasetDir
    out: Path
    """output file: .png (frame strip) or .rrd (rerun recording)"""
    episode: int = 0
    """episode index, counted across the dataset's shards in order"""
    frames: int = 6
    """panels in a PNG strip (at least 1)"""

    def __post_init__(self) -> None:
        if self.episode < 0:
            raise MoreError(f"--episode must be >= 0, got {self.episode}")
        if self.frames < 1:
            raise MoreError(f"--frames must be at least 1, got {self.frames}")
        suffix = self.out.suffix.lower()
        if suffix not in (".png", ".rrd"):
            raise MoreError(
                f"{self.out}: unknown output type {suffix or '(none)'!r}; use .png or .rrd"
            )


def _counts(title: str, counts: dict[str, int], top: int | None = None) -> list[str]:
    lines = [f"{title}:"]
    items = list(counts.items())
    shown = items if top is None else items[:top]
    width = max((len(k) for k, _ in shown), default=0)
    lines += [f"  {k:<{width}}  {v:>7}" for k, v in shown]
    rest = items[len(shown) :]
    if rest:
        lines.append(f"  ... {len(rest)} more, {sum(v for _, v in rest)} episodes")
    if not items:
        lines.append("  (none)")
    return lines


def _splits(splits: dict[str, dict[str, int]]) -> list[str]:
    """Per regime, the episodes of each held-out split (what train and eval read)."""
    lines = ["splits (train / val / test / test-tools episodes):"]
    width = max((len(g) for g in splits), default=0)
    for g, c in splits.items():
        counts = " / ".join(f"{c.get(s, 0):>5}" for s in ("train", "val", "test", "test-tools"))
        lines.append(f"  {g:<{width}}  {counts}")
    if not splits:
        lines.append("  (none)")
    return lines


def _range(r: dict[str, Any] | None) -> str:
    return (
        "-" if r is None else (f"{r['min']}" if r["min"] == r["max"] else f"{r['min']}–{r['max']}")
    )


def format_summary(s: dict[str, Any]) -> str:
    lines = [
        f"{s['root']}: {len(s['datasets'])} dataset(s), {s['shards']} shards, "
        f"{s['episodes']} episodes",
    ]
    if len(s["datasets"]) > 1:
        lines += [f"  {d}" for d in s["datasets"]]
    lines += _counts("regimes", s["regimes"])
    lines += _splits(s["splits"])
    lines += _counts("action kinds", s["action_kinds"])
    lines += _counts(f"objects (top {TOP_OBJECTS})", s["objects"], TOP_OBJECTS)
    lines += _counts("tools", s["tools"])
    lines += _counts("simulators", s["simulators"])
    lines.append(f"frames per episode:  {_range(s['frames'])}")
    lines.append(f"object points:       {_range(s['object_points'])}")
    lines.append(f"tool points:         {_range(s['tool_points'])}")
    lines.append("params:")
    width = max((len(k) for k in s["params"]), default=0)
    for name, r in s["params"].items():
        lines.append(
            f"  {name:<{width}}  {r['min']:.4g} – {r['max']:.4g}  ({r['episodes']} episodes)"
        )
    if not s["params"]:
        lines.append("  (none)")
    total = sum(s["discarded"].values())
    lines += _counts(f"discarded ({total})", s["discarded"])
    return "\n".join(lines)


def info(argv: list[str]) -> int:
    cfg = parse(InfoConfig, argv, "more data info")
    print(format_summary(summarise(cfg.dir)))
    return 0


def check(argv: list[str]) -> int:
    from tqdm import tqdm

    from more.core.episode import dataset_shards

    cfg = parse(CheckConfig, argv, "more data check")
    total = len(dataset_shards(cfg.dir))  # a folder with no dataset: check_dataset's line
    with tqdm(total=total, desc="check", unit="shard", disable=not cfg.progress) as bar:
        report = check_dataset(cfg.dir, progress=bar.update)
    for line in report.warnings:
        print(f"warning: {line}")
    for line in report.faults:
        print(f"fault: {line}")
    summary = f"{report.shards} shards, {report.episodes} episodes ok"
    if report.faults:
        summary += f"; {len(report.faults)} fault(s)"
    print(summary)
    return 0 if report.ok else 1


def show(argv: list[str]) -> int:
    cfg = parse(ShowConfig, argv, "more data show")
    suffix = cfg.out.suffix.lower()
    ep = episode_at(cfg.dir, cfg.episode)
    from more.core.show import plot_episode_strip, record_episode_rrd

    if suffix == ".png":
        plot_episode_strip(ep, cfg.out, frames=cfg.frames)
    else:
        record_episode_rrd(ep, cfg.out)
    print(f"wrote {cfg.out}")
    return 0


def check_task_regimes(cfg: Any) -> None:
    """Refuse simulated trials of a task of another regime than ``--regime`` (push-box
    trials imported as grasps): in the simulator a task's regime is known. A real robot's
    (or the twin's) trials take the regime given: the object on the table may be another
    kind than the task's."""
    from more.core.io import read_json
    from more.plan.import_runs import trial_summaries
    from more.sim.tasks import TASKS

    # the method folders only: the logs are read once, by the import
    folders = {s.parent for root in cfg.runs for s in trial_summaries(root, cfg.tasks)}
    for folder in sorted(folders):
        task = folder.parent.name
        if task not in TASKS or TASKS[task].regime == cfg.regime:
            continue
        if read_json(folder / "config.json", "the run's config").get("driver") == "real":
            continue
        raise MoreError(
            f"--regime {cfg.regime}, but {folder} holds simulated {task} trials, which are "
            f"{TASKS[task].regime}: import them with --regime {TASKS[task].regime}, or choose "
            "the tasks with --tasks"
        )


def import_runs_cmd(argv: list[str]) -> int:
    from more.plan.import_runs import ImportConfig, import_runs

    cfg = parse(ImportConfig, argv, "more data import-runs")
    check_task_regimes(cfg)
    res = import_runs(cfg)
    print(f"{cfg.out}: {res.episodes} episode(s) of {cfg.regime} ({cfg.split}), {res.frames} "
          f"frame(s); {res.shards_written} shard(s) written, {res.shards_kept} kept")  # fmt: skip
    if res.frames_left_out:
        print(f"{res.frames_left_out} frame(s) left out: pieces between transits shorter than "
              "a training window")  # fmt: skip
    for summary, why in res.skipped.items():
        print(f"skipped {summary}: {why}")
    return 0

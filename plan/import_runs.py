"""``more data import-runs``: trial logs (sim, twin or real) -> a dataset of episodes.

more data import-runs runs/real --regime rigid_np --out data/real
more train data --mix sim=1,real=1 --out runs/mixed        # data/sim beside data/real

Each ``DIR/<task>/<method>/trial_<seed>.h5`` that ``more run`` wrote becomes
episodes of the dataset schema (:mod:`more.core.episode`): its observed object and
tool points and tool poses, frame for frame, at the observations' period (the median
step of their stamps; the pauses while the planner thinks are still frames, with
nothing moving). A transit (to a push's start, or a grasp's closing: many control
periods logged as one observation, its frame's phase ``transit`` in the log) ends an
episode: the next one starts at that frame, so no episode holds a step the robot did
not take in one period. (A log without phases is cut where a frame comes more than 1.5
periods after the one before with something moved, or where the tool moved further
than 1.5 periods at the planner's speed limit.) Pieces shorter than ``MIN_FRAMES`` are
left out (counted). What a trial log cannot say is
given or derived: the regime (``--regime``), the action (a grasp for ``deform_p``,
else a push), the split (``--split``), and the object and tool (the run's
``--object``/``--tool``, else ``task:<task>``). ``simulator`` names where it ran:
``real``, ``twin`` or ``sim``.

Shards are written atomically, in sorted trial order, ``--shard-size`` trials each;
a rerun keeps the shards already complete (the same trials) and writes the rest.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro
from tqdm import tqdm

from more.core.episode import (
    REGIMES,
    SPLIT_NAMES,
    Episode,
    read_shard_info,
    rebuild_manifest,
    shard_name,
    write_shard,
)
from more.core.errors import MoreError
from more.core.folders import check_folder, claim_folder, require_kind
from more.core.io import read_json


@dataclass
class ImportConfig:
    """``more data import-runs``: the trial logs of ``more run`` folders as a dataset."""

    runs: Annotated[
        tuple[Path, ...],
        tyro.conf.Positional,
        tyro.conf.arg(metavar="RUNS", help_behavior_hint="(required)"),
    ]
    """Trial folders (``more run --out DIR``), one or more."""
    regime: str
    """The regime of every imported episode: rigid_np, deform_np or deform_p."""
    out: Path
    """Dataset folder to write (shards and manifest.json)."""
    split: str = "train"
    """The split the episodes join: train, val or test."""
    shard_size: int = 64
    """Trials per shard."""
    tasks: tuple[str, ...] = ()
    """Only these tasks' trials (``DIR/<task>/...``; default: every task's)."""
    progress: bool = True

    def __post_init__(self) -> None:
        self.runs = tuple(Path(r) for r in self.runs)
        self.out = Path(self.out)
        if not self.runs:
            raise MoreError("give at least one trials folder (more run --out DIR)")
        if self.regime not in REGIMES:
            raise MoreError(f"--regime {self.regime!r} is not one of {', '.join(REGIMES)}")
        if self.split not in SPLIT_NAMES:
            raise MoreError(f"--split {self.split!r} is not one of {', '.join(SPLIT_NAMES)}")
        if self.shard_size < 1:
            raise MoreError("--shard-size must be at least 1")


@dataclass
class ImportResult:
    episodes: int
    shards_written: int
    shards_kept: int
    frames: int
    skipped: dict[str, str]
    """Trials left out (no log, or a single frame), and why."""
    frames_left_out: int = 0
    """Frames of pieces shorter than ``MIN_FRAMES`` (see the module docstring)."""


def trial_summaries(root: Path, tasks: tuple[str, ...] = ()) -> list[Path]:
    """``root/<task>/<method>/trial_NNNN.json`` (of ``tasks``, when given), sorted."""
    found = sorted(root.glob("*/*/trial_*.json"))
    return [s for s in found if not tasks or s.parent.parent.name in tasks]


def trial_logs(
    runs: tuple[Path, ...], tasks: tuple[str, ...] = ()
) -> tuple[list[Path], dict[str, str]]:
    """Every trial log under the folders (of ``tasks``, when given), sorted; trials without
    a log, with their status."""
    logs: list[Path] = []
    skipped: dict[str, str] = {}
    for root in runs:
        require_kind(root, "trials", "RUNS")
        for summary in trial_summaries(root, tasks):
            log = summary.with_suffix(".h5")
            if not log.is_file():
                status = read_json(summary, "a trial summary").get("status", "?")
                skipped[str(summary)] = f"no trial log (status {status})"
            elif _frames(log) < 2:  # an episode is a motion: two frames at least
                skipped[str(summary)] = f"{_frames(log)} frame in its log"
            else:
                logs.append(log)
    if not logs:
        which = f" of task {', '.join(tasks)}" if tasks else ""
        raise MoreError(f"no trial log (trial_NNNN.h5){which} under {', '.join(map(str, runs))}")
    return logs, skipped


MIN_FRAMES = 11
"""The shortest piece of a trial kept as an episode: one training window of the
default configs (8 history frames, 3 predicted; a push's piece is its start and its
10 waypoints)."""
MOVED_M = 0.001
"""A gap between two observations with a point moved this far is not a pause."""


def pieces(
    obj: np.ndarray, tool: np.ndarray, stamps: np.ndarray, dt: float, transit: np.ndarray | None
) -> list[slice]:
    """The runs of frames one control period apart (or paused, nothing moving), in order:
    cut before every frame ``transit`` marks, or, for a log without phases, where the
    stamps and the motion say a transit happened. (A twin's stamps are wall time, each
    frame its renders' seconds: only the phases read it right.)"""
    from more.plan.driver import Limits

    reach = 1.5 * Limits().max_speed * dt  # the farthest a tool goes in a period, and some
    starts = [0]
    for k in range(1, len(stamps)):
        if transit is not None:
            cut = bool(transit[k])
        else:
            gap = stamps[k] - stamps[k - 1] > 1.5 * dt
            tool_step = float(np.linalg.norm(tool[k] - tool[k - 1], axis=-1).max())
            moved = max(float(np.abs(obj[k] - obj[k - 1]).max()), tool_step)
            cut = (gap and moved > MOVED_M) or tool_step > reach
        if cut:
            starts.append(k)
    ends = [*starts[1:], len(stamps)]
    return [slice(a, b) for a, b in zip(starts, ends, strict=True)]


def read_trial(log: Path, cfg: ImportConfig) -> tuple[list[Episode], int]:
    """One trial log's episodes, and how many frames were left out (pieces under
    ``MIN_FRAMES``); see the module docstring for what is derived."""
    import h5py

    run = read_json(log.parent / "config.json", "the run's config")
    try:
        with h5py.File(log, "r") as f:
            summary = json.loads(f.attrs["summary"])
            g = f["frames"]
            obj = np.asarray(g["object_points"], np.float32)
            tool = np.asarray(g["tool_points"], np.float32)
            poses = np.asarray(g["tool_pose"], np.float32)
            stamps = np.asarray(g["stamp"], np.float64)
            transit = None
            if "phase" in g and "phases" in g.attrs:
                names = json.loads(g.attrs["phases"])
                if "transit" in names:
                    transit = np.asarray(g["phase"]) == names.index("transit")
    except (OSError, KeyError, ValueError) as exc:
        raise MoreError(f"{log}: not a trial log of more run ({exc})") from None
    steps = np.diff(stamps)
    steps = steps[steps > 0]
    if len(steps) == 0:
        raise MoreError(f"{log}: its observations' stamps never advance; no period to give")
    task = str(summary["task"])
    where = "sim" if run.get("driver") != "real" else "twin" if run.get("twin") else "real"
    info = {
        "object_split": cfg.split, "source": f"{log.parent.parent.name}/{log.parent.name}/"
        f"{log.name}", "task": task, "method": summary.get("method"),
        "status": summary.get("status"), "driver": run.get("driver"),
    }  # fmt: skip
    dt = float(np.median(steps))
    out, left = [], 0
    for k, s in enumerate(pieces(obj, tool, stamps, dt, transit)):
        if s.stop - s.start < MIN_FRAMES:
            left += s.stop - s.start
            continue
        out.append(Episode(
            obj[s], tool[s], cfg.regime, "grasp" if cfg.regime == "deform_p" else "push",
            run.get("object") or f"task:{task}", run.get("tool") or f"task:{task}", {},
            int(summary["seed"]), where, "", dt, poses[s],
            {**info, "piece": k, "first_frame": s.start},
        ))  # fmt: skip
    return out, left


def import_runs(cfg: ImportConfig) -> ImportResult:
    """Write the trials of ``cfg.runs`` as the dataset ``cfg.out`` (resumable)."""
    logs, skipped = trial_logs(cfg.runs, cfg.tasks)
    check_folder(cfg.out, "dataset")
    chunks = [logs[i : i + cfg.shard_size] for i in range(0, len(logs), cfg.shard_size)]
    claim_folder(cfg.out, "dataset")
    written = kept = frames = left = 0
    bar = tqdm(total=len(logs), desc="import-runs", unit="trial", disable=not cfg.progress)
    for k, chunk in enumerate(chunks):
        path = cfg.out / shard_name(k)
        # Absolute, so a rerun from another directory (or with the runs typed another
        # way) recognises its shards; shards of before kept the paths as typed.
        sources = [str(p.resolve()) for p in chunk]
        if path.is_file():
            _, info = read_shard_info(path)
            if info.get("sources") not in (sources, [str(p) for p in chunk]):
                raise MoreError(
                    f"{path} holds other trials than this import's shard {k} (the runs "
                    "changed since); import into a new --out"
                )
            if "frames" not in info:  # written before logs were cut at their transits
                raise MoreError(
                    f"{path} holds whole trial logs, transits included (an import of before "
                    "they were cut); import into a new --out"
                )
            kept += 1
            frames += int(info.get("frames", 0))
            left += int(info.get("frames_left_out", 0))
        else:
            episodes, short = [], 0
            for p in chunk:
                got, dropped = read_trial(p, cfg)
                episodes += got
                short += dropped
            n = sum(len(e.object_points) for e in episodes)
            write_shard(path, episodes, {"sources": sources, "discarded": [], "frames": n,
                                         "frames_left_out": short})  # fmt: skip
            written += 1
            frames, left = frames + n, left + short
        bar.update(len(chunk))
    bar.close()
    config = {"import_runs": [str(r.resolve()) for r in cfg.runs], "regime": cfg.regime,
              "split": cfg.split, "shard_size": cfg.shard_size}  # fmt: skip
    manifest = rebuild_manifest(cfg.out, config)
    return ImportResult(manifest["episodes"], written, kept, frames, skipped, left)


def _frames(log: Path) -> int:
    import h5py

    try:
        with h5py.File(log, "r") as f:
            return int(f["frames/object_points"].shape[0])
    except (OSError, KeyError) as exc:
        raise MoreError(f"{log}: not a trial log of more run ({exc})") from None

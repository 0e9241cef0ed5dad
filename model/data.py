"""Training windows streamed from episode shards.

A window at frame t of an episode holds

- ``obj_hist (H', N, 3)``: object frames t-H'+1 .. t;
- ``tool_seq (H'+S, M, 3)``: tool frames t-H'+1 .. t+S (history, current, then
  the S commanded next positions);
- ``target (S, N, 3)``: object frames t+1 .. t+S;
- ``regime``: the index of the episode's regime in ``ModelConfig.experts``.

The split of an episode is its object's held-out split, which the sim stage
records as ``info["object_split"]`` (the model never imports the asset library),
or ``test-tools`` when its tool is held out (``info["tool_split"]``; see
:func:`more.core.episode.episode_split`): training reads only episodes whose
object and tool are both in the train split.

Streaming (:class:`ShardStream`): each epoch the shard list is shuffled with
the run's seed, dealt to the distributed ranks (shard k of the shuffled list to
rank k mod world) and then to the loader's worker processes the same way. A
worker reads its shards, cuts windows, shuffles them in a buffer of a few
shards and emits whole batches, so the batch sequence is a pure function of
(seed, rank, world, workers): a resumed run skips the batches it already
consumed and sees exactly what an uninterrupted run would. The stream is
endless (epochs follow each other), so every rank runs the same number of steps.

Mixing (:class:`MixedStream`, ``more train --mix sim=1,real=1``): one such stream per
named dataset, each with its share of the batch; a batch joins one batch of each.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from more.core.episode import (
    EPISODE_SPLITS,
    Episode,
    dataset_shards,
    episode_split,
    read_episode,
    read_shard,
)
from more.core.errors import MoreError
from more.model.config import ModelConfig

SPLITS = (*EPISODE_SPLITS, "all")


@dataclass(frozen=True)
class EpisodeRef:
    shard: Path
    index: int  # 0-based position in the shard
    regime: str
    split: str
    object_id: str
    frames: int

    @property
    def name(self) -> str:
        return f"{self.shard}: episode {self.index} ({self.object_id})"


class EmptySplit(MoreError):
    """A dataset holds no episode of the split asked for (its other checks passed)."""


def split_of_episode(ep: Episode) -> str:
    return episode_split(ep)


def scan(root: Path | str, split: str, cfg: ModelConfig) -> list[EpisodeRef]:
    """Every episode of ``split`` under ``root``, checked against the config's shapes.

    Raises one-line errors for an empty split, wrong point counts or too few frames.
    """
    if split not in SPLITS:
        raise MoreError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    root = Path(root)
    refs: list[EpisodeRef] = []
    need = cfg.history + cfg.horizon
    for shard in dataset_shards(root):
        for i, ep in enumerate(read_shard(shard, lazy=True)):
            where = f"{shard}: episode {i}"
            if ep.num_object_points != cfg.object_points or ep.num_tool_points != cfg.tool_points:
                raise MoreError(
                    f"{where} has {ep.num_object_points} object / {ep.num_tool_points} tool "
                    f"points, but config {cfg.name} expects {cfg.object_points} / "
                    f"{cfg.tool_points} (regenerate the data or set --object-points/--tool-points)"
                )
            if ep.num_frames < need:
                raise MoreError(
                    f"{where} has {ep.num_frames} frames; windows need history {cfg.history} "
                    f"+ horizon {cfg.horizon} = {need}"
                )
            if ep.regime not in cfg.experts:
                raise MoreError(f"{where}: regime {ep.regime} has no expert in this config")
            s = split_of_episode(ep)
            if split in ("all", s):
                refs.append(EpisodeRef(shard, i, ep.regime, s, ep.object_id, ep.num_frames))
    if not refs:
        what = "with a held-out tool" if split == "test-tools" else f"of a {split} object"
        raise EmptySplit(f"{root}: the {split} split is empty (no episode {what})")
    return refs


def point_counts(root: Path | str) -> tuple[int, int]:
    """``(object_points, tool_points)`` of the first episode under ``root``."""
    shards = dataset_shards(Path(root))
    ep = read_episode(shards[0], 0, lazy=True)
    return ep.num_object_points, ep.num_tool_points


def check_finite(ep: Episode, ref: EpisodeRef) -> None:
    for name in ("object_points", "tool_points"):
        arr = getattr(ep, name)
        if not np.isfinite(arr).all():
            bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
            raise MoreError(f"{ref.name}: {bad} NaN/inf value(s) in {name}")


def episode_windows(ep: Episode, cfg: ModelConfig, steps: int) -> dict[str, np.ndarray]:
    """All windows of one episode, stacked: obj_hist (W, H', N, 3), tool_seq, target."""
    h, s = cfg.history, steps
    obj, tool = ep.object_points, ep.tool_points
    starts = range(h - 1, ep.num_frames - s)
    return {
        "obj_hist": np.stack([obj[t - h + 1 : t + 1] for t in starts]).astype(np.float32),
        "tool_seq": np.stack([tool[t - h + 1 : t + s + 1] for t in starts]).astype(np.float32),
        "target": np.stack([obj[t + 1 : t + s + 1] for t in starts]).astype(np.float32),
    }


class Batch(NamedTuple):
    obj_hist: torch.Tensor  # (B, H', N, 3)
    tool_seq: torch.Tensor  # (B, H'+S, M, 3)
    target: torch.Tensor  # (B, S, N, 3)
    regime: torch.Tensor  # (B,) long


class BadData(NamedTuple):
    """What a worker sends instead of a batch when an episode is unusable."""

    message: str


class ShardStream(IterableDataset):
    """An endless, deterministic stream of training batches (see the module docstring)."""

    def __init__(
        self,
        refs: list[EpisodeRef],
        cfg: ModelConfig,
        batch_size: int,
        seed: int,
        rank: int = 0,
        world: int = 1,
        shuffle_shards: int = 4,
    ) -> None:
        self.cfg = cfg
        self.batch_size = batch_size
        self.seed = seed
        self.rank, self.world = rank, world
        self.shuffle_shards = shuffle_shards
        by_shard: dict[Path, list[EpisodeRef]] = {}
        for r in refs:
            by_shard.setdefault(r.shard, []).append(r)
        self.shards = sorted(by_shard.items(), key=lambda kv: str(kv[0]))
        if len(self.shards) < world:
            raise MoreError(
                f"{len(self.shards)} shard(s) hold this split but there are {world} ranks; "
                "every rank needs at least one shard (use smaller --shard-size when generating)"
            )

    def _worker(self) -> tuple[int, int]:
        info = get_worker_info()
        return (0, 1) if info is None else (info.id, info.num_workers)

    def __iter__(self) -> Iterator[Batch | BadData]:
        wid, nw = self._worker()
        for epoch in itertools.count():
            emitted = 0
            for item in self._epoch(epoch, wid, nw):
                emitted += 1
                yield item
                if isinstance(item, BadData):
                    return
            if emitted == 0:
                return  # this worker's shards hold fewer windows than a batch: it ends

    def _epoch(self, epoch: int, wid: int, nw: int) -> Iterator[Batch | BadData]:
        rng = np.random.default_rng([self.seed, epoch])
        order = rng.permutation(len(self.shards))
        mine = order[self.rank :: self.world][wid::nw]
        if len(mine) == 0:
            return
        wrng = np.random.default_rng([self.seed, epoch, self.rank, wid])
        labels = {r: i for i, r in enumerate(self.cfg.experts)}
        for chunk_start in range(0, len(mine), self.shuffle_shards):
            parts: list[dict[str, np.ndarray]] = []
            for k in mine[chunk_start : chunk_start + self.shuffle_shards]:
                path, refs = self.shards[int(k)]
                episodes = read_shard(path, lazy=True)
                for ref in refs:
                    ep = episodes[ref.index]
                    try:
                        check_finite(ep, ref)
                    except MoreError as exc:
                        yield BadData(str(exc))
                        return
                    w = episode_windows(ep, self.cfg, self.cfg.horizon)
                    w["regime"] = np.full(len(w["target"]), labels[ref.regime], np.int64)
                    parts.append(w)
            if not parts:
                continue
            pool = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            perm = wrng.permutation(len(pool["target"]))
            for b in range(len(perm) // self.batch_size):
                sel = np.sort(perm[b * self.batch_size : (b + 1) * self.batch_size])
                yield Batch(
                    torch.from_numpy(pool["obj_hist"][sel]),
                    torch.from_numpy(pool["tool_seq"][sel]),
                    torch.from_numpy(pool["target"][sel]),
                    torch.from_numpy(pool["regime"][sel]),
                )


def parse_mix(text: str) -> dict[str, float]:
    """``sim=1,real=1`` -> ``{"sim": 1.0, "real": 1.0}`` (names unique, weights > 0)."""
    out: dict[str, float] = {}
    for part in text.split(","):
        name, eq, w = part.strip().partition("=")
        try:
            weight = float(w) if eq else float("nan")
        except ValueError:
            weight = float("nan")
        if not name or not weight > 0 or not np.isfinite(weight) or name in out:
            raise MoreError(
                f"--mix {text!r}: write NAME=WEIGHT,... with distinct names and positive "
                "weights, e.g. sim=1,real=1"
            )
        out[name] = weight
    if len(out) < 2:
        raise MoreError(f"--mix {text!r}: a mix names two datasets or more")
    return out


def mix_sizes(batch_size: int, weights: list[float]) -> list[int]:
    """Windows per batch from each dataset: ``batch_size`` split in the weights' ratio
    (largest remainders, ties to the first), every dataset at least one."""
    share = np.asarray(weights, float) / sum(weights) * batch_size
    sizes = np.floor(share).astype(int)
    for k in np.argsort(-(share - sizes), kind="stable")[: batch_size - int(sizes.sum())]:
        sizes[k] += 1
    if (sizes < 1).any():
        raise MoreError(
            f"a batch of {batch_size} per rank cannot hold every dataset of the mix "
            f"{weights}; raise --batch-size"
        )
    return [int(n) for n in sizes]


class MixedStream(IterableDataset):
    """Batches of several datasets at a fixed ratio: each batch is the next batch of
    every dataset's own :class:`ShardStream` (sized by :func:`mix_sizes`), joined in
    the mix's order, so every batch holds exactly its share of each."""

    def __init__(self, streams: list[ShardStream]) -> None:
        self.streams = streams
        self.batch_size = sum(s.batch_size for s in streams)

    def __iter__(self) -> Iterator[Batch | BadData]:
        parts = [iter(s) for s in self.streams]
        while True:
            got = []
            for it in parts:
                item = next(it, None)
                if item is None:
                    return
                if isinstance(item, BadData):
                    yield item
                    return
                got.append(item)
            yield Batch(*(torch.cat(xs) for xs in zip(*got, strict=True)))


def _identity(x: Batch | BadData) -> Batch | BadData:
    return x


def batches(stream: ShardStream | MixedStream, workers: int, skip: int = 0) -> Iterator[Batch]:
    """Iterate the stream through ``workers`` loader processes, skipping the first ``skip``."""
    loader = DataLoader(
        stream,
        batch_size=None,
        num_workers=workers,
        collate_fn=_identity,  # type: ignore[arg-type]  # batch_size=None: items, not lists
        persistent_workers=False,
        prefetch_factor=2 if workers else None,
        multiprocessing_context="spawn" if workers else None,
    )
    for i, item in enumerate(loader):
        if isinstance(item, BadData):
            raise MoreError(item.message)
        if i >= skip:
            yield item
    raise MoreError(
        f"the training split holds fewer windows than one batch of {stream.batch_size} "
        "per loader worker; lower --batch-size or --workers, or generate more episodes"
    )

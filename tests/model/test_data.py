"""Windows and the shard stream: content, splits, determinism and the distributed deal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from more.core.episode import read_episode
from more.model.data import Batch, EpisodeRef, ShardStream, batches, episode_windows, scan
from tests.model.conftest import T, small_config, synth_episode


def test_windows_cut_the_right_frames() -> None:
    cfg = small_config()
    ep = synth_episode("deform_np", 3)
    w = episode_windows(ep, cfg, cfg.horizon)
    h, s = cfg.history, cfg.horizon
    assert len(w["target"]) == T - h - s + 1
    for i, t in enumerate(range(h - 1, T - s)):
        assert np.array_equal(w["obj_hist"][i, -1], ep.object_points[t])
        assert np.array_equal(w["obj_hist"][i, 0], ep.object_points[t - h + 1])
        assert np.array_equal(w["target"][i], ep.object_points[t + 1 : t + s + 1])
        # the tool sequence ends with the S commanded next positions
        assert np.array_equal(w["tool_seq"][i, h - 1], ep.tool_points[t])
        assert np.array_equal(w["tool_seq"][i, -1], ep.tool_points[t + s])


def test_splits_follow_the_recorded_object_split(synth_data: Path) -> None:
    cfg = small_config()
    per = {s: scan(synth_data, s, cfg) for s in ("train", "val", "test")}
    ids = {s: {r.object_id for r in refs} for s, refs in per.items()}
    assert not (ids["train"] & ids["test"]) and not (ids["train"] & ids["val"])
    assert sum(len(v) for v in per.values()) == len(scan(synth_data, "all", cfg))
    assert {r.regime for r in per["test"]} == {"rigid_np", "deform_np", "deform_p"}


def _collect(stream: ShardStream, n: int) -> list[Batch]:
    out = []
    for item in stream:
        assert isinstance(item, Batch)
        out.append(item)
        if len(out) == n:
            break
    return out


def test_stream_is_deterministic(synth_data: Path) -> None:
    cfg = small_config()
    refs = scan(synth_data, "train", cfg)
    a = _collect(ShardStream(refs, cfg, 4, seed=7), 6)
    b = _collect(ShardStream(refs, cfg, 4, seed=7), 6)
    assert all(torch.equal(x.obj_hist, y.obj_hist) for x, y in zip(a, b, strict=True))
    c = _collect(ShardStream(refs, cfg, 4, seed=8), 6)
    assert not all(torch.equal(x.obj_hist, y.obj_hist) for x, y in zip(a, c, strict=True))
    # Each label is its episode's regime's expert index (frames are unique per episode).
    regime_of = {
        f.tobytes(): r.regime for r in refs for f in read_episode(r.shard, r.index).object_points
    }
    for x in a:
        for hist, label in zip(x.obj_hist, x.regime, strict=True):
            assert int(label) == cfg.experts.index(regime_of[hist[-1].numpy().tobytes()])
    assert len(set(torch.cat([x.regime for x in a]).tolist())) > 1


def _shard_of_frame(refs: list[EpisodeRef]) -> dict[bytes, Path]:
    """Every object frame of the split -> the shard it was read from (frames are unique)."""
    out: dict[bytes, Path] = {}
    for r in refs:
        for frame in read_episode(r.shard, r.index).object_points:
            assert out.setdefault(frame.tobytes(), r.shard) == r.shard
    return out


@pytest.mark.parametrize("world", [2, 3])
def test_each_epoch_deals_every_shard_to_exactly_one_rank(synth_data: Path, world: int) -> None:
    cfg = small_config()
    refs = scan(synth_data, "train", cfg)
    where = _shard_of_frame(refs)
    every = {r.shard for r in refs}
    for epoch in range(3):
        seen = []
        for rank in range(world):
            stream = ShardStream(refs, cfg, 1, seed=7, rank=rank, world=world)
            # batch size 1 keeps every window, so every shard a rank reads shows up
            items = list(stream._epoch(epoch, 0, 1))
            assert all(isinstance(b, Batch) for b in items)
            seen.append({where[b.obj_hist[0, -1].numpy().tobytes()] for b in items})
        for a in range(world):
            for b in range(a + 1, world):
                assert seen[a].isdisjoint(seen[b]), (epoch, a, b)
        assert set().union(*seen) == every
    assert len(every) > world  # the deal is not trivial


def test_loader_workers_and_skip(synth_data: Path) -> None:
    cfg = small_config()
    refs = scan(synth_data, "train", cfg)
    stream = ShardStream(refs, cfg, 4, seed=1)
    it = batches(stream, workers=2)
    first = [next(it) for _ in range(5)]
    # The deal depends on (seed, rank, world, workers) by design (model/data.py), so two
    # runs with the same two loader processes agree, batch for batch.
    again = batches(stream, workers=2)
    for x, y in zip(first, [next(again) for _ in range(5)], strict=True):
        assert torch.equal(x.target, y.target) and torch.equal(x.regime, y.regime)
    it2 = batches(stream, workers=2, skip=3)
    resumed = [next(it2) for _ in range(2)]
    for x, y in zip(first[3:], resumed, strict=True):
        assert torch.equal(x.target, y.target)

"""Held-out objects and tools: training can never read an episode that holds either."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import pytest

from more.core.episode import episode_split, read_episode, rebuild_manifest, shard_name, write_shard
from more.core.errors import MoreError
from more.model.data import scan
from tests.model.conftest import small_config, synth_episode

SPLITS = ("train", "val", "test")


def test_episode_split_puts_every_held_out_tool_outside_train() -> None:
    ep = synth_episode("rigid_np", 0)
    seen = {}
    for obj, tool in itertools.product(SPLITS, SPLITS):
        info = {"object_split": obj, "tool_split": tool}
        seen[(obj, tool)] = episode_split(dataclasses.replace(ep, info=info))
    assert [k for k, v in seen.items() if v == "train"] == [("train", "train")]
    assert all(seen[(o, "test")] == "test-tools" for o in SPLITS)
    assert all(seen[(o, "val")] == "val" for o in SPLITS)
    assert [seen[(o, "train")] for o in SPLITS] == list(SPLITS)
    # episodes written before tools had splits (no key) keep their object's split
    assert episode_split(dataclasses.replace(ep, info={"object_split": "test"})) == "test"
    # A label that is no split is refused: it read as train, and was trained on.
    for odd in ({"object_split": "Test"}, {"object_split": "train", "tool_split": "heldout"}):
        with pytest.raises(MoreError, match="is not one of train, val, test"):
            episode_split(dataclasses.replace(ep, info=odd))


@pytest.fixture
def mixed(tmp_path: Path) -> Path:
    """Every (object split, tool split) pair, twice, in two shards."""
    pairs = list(itertools.product(SPLITS, SPLITS)) * 2
    eps = []
    for k, (obj, tool) in enumerate(pairs):
        ep = synth_episode("deform_np", 500 + k)
        eps.append(dataclasses.replace(ep, info={"object_split": obj, "tool_split": tool}))
    write_shard(tmp_path / shard_name(0), eps[:9])
    write_shard(tmp_path / shard_name(1), eps[9:])
    rebuild_manifest(tmp_path, {"regime": "deform_np", "synthetic": True})
    return tmp_path


def _infos(refs: list) -> list[dict]:
    return [read_episode(r.shard, r.index).info for r in refs]


def test_training_reads_only_train_objects_with_train_tools(mixed: Path) -> None:
    cfg = small_config()
    train = _infos(scan(mixed, "train", cfg))
    assert len(train) == 2
    assert all(i["object_split"] == i["tool_split"] == "train" for i in train)
    tools = _infos(scan(mixed, "test-tools", cfg))
    assert len(tools) == 6 and all(i["tool_split"] == "test" for i in tools)
    test = _infos(scan(mixed, "test", cfg))
    assert len(test) == 2 and all(
        i == {"object_split": "test", "tool_split": "train"} for i in test
    )
    # every episode lands in exactly one split
    counts = [len(scan(mixed, s, cfg)) for s in ("train", "val", "test", "test-tools")]
    assert sum(counts) == len(scan(mixed, "all", cfg)) == 18


def test_an_empty_test_tools_split_says_what_it_lacks(tmp_path: Path) -> None:
    write_shard(tmp_path / shard_name(0), [synth_episode("rigid_np", 1)])
    rebuild_manifest(tmp_path, {"regime": "rigid_np", "synthetic": True})
    with pytest.raises(MoreError, match="no episode with a held-out tool"):
        scan(tmp_path, "test-tools", small_config())

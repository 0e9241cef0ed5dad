"""``more sim standard``: the named recipe makes three ordinary datasets and resumes."""

from __future__ import annotations

from pathlib import Path

import pytest

from more.core.episode import episode_split, iter_episodes, read_manifest
from more.sim import standard
from more.sim.generate import GENERATOR_VERSION
from more.tools.cli import main


def test_the_recipe_is_for_this_generator_and_covers_every_regime() -> None:
    version, parts = standard.RECIPES["standard-v3"]
    assert version == GENERATOR_VERSION
    regimes = ["deform_np", "deform_p", "rigid_np"]
    assert sorted(p.regime for p in parts if p.tool_split == "train") == regimes
    assert sorted(p.regime for p in parts if p.tool_split == "test") == regimes
    cfgs = standard.StandardConfig(Path("std")).configs()
    assert len({c.out for c in cfgs}) == len(parts)  # one folder each
    for c in cfgs:  # held-out-tool parts draw train objects only
        assert (c.split, c.tool_split) in (("all", "train"), ("train", "test"))


def test_unknown_or_stale_recipes_get_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["sim", "standard", "--out", str(tmp_path / "d"), "--recipe", "nope"]) == 2
    assert "unknown recipe 'nope'; known: standard-v3" in capsys.readouterr().err
    old = (GENERATOR_VERSION - 1, standard.RECIPES["standard-v3"][1])
    monkeypatch.setitem(standard.RECIPES, "old", old)
    assert main(["sim", "standard", "--out", str(tmp_path / "d"), "--recipe", "old"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"generator version {GENERATOR_VERSION - 1}" in err[0]
    assert not (tmp_path / "d").exists()


@pytest.mark.slow
def test_a_recipe_writes_one_dataset_per_regime_and_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    P = standard.Part
    parts: tuple[standard.Part, ...] = (
        P("rigid_np", 2, 1),
        P("deform_np", 1, 3),
        P("deform_p", 1, 2),
    )
    parts = (*parts, P("rigid_np", 1, 4, "test"))
    monkeypatch.setitem(standard.RECIPES, "small", (GENERATOR_VERSION, parts))
    argv = ["sim", "standard", "--out", str(tmp_path), "--recipe", "small", "--no-progress"]
    assert main(argv) == 0
    for p in parts:
        manifest = read_manifest(tmp_path / p.folder)
        assert manifest["config"]["regime"] == p.regime
        assert manifest["config"]["seed"] == p.seed
        assert manifest["config"]["tool_split"] == p.tool_split
        assert manifest["episodes"] == p.episodes
    # what training reads: train objects with train tools; the held-out tool's episode
    # is in test-tools whatever its object
    splits = {p.folder: {episode_split(e) for e in iter_episodes([tmp_path / p.folder])}
              for p in parts}  # fmt: skip
    assert splits["rigid_np-test-tools"] == {"test-tools"}
    assert "test-tools" not in splits["rigid_np"] | splits["deform_np"] | splits["deform_p"]
    capsys.readouterr()
    assert main(argv) == 0  # everything is there: nothing is simulated again
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4 and all("wrote 0 shard(s)" in ln for ln in lines)

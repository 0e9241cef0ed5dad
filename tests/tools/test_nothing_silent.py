"""Nothing is dropped in silence: eval names a regime its split lacks, data info counts splits."""

from __future__ import annotations

from pathlib import Path

import pytest

from more.core.episode import rebuild_manifest, shard_name, write_shard
from more.tools.cli import main
from tests.model.conftest import synth_episode, write_dataset


def _data(root: Path) -> Path:
    """rigid_np and deform_np with every split; deform_p with train and val objects only."""
    write_dataset(root, per_regime=5, splits=("train", "train", "val", "test", "test"))
    grasp = root / "deform_p"
    for shard in grasp.glob("*.h5"):
        shard.unlink()
    eps = [synth_episode("deform_p", 2000 + k, ("train", "val")[k % 2]) for k in range(3)]
    write_shard(grasp / shard_name(0), eps)
    rebuild_manifest(grasp, {"regime": "deform_p"})
    return root


def test_data_info_counts_each_regimes_splits(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = _data(tmp_path / "data")
    assert main(["data", "info", str(data)]) == 0
    lines = capsys.readouterr().out.splitlines()
    at = lines.index("splits (train / val / test / test-tools episodes):")
    rows = {ln.split()[0]: ln.split()[1::2] for ln in lines[at + 1 : at + 4]}
    # written above: 5 episodes cycling train, train, val, test, test; deform_p 2 / 1 / 0;
    # no episode holds a held-out tool
    assert rows == {"deform_np": ["2", "1", "2", "0"], "deform_p": ["2", "1", "0", "0"],
                    "rigid_np": ["2", "1", "2", "0"]}  # fmt: skip


def test_eval_names_a_regime_with_no_test_episode(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = _data(tmp_path / "data")
    out = tmp_path / "eval.json"
    argv = ["eval", "--ckpt", "heuristic", "--data", str(data), "--json", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    note = "note: no test episode of deform_p (the dataset holds 3 in other splits); no row"
    assert note in printed.splitlines()
    md = out.with_suffix(".md").read_text()
    gap = md[md.index("## deform_p") :]
    assert "No test episode of this regime (the dataset holds 3 of it in other splits)" in gap
    assert "| heuristic |" not in gap  # no row for it
    assert md.count("| heuristic |") == 2  # the two regimes that have test episodes

"""A start that fails leaves a folder the corrected command takes without complaint.

Each case runs the mistaken command, then the corrected one into the same
folder, through the ``more`` dispatcher, and expects success. A folder that an
older failed start left behind (a config but no trial or checkpoint) is reused
the same way.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from more.calib.fusion import write_ply
from more.core.folders import folder_kind
from more.core.geometry import chamfer_np
from more.core.io import temporary_sibling
from more.tools.cli import main
from tests.model.conftest import M, N, write_dataset

FAST = ["--trials", "1", "--max-steps", "1", "--probes", "1", "--mpc.contacts", "4",
        "--mpc.directions", "1", "--no-progress"]  # fmt: skip
RUN = ["run", "--task", "push-box", "--baseline", "heuristic"]


def _fails(argv: list[str], capsys: pytest.CaptureFixture[str], phrase: str) -> None:
    assert main(argv) == 2
    assert phrase in capsys.readouterr().err


def _trials(out: Path) -> list[dict[str, object]]:
    return [json.loads(p.read_text()) for p in sorted(out.glob("push-box/heuristic/trial_*"))
            if p.suffix == ".json"]  # fmt: skip


@pytest.mark.parametrize(
    ("mistake", "phrase"),
    [(["--max-steps", "0"], "max_steps"), (["--goal", "cloud.ply"], "no such goal file"),
     (["--goal", "pickled.npy"], "not a .npy point cloud")],
)  # fmt: skip
def test_run_after_a_refused_start(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], mistake: list[str], phrase: str
) -> None:
    np.save(tmp_path / "pickled.npy", np.array([None, 1], dtype=object), allow_pickle=True)
    out = tmp_path / "mpc"
    mistake = [str(tmp_path / a) if a.endswith((".ply", ".npy")) else a for a in mistake]
    _fails([*RUN, "--out", str(out), *FAST, *mistake], capsys, phrase)
    assert main([*RUN, "--out", str(out), *FAST]) == 0
    assert len(_trials(out)) == 1 and folder_kind(out) == "trials"


def test_run_reuses_a_folder_left_with_a_config_and_no_trial(tmp_path: Path) -> None:
    out = tmp_path / "mpc"
    left = out / "push-box" / "heuristic"
    left.mkdir(parents=True)
    # What a start that failed before its first trial left (older versions wrote the
    # config first, and marked no folder).
    (left / "config.json").write_text(json.dumps({"max_steps": 0, "threshold": 0.5}))
    assert main([*RUN, "--out", str(out), *FAST]) == 0
    assert len(_trials(out)) == 1
    assert json.loads((left / "config.json").read_text())["max_steps"] == 1
    assert folder_kind(out) == "trials"


def test_a_goal_from_more_fuse_is_accepted(tmp_path: Path) -> None:
    goal = np.random.default_rng(0).normal(size=(300, 3)).astype(np.float32) * 0.02
    goal += np.array([0.5, 0.0, 0.03], np.float32)
    write_ply(tmp_path / "cloud.ply", goal)
    out = tmp_path / "mpc"
    assert main([*RUN, "--out", str(out), *FAST, "--goal", str(tmp_path / "cloud.ply")]) == 0
    (trial,) = _trials(out)
    # The logged start distance is the distance to this very cloud (nothing was lost).
    with h5py.File(out / "push-box" / "heuristic" / "trial_0000.h5") as f:
        np.testing.assert_array_equal(f["goal"][:], goal)
        first = f["frames/object_points"][0]
    assert trial["cd_start"] == pytest.approx(chamfer_np(first, goal, "l2"), rel=1e-5)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("data"), per_regime=4)


def _train(data: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--data", str(data), "--out", str(out), "--steps", "1", "--batch-size", "2",
            "--object-points", str(N), "--tool-points", str(M), "--workers", "0",
            "--log-every", "1", "--no-progress", *extra]  # fmt: skip


def test_train_after_a_refused_start(
    data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    _fails(_train(data, out, "--lr", "-1"), capsys, "--lr must be a positive number")
    assert not out.exists()  # refused before anything was written
    _fails(_train(data, out, "--resume"), capsys, "nothing to resume")
    assert main(_train(data, out)) == 0
    assert (out / "checkpoints" / "latest.json").is_file() and folder_kind(out) == "run"
    # A crash while metrics.csv was trimmed left its temporary (its writer's pid is gone:
    # above Linux's largest pid): the resume clears it.
    mine = temporary_sibling(out / "metrics.csv")
    stale = mine.with_name(mine.name.rsplit("-", 1)[0] + "-4999999")
    stale.write_text("step,stage\n")
    assert main(_train(data, out, "--resume", "--steps", "2")) == 0
    assert not stale.exists()
    steps = [row.split(",")[0] for row in (out / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == ["1", "2"]


def test_train_reuses_a_folder_left_with_a_config_and_no_checkpoint(
    data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    out.mkdir()
    # An older version (no folder marks) wrote config.json, then crashed on --lr -1
    # before any checkpoint.
    bad = {"model": {"name": "tiny"}, "train": {"lr": -1.0}}
    (out / "config.json").write_text(json.dumps(bad))
    assert main(_train(data, out, "--resume")) == 0  # --resume with nothing to resume: a start
    stored = json.loads((out / "config.json").read_text())
    assert stored["train"]["lr"] == 1e-3 and stored["model"]["object_points"] == N
    assert folder_kind(out) == "run"
    # Now there is a checkpoint: a plain rerun is refused, and says how to go on.
    _fails(_train(data, out), capsys, "pass --resume")


def test_training_without_a_val_split_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    no_val = write_dataset(tmp_path / "data", per_regime=4, splits=("train", "train", "test"))
    assert main(_train(no_val, tmp_path / "run")) == 0
    notes = [ln for ln in capsys.readouterr().out.splitlines() if "val split" in ln]
    assert notes == [f"note: {no_val} has no val split; training runs without validation"]

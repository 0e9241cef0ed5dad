"""``more run`` and ``more report`` through the ``more`` dispatcher, bad input included."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from more.tools.cli import main
from tests.model.conftest import M, N, write_dataset

FAST = ["--trials", "1", "--max-steps", "1", "--probes", "1", "--contacts", "4",
        "--directions", "1", "--no-progress"]  # fmt: skip


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("more: error: ") and "\n" not in err, err
    return err


def test_run_then_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "mpc"
    for baseline in ("heuristic", "oracle"):
        argv = ["run", "--task", "push-box", "--baseline", baseline, "--out", str(out), *FAST]
        assert main(argv) == 0
    assert "push-box: 1 trials" in capsys.readouterr().out
    assert main(["report", str(out)]) == 0
    res = json.loads((out / "mpc.json").read_text())
    assert set(res["tasks"]["push-box"]) == {"heuristic", "oracle"}
    assert (out / "push-box" / "oracle" / "trial_0000.rrd").is_file()
    # The same folder with other settings is refused rather than mixed.
    argv = ["run", "--task", "push-box", "--baseline", "oracle", "--out", str(out), *FAST]
    assert main([*argv, "--threshold", "0.02"]) == 2
    assert "holds trials run with threshold=0.01" in _one_error_line(capsys)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--task", "push-cat", "--baseline", "heuristic"], "unknown task 'push-cat'"),
        (["--task", "push-box"], "--ckpt RUN is needed"),
        (["--task", "push-box", "--baseline", "magic"], "unknown baseline 'magic'"),
        (["--task", "push-toy", "--baseline", "oracle"], "the oracle replays rigid scenes only"),
        (["--task", "push-box", "--baseline", "heuristic", "--perception", "rendered"],
         "rendered perception needs --rig"),
    ],
)  # fmt: skip
def test_run_bad_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    assert main(["run", "--out", str(tmp_path / "o"), *extra, *FAST]) == 2
    assert message in _one_error_line(capsys)


def test_a_goal_file_with_nan_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    goal = np.zeros((512, 3))
    goal[7] = np.nan
    np.save(tmp_path / "goal.npy", goal)
    argv = ["run", "--task", "push-box", "--baseline", "heuristic", "--out", str(tmp_path / "o")]
    assert main([*argv, "--goal", str(tmp_path / "goal.npy"), *FAST]) == 2
    assert "goal cloud has 1 non-finite point" in _one_error_line(capsys)


def test_a_checkpoint_for_other_point_counts_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = write_dataset(tmp_path / "data", per_regime=4)
    run = tmp_path / "run"
    argv = ["train", "--data", str(data), "--out", str(run), "--steps", "1", "--batch-size", "2"]
    argv += ["--object-points", str(N), "--tool-points", str(M), "--workers", "0", "--no-progress"]
    assert main(argv) == 0
    capsys.readouterr()
    argv = ["run", "--task", "push-box", "--ckpt", str(run), "--out", str(tmp_path / "o"), *FAST]
    assert main(argv) == 2
    assert f"the model takes {N} object / {M} tool points, the driver gives 512 / 100" in (
        _one_error_line(capsys)
    )


def test_report_without_trials_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["report", str(tmp_path)]) == 2
    assert "no trials" in _one_error_line(capsys)


def test_a_rig_file_that_does_not_match_the_capture_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.sim.test_driver import _rig

    cap, rig = _rig(tmp_path, drop="cam2")
    argv = ["run", "--task", "push-box", "--baseline", "heuristic", "--out", str(tmp_path / "o")]
    argv += ["--perception", "rendered", "--rig", str(rig), "--rig-capture", str(cap), *FAST]
    assert main(argv) == 2
    assert "a rig file from another capture" in _one_error_line(capsys)
    assert not (tmp_path / "o" / "push-box").exists()  # refused before any trial

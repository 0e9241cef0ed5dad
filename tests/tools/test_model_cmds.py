"""``more train`` and ``more eval`` through the ``more`` dispatcher, bad input included."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from more.tools.cli import main
from tests.model.conftest import M, N, write_dataset

POINTS = ["--object-points", str(N), "--tool-points", str(M)]


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_dataset(tmp_path_factory.mktemp("cmds"), per_regime=8)


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("more: error: ") and "\n" not in err, err
    return err


def test_train_then_eval(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    argv = ["train", "--data", str(data), "--out", str(run), "--steps", "3", "--batch-size", "4"]
    argv += [*POINTS, "--workers", "0", "--no-progress"]
    assert main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["steps"] == 3 and summary["parameters"] > 0
    out = tmp_path / "e.json"
    argv = ["eval", "--ckpt", str(run), "heuristic", "--data", str(data), "--json", str(out)]
    assert main([*argv, "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "| more |" in printed and "| heuristic |" in printed
    assert set(json.loads(out.read_text())["methods"]) == {"more", "heuristic"}
    # Running the same command again must not overwrite the run.
    argv = ["train", "--data", str(data), "--out", str(run), "--steps", "3", *POINTS]
    assert main(argv) == 2
    assert "already holds a run" in _one_error_line(capsys)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--method", "magic"], "unknown method 'magic'"),
        (["--config", "huge"], "unknown config 'huge'"),
        (["--steps", "0"], "--steps must be >= 1"),
    ],
)
def test_train_bad_options(
    data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    argv = ["train", "--data", str(data), "--out", str(tmp_path / "r"), *POINTS, *extra]
    assert main([*argv, "--no-progress"]) == 2
    assert message in _one_error_line(capsys)


def test_train_bad_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r")]
    assert main([*argv, "--no-progress"]) == 2
    assert "not a folder" in _one_error_line(capsys)


def test_eval_foreign_run(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    argv = ["train", "--data", str(data), "--out", str(run), "--steps", "2", "--batch-size", "4"]
    assert main([*argv, *POINTS, "--workers", "0", "--no-progress"]) == 0
    # The run's config says 'small' now, but its weights are the tiny ones.
    cfg_path = run / "config.json"
    cfg = json.loads(cfg_path.read_text())
    cfg["model"].update(name="small", width=128, static_blocks=2, motion_blocks=2)
    cfg_path.write_text(json.dumps(cfg))
    assert main(["eval", "--ckpt", str(run), "--data", str(data), "--no-progress"]) == 2
    assert "another config" in _one_error_line(capsys)


def test_the_provenance_command_passes_the_recipe_check(tmp_path: Path) -> None:
    """The shipped checkpoints' command gives the recipe's own values beside --recipe
    (--config small, --steps 3000): the same values pass; another is refused."""
    from more.core.errors import MoreError
    from more.model import shipped as S
    from more.tools.model_cmds import check_recipe_flags

    line = json.loads((S.root() / "more-small-v1" / S.PROVENANCE).read_text())["command"]
    argv = line.replace("DATA", str(tmp_path)).replace("RUN", str(tmp_path / "r")).split()[2:]
    check_recipe_flags(argv)
    with pytest.raises(MoreError, match="sets --steps 3000"):
        check_recipe_flags([a if a != "3000" else "2000" for a in argv])

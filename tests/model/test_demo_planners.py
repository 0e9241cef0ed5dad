"""``make demo`` plans with the shipped weights when they are installed, and says why not
in one line when they are not (then it runs as before)."""

from __future__ import annotations

from pathlib import Path

import pytest

from more.model import shipped
from more.tools import demo


def test_without_shipped_weights_the_demo_plans_as_before(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv(shipped.ENV_ROOT, str(tmp_path / "none"))
    planners, trials = demo.mpc_methods(Path("runs/demo/model"))
    assert trials == demo.DEMO_MPC_TRIALS
    assert [argv for _, argv in planners] == [
        ["--ckpt", "runs/demo/model"],
        ["--baseline", "heuristic", "--ckpt", "runs/demo/model"],
    ]
    line = capsys.readouterr().out.strip()
    assert "\n" not in line and "more-small-v1, single-expert-small-v1 not installed" in line


def test_with_shipped_weights_it_compares_them_and_the_heuristic(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    for name in (demo.SHIPPED_MORE, demo.SHIPPED_VANILLA):
        (tmp_path / name).mkdir()
        (tmp_path / name / shipped.WEIGHTS).write_bytes(b"")
    monkeypatch.setenv(shipped.ENV_ROOT, str(tmp_path))
    planners, trials = demo.mpc_methods(Path("runs/demo/model"))
    assert trials >= 6
    assert [argv for _, argv in planners] == [
        ["--ckpt", "more-small-v1"],
        ["--baseline", "single-expert", "--ckpt", "single-expert-small-v1"],
        ["--baseline", "heuristic", "--ckpt", "more-small-v1"],
    ]

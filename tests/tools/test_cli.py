"""The dispatcher's own answers: group help, the version, and the help texts users asked for."""

from __future__ import annotations

from importlib.metadata import version

import pytest

from more.tools.cli import COMMANDS, main


def test_group_help_lists_the_groups_commands(capsys: pytest.CaptureFixture[str]) -> None:
    for group in sorted({k[0] for k in COMMANDS if len(k) > 1}):
        assert main([group, "--help"]) == 0
        out = capsys.readouterr().out
        mine = [" ".join(k) for k in COMMANDS if k[0] == group]
        assert all(f"more {words} " in out for words in mine), out
        others = [" ".join(k) for k in COMMANDS if k[0] != group]
        assert not any(f"more {words} " in out for words in others), out


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"more {version('more-wm')}"


def test_report_help_shows_several_dirs(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", "--help"]) == 0
    assert "more report [-h] DIR [DIR ...]" in " ".join(capsys.readouterr().out.split())


@pytest.mark.parametrize(
    ("command", "flag", "words"),
    [(["train"], "--steps", "Optimiser steps"), (["train"], "--lr", "Peak learning rate"),
     (["run"], "--trials", "How many trials"), (["run"], "--mpc.contacts", "Contact points"),
     (["run"], "--seed", "first trial")],
)  # fmt: skip
def test_help_texts(
    capsys: pytest.CaptureFixture[str], command: list[str], flag: str, words: str
) -> None:
    assert main([*command, "--help"]) == 0
    text = " ".join(capsys.readouterr().out.replace("│", " ").split())
    at = text.index(f"{flag} ")
    assert words in text[at : at + 200], text[at : at + 200]

"""The dispatcher's own answers: group help, the version, the help texts users asked for,
and a closed standard output told from other broken pipes."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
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


def _pipe_command(monkeypatch: pytest.MonkeyPatch, body: Callable[[list[str]], int]) -> None:
    """``more data info`` runs ``body`` instead (the dispatcher imports it by name)."""
    monkeypatch.setattr(sys.modules[__name__], "_body", body, raising=False)
    monkeypatch.setitem(COMMANDS, ("data", "info"), (f"{__name__}:_body", "test"))


def test_a_reader_that_leaves_early_ends_the_command_quietly(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """`more data info DIR | head`: the reader closes its end; the command stops, exit
    141 as a shell's SIGPIPE would give, and nothing more is written."""
    read, write = os.pipe()
    os.close(read)
    out = os.fdopen(write, "w", buffering=1)

    def chatty(argv: list[str]) -> int:
        for i in range(100_000):
            print(f"line {i}", file=sys.stdout)
        return 0

    _pipe_command(monkeypatch, chatty)
    monkeypatch.setattr(sys, "stdout", out)
    try:
        assert main(["data", "info"]) == 141
    finally:
        out.close()


def test_another_broken_pipe_is_not_taken_for_stdout(
    monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    """A pipe to a worker or a socket to an arm that breaks is a fault: it propagates,
    where a silent exit 141 would read as a reader that left (stdout is open here)."""

    def worker_died(argv: list[str]) -> int:
        read, write = os.pipe()
        os.close(read)
        with os.fdopen(write, "wb") as pipe:
            pipe.write(b"a task")
            pipe.flush()
        return 0

    _pipe_command(monkeypatch, worker_died)
    with pytest.raises(BrokenPipeError):
        main(["data", "info"])


def test_a_socket_whose_reader_left_reads_as_a_closed_stdout(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A socket as stdout (a journal's stream) reports POLLHUP, not POLLERR, once its
    reader is gone; an open one reports neither."""
    import socket

    from more.tools.cli import stdout_closed

    ours, theirs = socket.socketpair()
    out = ours.makefile("w")
    monkeypatch.setattr(sys, "stdout", out)
    try:
        assert not stdout_closed()
        theirs.close()
        assert stdout_closed()
    finally:
        out.close()
        ours.close()

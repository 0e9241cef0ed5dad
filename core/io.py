"""Atomic file writes: a reader never sees a half-written file under its real name.

Every stage writes through :func:`atomic_path`: the data goes to a temporary
sibling (same folder, so the rename stays on one filesystem), is flushed and
fsynced, and only then renamed onto the final name with :func:`os.replace`.
A crash (even ``kill -9``) leaves at most a ``*.tmp-<host>-<pid>`` file, which
readers ignore and the next run on the same host removes. Temporaries of other
hosts are left alone: on a shared filesystem (cluster slices writing into one
dataset) their writer may still be alive, and a local PID check cannot tell.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import socket
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from more.core.errors import MoreError

TMP_MARK = ".tmp-"
_HOST = re.sub(r"[^A-Za-z0-9_.]", "_", socket.gethostname()) or "localhost"
"""This machine's name as it appears in temporary file names ('-' separates the pid)."""


@contextlib.contextmanager
def quiet_stdout() -> Iterator[None]:
    """Silence what C code prints to fd 1 (pybullet's mesh statistics and argv echo on
    connecting), which Python's own redirection does not reach."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def is_temporary(path: Path) -> bool:
    """True for the temporary siblings that :func:`atomic_path` creates."""
    return TMP_MARK in path.name


def temporary_sibling(final: Path) -> Path:
    """The ``<name>.tmp-<host>-<pid>`` sibling that this process writes ``final`` through."""
    final = Path(final)
    return final.with_name(f"{final.name}{TMP_MARK}{_HOST}-{os.getpid()}")


@contextlib.contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary path to write; rename it onto ``final`` if the block succeeds."""
    final = Path(final)
    check_file_target(final)
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise MoreError(f"{final}: cannot create its folder ({exc.strerror})") from None
    tmp = temporary_sibling(final)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
        fsync_dir(final.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


def check_file_target(final: Path, flag: str = "") -> None:
    """Refuse, in one line, a file path that cannot be written: a folder, or one under a
    file or where its folder cannot be made. For an option's path before the work that
    ends in writing it (``flag`` names the option)."""
    final = Path(final)
    where = f"{flag} {final}" if flag else str(final)
    if final.is_dir():  # os.replace would fail only after all the work
        raise MoreError(f"{where} is a folder; give the path of a file to write")
    parent = final.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise MoreError(f"{where}: {parent} is a file, so no folder can hold it")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise MoreError(f"{where}: {parent} is not writable")


def file_sha256(path: Path) -> str:
    """The SHA-256 of a file's bytes, hex, read in 1 MiB blocks."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def move_aside(path: Path) -> Path | None:
    """Rename ``path`` (a file or a folder) to ``<name>.replaced-K``, the first K free,
    before something new is written there: what a rerun replaces is kept, not lost.
    Returns the new path, or None when nothing was there."""
    if not path.exists():
        return None
    k = 1
    while (aside := path.with_name(f"{path.name}.replaced-{k}")).exists():
        k += 1
    path.rename(aside)
    return aside


def read_json(path: Path, what: str) -> Any:
    """Parse the JSON file ``path``; ``what`` names it in the error ("a run config").

    A missing, unreadable or malformed file raises :class:`MoreError` with one line
    that names the file, instead of a ``JSONDecodeError`` traceback. Checking the
    parsed value's fields is the caller's job (raise ``MoreError`` there too).
    """
    path = Path(path)
    if not path.is_file():
        raise MoreError(f"{path}: no such file ({what})")
    try:
        return json.loads(path.read_text())
    except UnicodeDecodeError:
        raise MoreError(f"{path}: not a text file ({what} is JSON)") from None
    except json.JSONDecodeError as exc:
        raise MoreError(
            f"{path}: {what} is not valid JSON ({exc.msg}, line {exc.lineno})"
        ) from None
    except OSError as exc:
        raise MoreError(f"{path}: cannot read {what} ({exc.strerror})") from None


def remove_stale_temporaries(folder: Path) -> list[Path]:
    """Delete this host's ``*.tmp-<host>-<pid>`` leftovers (files, or folders such as a
    checkpoint's) whose writer process is gone.

    A suffix without a host (``*.tmp-<pid>``) counts as this host's.
    """
    removed = []
    for p in Path(folder).glob(f"*{TMP_MARK}*"):
        owner = p.name.rsplit(TMP_MARK, 1)[-1]
        host, _, pid_text = owner.rpartition("-")
        if host and host != _HOST:
            continue  # another machine's writer: it may still be at work
        if pid_text.isdigit() and _pid_alive(int(pid_text)) and int(pid_text) != os.getpid():
            continue  # another writer on this machine is still at work on it
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def fsync_files(folder: Path) -> None:
    """fsync every file directly in ``folder`` (a folder written under a temporary name,
    before it is renamed)."""
    for f in Path(folder).iterdir():
        if f.is_file():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())


def fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)

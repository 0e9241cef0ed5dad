"""Atomic file writes: a reader never sees a half-written file under its real name.

Every stage writes through :func:`atomic_path`: the data goes to a temporary
sibling (same folder, so the rename stays on one filesystem), is flushed and
fsynced, and only then renamed onto the final name with :func:`os.replace`.
A crash (even ``kill -9``) leaves at most a ``*.tmp-*`` file, which readers ignore
and the next run removes.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

TMP_MARK = ".tmp-"


def is_temporary(path: Path) -> bool:
    """True for the temporary siblings that :func:`atomic_path` creates."""
    return TMP_MARK in path.name


@contextlib.contextmanager
def atomic_path(final: Path) -> Iterator[Path]:
    """Yield a temporary path to write; rename it onto ``final`` if the block succeeds."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f"{final.name}{TMP_MARK}{os.getpid()}")
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, final)
        _fsync_dir(final.parent)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def remove_stale_temporaries(folder: Path) -> list[Path]:
    """Delete ``*.tmp-<pid>`` leftovers of crashed writers whose process is gone."""
    removed = []
    for p in Path(folder).glob(f"*{TMP_MARK}*"):
        pid_text = p.name.rsplit(TMP_MARK, 1)[-1]
        if pid_text.isdigit() and _pid_alive(int(pid_text)) and int(pid_text) != os.getpid():
            continue  # another writer is still at work on it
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


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)

"""Atomic writes and the clean-up of crashed writers' temporaries."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from more.core import io


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_atomic_path_names_host_and_pid_and_leaves_nothing(tmp_path: Path) -> None:
    final = tmp_path / "a.json"
    with io.atomic_path(final) as tmp:
        assert tmp.name.endswith(f"{io.TMP_MARK}{io._HOST}-{os.getpid()}")
        tmp.write_text("{}")
    assert final.read_text() == "{}" and list(tmp_path.iterdir()) == [final]


def test_stale_temporaries_of_this_host_go_other_hosts_stay(tmp_path: Path) -> None:
    dead = _dead_pid()
    mine = tmp_path / f"shard-00001.h5{io.TMP_MARK}{io._HOST}-{dead}"
    legacy = tmp_path / f"shard-00002.h5{io.TMP_MARK}{dead}"
    theirs = tmp_path / f"shard-00003.h5{io.TMP_MARK}other_node.cluster-{dead}"
    alive = tmp_path / f"shard-00004.h5{io.TMP_MARK}{io._HOST}-1"  # pid 1 always runs
    for p in (mine, legacy, theirs, alive):
        p.write_bytes(b"half")
    assert sorted(io.remove_stale_temporaries(tmp_path)) == sorted([mine, legacy])
    assert theirs.exists() and alive.exists()

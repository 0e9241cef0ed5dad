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
    # A folder written under a temporary name (a checkpoint) goes the same way.
    folder = tmp_path / f"step-00000006{io.TMP_MARK}{io._HOST}-{dead}"
    (folder / "inner").mkdir(parents=True)
    (folder / "inner" / "model.safetensors").write_bytes(b"half")
    assert io.remove_stale_temporaries(tmp_path) == [folder] and not folder.exists()


def test_save_figure_is_atomic_and_closes(tmp_path):
    from more.core.figures import pyplot, save_figure

    plt = pyplot()
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    out = save_figure(fig, tmp_path / "f.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(fig.number)
    assert [p.name for p in tmp_path.iterdir()] == ["f.png"]  # no temporary left behind
    fig, _ = plt.subplots()
    assert save_figure(fig, tmp_path / "f.pdf").read_bytes()[:4] == b"%PDF"


def test_read_json_faults_are_one_line(tmp_path):
    import pytest

    from more.core.errors import MoreError
    from more.core.io import read_json

    with pytest.raises(MoreError, match="no such file"):
        read_json(tmp_path / "none.json", "a rig file")
    (tmp_path / "bad.json").write_text('{"a": 1,')
    with pytest.raises(MoreError, match=r"a rig file is not valid JSON \(.*line 1\)"):
        read_json(tmp_path / "bad.json", "a rig file")
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00%PDF")
    with pytest.raises(MoreError, match="not a text file"):
        read_json(tmp_path / "bin.json", "a rig file")
    (tmp_path / "ok.json").write_text('{"a": [1, 2]}')
    assert read_json(tmp_path / "ok.json", "x") == {"a": [1, 2]}

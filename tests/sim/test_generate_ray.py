"""`more sim generate --ray`: bit-identical to local generation, a killed worker or
driver loses nothing and duplicates nothing, failures are listed, bad paths refused."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import more.sim.generate as G
from more.core.episode import list_shards, read_manifest, read_shard
from more.core.errors import MoreError
from more.core.executor import Done, Executor, Failed, Outcome, TaskFn, Tick
from more.sim.generate import GenerateConfig, ShardJob, generate, make_shard
from tests.ray_local import kill_one_task, ray_local

__all__ = ["ray_local"]


def _cfg(out: Path, **kw: object) -> GenerateConfig:
    base: dict[str, object] = dict(regime="rigid_np", episodes=6, out=out, seed=3,
                                   shard_size=2, frames=20, object_points=64, tool_points=16,
                                   progress=False)  # fmt: skip
    return GenerateConfig(**{**base, **kw})


def _episodes(folder: Path) -> dict[int, Any]:
    """Every episode by dataset index; each shard must read back and indices be unique."""
    out: dict[int, Any] = {}
    for p in list_shards(folder):
        for e in read_shard(p):
            j = e.info["episode_index"]
            assert j not in out, f"episode {j} twice"
            out[j] = e
    return out


def _same(a: dict[int, Any], b: dict[int, Any]) -> bool:
    return a.keys() == b.keys() and all(
        np.array_equal(a[j].object_points, b[j].object_points)
        and np.array_equal(a[j].tool_points, b[j].tool_points)
        and np.array_equal(a[j].tool_poses, b[j].tool_poses)
        and a[j].params == b[j].params
        for j in a
    )


@pytest.mark.slow
def test_ray_equals_local_bit_for_bit_even_with_a_killed_worker(
    ray_local: Any, tmp_path: Path
) -> None:
    out = tmp_path / "k"
    done: dict[str, object] = {}

    def run() -> None:
        try:
            done["result"] = generate(_cfg(out, episodes=12, ray="local", workers=2))
        except BaseException as exc:  # reported by the assertion below
            done["error"] = exc

    t = threading.Thread(target=run)
    t.start()
    shards = lambda: out.is_dir() and len(list_shards(out)) >= 1  # noqa: E731
    killed = kill_one_task("make_shard", time.time() + 240, shards)
    t.join(timeout=300)
    assert not t.is_alive() and "error" not in done, done
    assert killed is not None, "no shard task was seen running"
    eps = _episodes(out)
    assert sorted(eps) == list(range(12))  # complete, and no episode twice
    m = read_manifest(out)
    assert m["episodes"] == 12 and len(m["shards"]) == 6 and "failed" not in m
    assert not [p for p in out.iterdir() if ".tmp-" in p.name]
    # The same arrays as this process makes alone.
    assert _same(eps, _episodes(generate(_cfg(tmp_path / "ref", episodes=12)).out))


def _cli(out: Path, address: str) -> list[str]:
    return [sys.executable, "-m", "more.tools.cli", "sim", "generate", "--regime", "rigid_np",
            "--episodes", "12", "--out", str(out), "--seed", "3", "--shard-size", "2",
            "--frames", "20", "--object-points", "64", "--tool-points", "16", "--no-progress",
            "--ray", address]  # fmt: skip


@pytest.mark.slow
def test_a_killed_driver_resumes_on_the_same_cluster(ray_local: Any, tmp_path: Path) -> None:
    out = tmp_path / "d"
    address = ray_local.get_runtime_context().gcs_address
    proc = subprocess.Popen(_cli(out, address), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.time() + 240
    while time.time() < deadline and len(list_shards(out) if out.is_dir() else []) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    first = len(list_shards(out))
    assert 2 <= first < 6, first
    r = subprocess.run(_cli(out, address), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "already complete" in r.stdout
    eps = _episodes(out)
    assert sorted(eps) == list(range(12)) and read_manifest(out)["episodes"] == 12
    assert not [p for p in out.iterdir() if ".tmp-" in p.name]


class _LosesShard1(Executor):
    """Runs the shards here, except that shard 1's task 'died' on every try."""

    def map(self, fn: TaskFn, items: Sequence[Any], retries: int = 2,
            progress: Tick | None = None) -> Iterator[Outcome]:  # fmt: skip
        for i, job in enumerate(items):
            if job.shard == 1:
                yield Failed(i, "WorkerCrashedError: the worker died (SIGSEGV)", retries + 1)
            else:
                yield Done(i, fn(job, progress or (lambda n: None)))


def test_a_shard_that_failed_every_try_is_listed_and_made_by_the_rerun(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "f"
    with monkeypatch.context() as m:
        m.setattr(G, "make_executor", lambda workers, ray: _LosesShard1())
        with pytest.raises(MoreError, match=r"1 shard\(s\) failed after 3 tries \(shard-00001"):
            generate(_cfg(out))
    manifest = read_manifest(out)
    assert [s["file"] for s in manifest["shards"]] == ["shard-00000.h5", "shard-00002.h5"]
    why = "WorkerCrashedError: the worker died (SIGSEGV)"
    assert manifest["failed"] == [{"file": "shard-00001.h5", "shard": 1, "reason": why, "tries": 3}]
    res = generate(_cfg(out))
    assert res.shards_written == ["shard-00001.h5"] and res.shards_skipped == 2
    assert sorted(_episodes(out)) == list(range(6)) and "failed" not in read_manifest(out)


def test_a_dataset_folder_the_worker_cannot_write_is_one_line(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the dataset folder should be")
    spec = G.EpisodeSpec.from_config(_cfg(tmp_path / "x"))
    job = ShardJob(spec, 0, range(0, 2), blocker, {})
    with pytest.raises(MoreError, match="cannot write the dataset folder") as e:
        make_shard(job, lambda n: None)
    assert "\n" not in str(e.value) and "every node" in str(e.value)
    assert blocker.read_text().startswith("a file")

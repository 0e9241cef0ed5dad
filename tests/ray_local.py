"""A local Ray instance for the tests: loopback only, two CPUs, no dashboard, small store.

Import the fixture into a test module (``from tests.ray_local import ray_local``) and
request it. Ray starts once per test session (the first module that asks starts it,
the others find it running) and is shut down at the session's end. Tests that need
it are skipped when Ray is not installed (it is in the ``dev`` extra).
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

STORE_BYTES = 96 * 1024**2


@pytest.fixture(scope="session")
def ray_local() -> Iterator[object]:
    ray = pytest.importorskip("ray")
    if ray.is_initialized():  # started by another module's copy of this fixture
        yield ray
        return
    ray.init(
        address="local",
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=STORE_BYTES,
        _node_ip_address="127.0.0.1",
        configure_logging=False,
        log_to_driver=False,
    )
    try:
        yield ray
    finally:
        ray.shutdown()


def task_pids(name: str) -> list[int]:
    """Processes whose title is Ray's ``ray::<name>`` (a worker running that task)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            title = (d / "cmdline").read_bytes().split(b"\0")[0].decode(errors="replace")
        except OSError:
            continue
        if title.startswith(f"ray::{name}"):
            pids.append(int(d.name))
    return pids


def kill_one_task(name: str, until: float, ready: object = None) -> int | None:
    """SIGKILL the first worker seen running task ``name`` (after ``ready()`` holds)."""
    while time.time() < until:
        if ready is None or ready():  # type: ignore[operator]
            pids = task_pids(name)
            if pids:
                os.kill(pids[0], signal.SIGKILL)
                return pids[0]
        time.sleep(0.05)
    return None

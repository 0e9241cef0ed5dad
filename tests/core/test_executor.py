"""core/executor.py: the same results on every executor, dead workers retried then
reported (their progress counted once), hung tasks killed at their time limit, task
errors raised in the driver, progress delivered while a task runs, Ray imported only
on request, and a missing cluster refused in one line within seconds."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from more.core.errors import MoreError
from more.core.executor import (
    ONE_THREAD_ENV,
    Done,
    Executor,
    Failed,
    InProcess,
    LocalProcesses,
    RayExecutor,
    Tick,
    _check_address,
    make_executor,
)
from tests.ray_local import ray_local

__all__ = ["ray_local"]


def square(item: tuple[int, str], tick: Tick) -> int:
    """The task: report two progress units, die first (marker ``d``) or always (``x``),
    or hang (``hang``)."""
    k, mode = item
    tick(1)
    if mode == "hang":
        time.sleep(3600)
    if mode.startswith("x") or (mode.startswith("d") and not Path(mode[1:]).exists()):
        if mode.startswith("d"):
            Path(mode[1:]).touch()
        os.kill(os.getpid(), signal.SIGKILL)
    if mode == "exit-after":  # the worker dies idle, once its result is on its way
        threading.Timer(0.2, os._exit, (1,)).start()
    if mode == "bad":
        raise MoreError(f"item {k}: bad input")
    if mode == "refused":  # the task's own error, of the kind a broken pipe also raises
        raise ConnectionRefusedError(f"item {k}: nothing listens there")
    tick(1)
    return k * k


def gated(gate: str, tick: Tick) -> str:
    """The task: one progress unit, then wait for the driver to open ``gate`` (a file
    it creates when the unit reaches it), then another."""
    tick(1)
    deadline = time.monotonic() + 60
    while not Path(gate).exists():
        if time.monotonic() > deadline:
            raise MoreError("the first unit never reached the driver while the task ran")
        time.sleep(0.05)
    tick(1)
    return "opened"


def process_threads(item: int, tick: Tick) -> int:
    """The task: a matrix product big enough for OpenBLAS to use its pool, then the
    number of threads this process runs."""
    import numpy as np

    a = np.random.default_rng(item).random((300, 300))
    for _ in range(5):
        a = a @ a / 300
    return len(os.listdir("/proc/self/task"))


def leave_a_mark(path: str, tick: Tick) -> int:
    """The task: register an exit handler that writes ``path``, as the simulator's
    scratch folder is removed by one."""
    import atexit

    atexit.register(Path(path).write_text, "the worker's exit handlers ran")
    return os.getpid()


def _gated_run(ex: Executor, gate: Path) -> list[int]:
    ticks: list[int] = []

    def progress(n: int) -> None:
        ticks.append(n)
        gate.touch()

    assert [o.value for o in ex.map(gated, [str(gate)], progress=progress)] == ["opened"]
    return ticks


class _Unloadable:
    """Pickles as a reference to a name this module lacks, as a node running an older
    version of the package meets a function the driver's version has."""

    def __reduce__(self) -> tuple[Any, ...]:
        return getattr, (sys.modules[__name__], "no_such_name")


def _run(
    ex: Executor, items: list[tuple[int, str]], retries: int = 2, timeout_s: float | None = None
) -> tuple[dict, int]:
    ticks: list[int] = []
    outcomes = ex.map(square, items, retries=retries, progress=ticks.append, timeout_s=timeout_s)
    got = {o.index: o for o in outcomes}
    return got, sum(ticks)


def test_in_process_and_local_processes_agree() -> None:
    items = [(k, "") for k in range(7)]
    for ex in (InProcess(), LocalProcesses(2)):
        got, ticks = _run(ex, items)
        assert {i: o.value for i, o in got.items()} == {k: k * k for k in range(7)}
        assert all(isinstance(o, Done) for o in got.values()) and ticks == 14


def test_progress_reaches_the_driver_while_the_task_runs(tmp_path: Path) -> None:
    """A bar fed only when a task ends would stall through a long shard: here the task
    waits for the driver to see its first unit (Ray's side is in the Ray test)."""
    assert _gated_run(LocalProcesses(2), tmp_path / "gate") == [1, 1]


DRIVER_WITH_NUMPY = """
import sys
import numpy  # imported by the driver's main module, as a user's script does

sys.path.insert(0, sys.argv[1])
from more.core.executor import LocalProcesses
from tests.core.test_executor import process_threads

if __name__ == "__main__":
    print([o.value for o in LocalProcesses(1).map(process_threads, [0, 1])])
"""


@pytest.mark.skipif(
    not Path("/proc/self/task").is_dir() or (os.cpu_count() or 1) < 2,
    reason="counts a Linux process's threads on a machine of 2 cores or more",
)
def test_a_local_worker_runs_one_blas_thread(tmp_path: Path) -> None:
    """Workers are the parallelism. A spawned worker imports the driver's main module
    before its own first line; when that module imports numpy (a script that calls
    ``generate``, bench/scale.py), the limit the worker set came too late and its
    OpenBLAS ran a thread per core: two pools on each core, and a loop of small products
    8x slower than in a Ray worker. The driver's environment is left as it was."""
    script = tmp_path / "driver.py"
    script.write_text(DRIVER_WITH_NUMPY)
    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}  # fmt: skip
    r = subprocess.run([sys.executable, str(script), str(Path(__file__).parents[2])],
                       capture_output=True, text=True, env=env, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[1, 1]", r.stdout
    before = {k: os.environ.get(k) for k in ONE_THREAD_ENV}
    list(LocalProcesses(1).map(process_threads, [0]))
    assert {k: os.environ.get(k) for k in before} == before


def test_a_local_worker_runs_its_exit_handlers(tmp_path: Path) -> None:
    """A worker skips the interpreter's slow teardown once its results are sent, but not
    its exit handlers (a task's clean-up registered with atexit ran no more)."""
    marks = [tmp_path / f"mark{k}" for k in range(2)]
    pids = [o.value for o in LocalProcesses(2).map(leave_a_mark, [str(m) for m in marks])]
    assert len(set(pids)) >= 1 and all(m.read_text().startswith("the worker") for m in marks)


def test_a_dead_local_worker_is_retried_then_reported(tmp_path: Path) -> None:
    items = [(0, ""), (1, f"d{tmp_path / 'once'}"), (2, "x"), (3, "")]
    got, ticks = _run(LocalProcesses(2), items, retries=1)
    assert [got[i].value for i in (0, 1, 3)] == [0, 1, 9]  # the one that died once: retried
    assert isinstance(got[2], Failed) and got[2].tries == 2 and "died" in got[2].reason
    # A rerun task's earlier units are taken back: 2 per finished task, and the unit of
    # the failed task's last try; without that the bar would count 9 of 8.
    assert ticks == 7


def test_a_worker_that_dies_between_tasks_is_replaced() -> None:
    """A worker that exits after sending its result, while the driver is busy with it (as
    generate is, rebuilding the manifest): the next task goes to a fresh process. The
    send to the dead one raised BrokenPipeError and ended the run (silently: exit 141)."""
    items = [(0, "exit-after"), *((k, "") for k in range(1, 6))]
    got = {}
    for o in LocalProcesses(2).map(square, items, retries=0):
        got[o.index] = o
        time.sleep(0.5)
    assert {i: o.value for i, o in got.items()} == {k: k * k for k in range(6)}


def test_a_hung_task_is_killed_at_its_time_limit_and_the_rest_finish() -> None:
    t0 = time.monotonic()
    got, _ = _run(LocalProcesses(2), [(0, ""), (1, "hang"), (2, ""), (3, "")], timeout_s=3)
    took = time.monotonic() - t0
    assert [got[i].value for i in (0, 2, 3)] == [0, 4, 9]
    assert isinstance(got[1], Failed) and got[1].reason == "timed out after 3 s"
    assert got[1].tries == 1 and 3 <= took < 30, took  # killed once, never retried
    with pytest.raises(MoreError, match="needs worker processes"):
        _run(InProcess(), [(0, "")], timeout_s=3)


def test_a_task_error_reaches_the_driver_as_it_was(tmp_path: Path) -> None:
    for ex in (InProcess(), LocalProcesses(2)):
        with pytest.raises(MoreError, match=r"^item 1: bad input$"):
            _run(ex, [(0, ""), (1, "bad")])
        # A task's ConnectionError is its error too (it read as a dead worker: retried,
        # then "worker process died", the live worker orphaned).
        with pytest.raises(ConnectionRefusedError, match="nothing listens"):
            _run(ex, [(0, ""), (1, "refused")])


def test_ray_gives_the_same_results_and_survives_dead_workers(
    ray_local: Any, tmp_path: Path
) -> None:
    items = [(0, ""), (1, f"d{tmp_path / 'once'}"), (2, "x"), (3, ""), (4, "")]
    with make_executor(workers=2, ray="local") as ex:
        assert isinstance(ex, RayExecutor) and ex.workers == 2
        got, ticks = _run(ex, items, retries=1)
        assert [got[i].value for i in (0, 1, 3, 4)] == [0, 1, 9, 16]
        assert isinstance(got[2], Failed) and got[2].tries == 2
        assert "WorkerCrashedError" in got[2].reason
        # Every finished task's two units; Ray does not deliver a retried task's items twice,
        # so only the failed task's units may add one (counted anew, up to 10 of 10).
        assert 8 <= ticks <= 9
        # The units stream while the task runs (the task thread's ticks are yielded).
        assert _gated_run(ex, tmp_path / "gate") == [1, 1]
        with pytest.raises(MoreError, match=r"^item 1: bad input$"):
            _run(ex, [(0, ""), (1, "bad")])
        got, _ = _run(ex, [(0, ""), (1, "hang"), (2, "")], timeout_s=2)
        assert [got[0].value, got[2].value] == [0, 4]
        assert isinstance(got[1], Failed) and got[1].reason == "timed out after 2 s"
        # A node whose code lacks what the task names (an older version of the package)
        # cannot load it: one line, not Ray's deserialisation traceback.
        cancelled: list[object] = []
        cancel = ray_local.cancel

        def spy(ref: object, **kw: Any) -> None:  # Ray's own cancel, each call recorded
            cancelled.append(ref)
            cancel(ref, **kw)

        ray_local.cancel = spy
        try:
            with pytest.raises(MoreError, match=r"could not load task 0 \(.*no_such_name"):
                list(ex.map(square, [_Unloadable()]))
        finally:
            ray_local.cancel = cancel
        # The failed task's stream, whose error was read, is not cancelled: a cancel that
        # races its last reply aborted the driver (Ray's "Tried to complete task that was
        # not pending"; it stopped a CI run). It was cancelled before.
        assert cancelled == []
        # A worker with other code (here: the driver's digest changed) is refused.
        ex.digest = "0.0.0+000000000000"
        with pytest.raises(MoreError, match="install the same version of this package"):
            _run(ex, [(0, "")])
    assert ray_local.is_initialized()  # the executor did not own the test's instance


def _cli(*args: str, ray_address: str | None = None) -> subprocess.CompletedProcess[str]:
    env = None if ray_address is None else {**os.environ, "RAY_ADDRESS": ray_address}
    return subprocess.run([sys.executable, "-m", "more.tools.cli", *args],
                          capture_output=True, text=True, timeout=120, env=env)  # fmt: skip


def test_no_cluster_at_the_address_is_one_line_within_seconds(tmp_path: Path) -> None:
    pytest.importorskip("ray")
    for address in ("127.0.0.1:9", "10.255.255.1:6379"):  # refused; unroutable (a timeout)
        t0 = time.monotonic()
        with pytest.raises(MoreError, match=f"--ray {address}: no Ray cluster answers there"):
            _check_address(address)
        assert time.monotonic() - t0 < 10
    # Through the command (its own process, where Ray is not started): one line, exit 2.
    r = _cli("sim", "generate", "--regime", "rigid_np", "--episodes", "2",
             "--out", str(tmp_path / "d"), "--ray", "127.0.0.1:9")  # fmt: skip
    err = r.stderr.strip()
    assert r.returncode == 2 and "\n" not in err, err
    assert err.startswith("more: error: --ray 127.0.0.1:9: no Ray cluster answers there"), err
    assert not (tmp_path / "d").exists()  # nothing written
    # --ray auto with a stale RAY_ADDRESS (a head that died): ray.init retried it for
    # minutes; a Ray Client address was refused as "not a Ray head node".
    auto = ("sim", "generate", "--regime", "rigid_np", "--episodes", "2",
            "--out", str(tmp_path / "d"), "--ray", "auto")  # fmt: skip
    t0 = time.monotonic()
    r = _cli(*auto, ray_address="127.0.0.1:9")
    err = r.stderr.strip()
    assert r.returncode == 2 and "\n" not in err and time.monotonic() - t0 < 30, err
    assert err.startswith("more: error: --ray auto (RAY_ADDRESS or Ray's address file: "
                          "127.0.0.1:9): no Ray cluster answers there"), err  # fmt: skip
    r = _cli("sim", "generate", "--regime", "rigid_np", "--episodes", "2",
             "--out", str(tmp_path / "d"), "--ray", "ray://127.0.0.1:10001")  # fmt: skip
    assert r.returncode == 2 and "Ray Client addresses are not supported" in r.stderr, r.stderr
    r = _cli(*auto, ray_address="ray://127.0.0.1:10001")  # what --ray auto would have taken
    assert r.returncode == 2 and "--ray auto (RAY_ADDRESS=ray://" in r.stderr, r.stderr
    assert not (tmp_path / "d").exists()
    with pytest.raises(MoreError, match="expected local, auto or HOST:PORT"):
        make_executor(ray="nowhere")


def test_ray_is_imported_only_when_asked_for() -> None:
    code = ("import sys, more.core.executor, more.sim.generate, more.plan.trials, "
            "more.model.metrics, more.tools.cli; print('ray' in sys.modules)")  # fmt: skip
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr

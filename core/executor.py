"""Fan independent tasks out: in this process, in local processes, or on a Ray cluster.

Every embarrassingly parallel stage (dataset shards, MPC trials, evaluation
chunks) hands a module-level function and a list of items to one
:class:`Executor` and reads the results back as they complete:

    with make_executor(workers=2, ray=None) as ex:
        for done in ex.map(make_shard, jobs, progress=bar.update):
            ...  # a Done(index, value) or a Failed(index, reason, tries)

The task function has the signature ``fn(item, tick) -> value``; ``tick(n)``
reports ``n`` units of progress (episodes, say) to the driver's bar while the
task runs, whatever executor runs it.

Faults. A :class:`MoreError` (or any other exception) raised inside a task stops
the run and is raised again in the driver: bad input and bugs are not retried.
A task whose *process dies* (a segfaulting physics step, an out-of-memory kill,
a lost Ray node) is retried up to ``retries`` more times, then reported as
:class:`Failed` with its reason; the map never waits on a dead worker. With
``timeout_s``, a task still running after that long is killed and reported as
:class:`Failed` at once (a call that hung once, a physics engine's, hangs again);
worker processes or Ray are needed for that: nothing can stop a call in this process.

Implementations:

- :class:`InProcess`: the tasks one after another in this process (``--workers 1``);
- :class:`LocalProcesses`: a pool of ``spawn`` processes on this machine
  (``--workers N``), one torch/OpenMP thread each;
- :class:`RayExecutor`: Ray tasks (``--ray local|auto|HOST:PORT``). Ray is an
  optional extra (``pip install -e '.[ray]'``), imported only here and only when
  asked for. Each Ray task first compares the package version and a digest of
  its source files against the driver's, so a node with other code is refused.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import hashlib
import importlib.util
import multiprocessing as mp
import multiprocessing.connection as mpc
import os
import queue
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from more.core.errors import MoreError

Tick = Callable[[int], None]
TaskFn = Callable[[Any, Tick], Any]

RETRIES = 2
"""Default extra tries of a task whose process died (so at most 3 runs)."""
CONNECT_TIMEOUT_S = 5.0
"""How long ``--ray HOST:PORT`` waits for the cluster's address to answer."""
LOCAL_OBJECT_STORE_BYTES = 256 * 1024**2
"""Object store of a ``--ray local`` instance: small, the tasks share only weights."""
SUBPACKAGES = ("core", "sim", "real", "calib", "model", "plan", "tools")


class VersionMismatch(MoreError):
    """A worker runs other code than the driver."""


@dataclass
class Done:
    index: int
    value: Any


@dataclass
class Failed:
    index: int
    reason: str
    tries: int


Outcome = Done | Failed


@functools.cache
def code_digest() -> str:
    """``<version>+<sha256 prefix>`` of every source file of the ``more`` package."""
    import more

    h = hashlib.sha256()
    for name in ("more", *(f"more.{s}" for s in SUBPACKAGES)):
        spec = importlib.util.find_spec(name)
        roots = (spec.submodule_search_locations or []) if spec is not None else []
        for root in roots:
            for path in sorted(Path(root).rglob("*.py")):
                h.update(f"{name}/{path.relative_to(root)}".encode())
                h.update(path.read_bytes())
    return f"{more.__version__}+{h.hexdigest()[:12]}"


ONE_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""What a worker process's thread pools read when their library loads: OpenMP (torch,
Open3D), NumPy's OpenBLAS, MKL."""


def _quiet_threads() -> None:
    """One torch/OpenMP thread per worker process: the parallelism is the workers."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # read by torch when it is imported
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


@contextlib.contextmanager
def _one_thread_env() -> Iterator[None]:
    """The environment a spawned worker starts with: one thread for each pool that reads
    :data:`ONE_THREAD_ENV` (unless the user set it). Set in the worker itself it came too
    late for NumPy, which the spawn bootstrap imports before the worker's first line: each
    worker's OpenBLAS ran a thread per core, two workers four threads on 2 cores, and a
    small matrix product waited on the other pool (an 8x slower loop of 200x200 products
    against a Ray worker, which starts with OMP_NUM_THREADS=1)."""
    added = [k for k in ONE_THREAD_ENV if k not in os.environ]
    for k in added:
        os.environ[k] = "1"
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


class Executor:
    """Runs ``fn(item, tick)`` for each item; see the module docstring."""

    name = "in-process"
    workers = 1
    distributed = False
    """True when the tasks may run on other machines (their files must be shared)."""

    def share(self, obj: Any) -> Any:
        """A handle to ``obj`` that tasks read with :meth:`fetch` (Ray: the object store)."""
        return obj

    def map(
        self, fn: TaskFn, items: Sequence[Any], retries: int = RETRIES,
        progress: Tick | None = None, timeout_s: float | None = None,
    ) -> Iterator[Outcome]:  # fmt: skip
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def fetch(handle: Any) -> Any:
    """The object behind a :meth:`Executor.share` handle, inside a task."""
    if type(handle).__name__ == "ObjectRef":
        import ray

        return ray.get(handle)
    return handle


def _no_tick(n: int) -> None:
    pass


class InProcess(Executor):
    """One task after another, here (a dying task takes the run with it)."""

    def map(
        self, fn: TaskFn, items: Sequence[Any], retries: int = RETRIES,
        progress: Tick | None = None, timeout_s: float | None = None,
    ) -> Iterator[Outcome]:  # fmt: skip
        if timeout_s is not None:
            raise MoreError("a task time limit needs worker processes (--workers 2 or --ray)")
        for i, item in enumerate(items):
            yield Done(i, fn(item, progress or _no_tick))


def _worker_main(conn: Any) -> None:
    """A local worker: run the tasks the driver sends until it sends None."""
    _quiet_threads()
    while (msg := conn.recv()) is not None:
        fn, item = msg
        try:
            conn.send(("done", fn(item, lambda n: conn.send(("tick", n)))))
        except Exception as exc:
            where = traceback.format_exc()
            try:
                conn.send(("error", exc, where))
            except Exception:  # an exception that does not pickle: its text still travels
                conn.send(("error", RuntimeError(repr(exc)), where))
    # Every result is sent: run the exit handlers (a task's own clean-up may rely on
    # them), then skip the rest of the interpreter's teardown (the finalisers of
    # the simulators' and numpy's modules), which the driver's map waited on at its end,
    # 0.4-0.5 s a run.
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


@dataclass
class _Worker:
    proc: Any
    conn: Any
    task: int | None = None
    started: float = 0.0
    """``time.monotonic()`` when its task was sent."""


class LocalProcesses(Executor):
    """``workers`` ``spawn`` processes on this machine, one task at a time each.

    The driver knows which task each process runs, so a process that dies charges
    one try to that task only; a fresh process takes its place.
    """

    name = "processes"

    def __init__(self, workers: int) -> None:
        self.workers = workers
        self._ctx = mp.get_context("spawn")  # fresh physics clients and thread pools

    def _start(self) -> _Worker:
        ours, theirs = self._ctx.Pipe()
        proc = self._ctx.Process(target=_worker_main, args=(theirs,), daemon=True)
        with _one_thread_env():
            proc.start()
        theirs.close()
        return _Worker(proc, ours)

    def map(
        self, fn: TaskFn, items: Sequence[Any], retries: int = RETRIES,
        progress: Tick | None = None, timeout_s: float | None = None,
    ) -> Iterator[Outcome]:  # fmt: skip
        tries = [0] * len(items)
        ticked = [0] * len(items)  # units task i reported: taken back if it is run again
        todo = list(range(len(items)))[::-1]
        pool = [self._start() for _ in range(min(self.workers, len(items)))]
        try:
            while todo or any(w.task is not None for w in pool):
                for k, w in enumerate(pool):
                    if w.task is None and todo:
                        i = todo.pop()
                        try:
                            w.conn.send((fn, items[i]))
                        except OSError:  # it died idle (killed for memory, say): no try lost
                            w.conn.close()
                            w.proc.join(timeout=1)
                            if w.proc.is_alive():
                                w.proc.kill()
                                w.proc.join()
                            pool[k] = w = self._start()
                            w.conn.send((fn, items[i]))
                        w.task, w.started = i, time.monotonic()
                busy = [w for w in pool if w.task is not None]
                wait = None
                if timeout_s is not None:
                    wait = max(0.0, min(w.started for w in busy) + timeout_s - time.monotonic())
                mpc.wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], wait)
                for k, w in enumerate(pool):
                    if w.task is None:
                        continue
                    i = w.task
                    late = timeout_s is not None and time.monotonic() - w.started > timeout_s
                    if late and not w.conn.poll():  # nothing to read: still in the call
                        w.proc.kill()  # a hung call: killed, and not tried again
                        w.proc.join()
                        pool[k] = self._start()
                        yield Failed(i, f"timed out after {timeout_s:g} s", tries[i] + 1)
                        continue
                    error: BaseException | None = None
                    try:
                        while w.conn.poll():
                            msg = w.conn.recv()
                            if msg[0] == "tick":
                                ticked[i] += msg[1]
                                if progress is not None:
                                    progress(msg[1])
                                continue
                            w.task = None
                            if msg[0] == "error":
                                error = msg[1]
                                break
                            yield Done(i, msg[1])
                            break
                        if error is None and (w.task is None or w.proc.is_alive()):
                            continue
                    except (EOFError, ConnectionError):
                        pass  # the pipe broke: the worker died
                    # Raised here, not in the try: a task's own ConnectionError (a refused
                    # socket, say) is its error, not a dead worker to retry.
                    if error is not None:
                        if not isinstance(error, MoreError):  # a bug: its trace
                            error.add_note(f"in a worker process:\n{msg[2]}")
                        raise error
                    tries[i] += 1  # the process died while running task i
                    code = w.proc.exitcode
                    why = f"signal {-code}" if code is not None and code < 0 else f"exit {code}"
                    if tries[i] > retries:
                        yield Failed(i, f"worker process died ({why})", tries[i])
                    else:
                        todo.append(i)
                        if ticked[i] and progress is not None:
                            progress(-ticked[i])  # the rerun reports them again
                        ticked[i] = 0
                    pool[k] = self._start()
        finally:
            for w in pool:
                with contextlib.suppress(OSError):
                    w.conn.send(None)
            for w in pool:
                w.proc.join(timeout=2 if w.task is None else 0.1)
                if w.proc.is_alive():
                    w.proc.kill()
                    w.proc.join()


# --------------------------------------------------------------------------- Ray


def _check_address(address: str, label: str | None = None) -> None:
    """Fail fast (one line) when no Ray cluster answers at ``HOST:PORT``.

    ``ray.init`` itself retries for about 20 s and logs each try. First a TCP
    connect, then one call of the GCS's own ``GetClusterId`` (Ray's generated gRPC
    stub), so that another server on the port is refused as well.
    """
    host, port = _host_port(address)
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            pass
        reason = _gcs_fault(f"{host}:{port}")
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
    if reason:
        raise MoreError(
            f"--ray {label or address}: no Ray cluster answers there ({reason}); start one with "
            "`ray start --head` (see docs/scale.md) or use --ray local"
        )


def _auto_address() -> str | None:
    """The HOST:PORT that ``ray.init(address="auto")`` would connect to (``RAY_ADDRESS``,
    else the address file of the last cluster started here), or None where there is none
    or this Ray cannot say (Ray's own lookup is not public API)."""
    try:
        from ray._private.services import find_bootstrap_address
    except ImportError:
        return None
    found = os.environ.get("RAY_ADDRESS") or find_bootstrap_address(None)
    if not found or found == "auto" or "://" in found:
        return None
    try:
        _host_port(found)
    except MoreError:
        return None
    return str(found)


def _host_port(address: str) -> tuple[str, int]:
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        raise MoreError(f"--ray {address}: expected local, auto or HOST:PORT (e.g. 10.0.0.1:6379)")
    return host, int(port)


def _gcs_fault(address: str) -> str | None:
    import grpc
    from ray.core.generated import gcs_service_pb2 as pb
    from ray.core.generated import gcs_service_pb2_grpc as stubs

    with grpc.insecure_channel(address) as channel:
        try:
            stubs.NodeInfoGcsServiceStub(channel).GetClusterId(
                pb.GetClusterIdRequest(),  # type: ignore[attr-defined]
                timeout=CONNECT_TIMEOUT_S,
            )
        except grpc.RpcError as exc:
            code = exc.code()
            if code in (grpc.StatusCode.UNIMPLEMENTED, grpc.StatusCode.UNAVAILABLE,
                        grpc.StatusCode.DEADLINE_EXCEEDED):  # fmt: skip
                return f"not a Ray head node: {code.name.lower()}"
    return None  # answered (or refused us for want of a token): a Ray GCS


@dataclass
class _Result:
    """The last item a Ray task yields: its value (every item before it is a count of
    progress units)."""

    value: Any


def _ray_stream(fn: TaskFn, item: Any, digest: str) -> Iterator[int | _Result]:
    """The body of every Ray task, a generator that Ray streams to the driver: check the
    code, yield 0 (the task began: a time limit counts from here, not from the queue),
    then each progress tick as ``fn`` reports it, and last ``fn``'s value.

    The progress travels with the task's own stream, not through an actor: an actor is one
    more worker process to start per run (about a second of a core, and on a small
    machine the task waiting for its worker). ``fn`` runs in a thread of the task so that
    its ticks can be yielded while it runs. When Ray runs a task again (its worker died),
    the items the first run already yielded are not delivered twice, so a bar counts
    every unit once; its "began" is not either, so on Ray a time limit counts from the
    task's first start. (Named anew when it became a generator: a node with the older
    package lacks the name, and the task is refused in one line.)"""
    mine = code_digest()
    if mine != digest:
        raise VersionMismatch(
            f"node {socket.gethostname()} runs more {mine}, the driver runs {digest}: "
            "install the same version of this package on every node"
        )
    _quiet_threads()
    yield 0
    ticks: queue.SimpleQueue[int | None] = queue.SimpleQueue()
    out: list[Any] = []

    def body() -> None:
        try:
            out.append(_Result(fn(item, ticks.put)))
        except BaseException as exc:  # raised again below, in the task's own thread
            out.append(exc)
        finally:
            ticks.put(None)

    runner = threading.Thread(target=body, name=getattr(fn, "__name__", "task"), daemon=True)
    runner.start()
    while (n := ticks.get()) is not None:
        yield n
    runner.join()
    if isinstance(out[0], BaseException):
        raise out[0]
    yield out[0]


class RayExecutor(Executor):
    """Ray tasks, one CPU each, on a local instance or a cluster."""

    name = "ray"
    distributed = True

    def __init__(self, address: str, workers: int = 0) -> None:
        try:
            import ray
        except ImportError:
            raise MoreError(
                "--ray needs Ray: pip install -e '.[ray]' (or pip install 'ray>=2.60')"
            ) from None
        env = os.environ.get("RAY_ADDRESS", "")
        client = address if address.startswith("ray://") else None
        if address == "auto" and "://" in env:  # ray.init would take it for "auto"
            client = f"auto (RAY_ADDRESS={env})"
        if client is not None:
            raise MoreError(
                f"--ray {client}: Ray Client addresses are not supported; run the command "
                "on a node of the cluster with --ray auto or --ray HOST:PORT (docs/scale.md)"
            )
        if address not in ("local", "auto"):
            _host_port(address)
        self._ray = ray
        self._owner = not ray.is_initialized()
        if self._owner:
            if address not in ("local", "auto"):
                _check_address(address)
            elif address == "auto" and (found := _auto_address()) is not None:
                # A stale RAY_ADDRESS or address file: ray.init retried it for minutes.
                _check_address(found, f"auto (RAY_ADDRESS or Ray's address file: {found})")
            kw: dict[str, Any] = dict(include_dashboard=False, configure_logging=False,
                                      log_to_driver=False)  # fmt: skip
            if address == "local":
                kw |= dict(num_cpus=workers or os.cpu_count() or 1,
                           object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                           _node_ip_address="127.0.0.1")  # fmt: skip
            try:
                ray.init(address=address, **kw)
            except ConnectionError as exc:
                raise MoreError(f"--ray {address}: {str(exc).splitlines()[0]}") from None
        self.digest = code_digest()  # before any task starts, so later edits show up
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = min(workers, cpus) if workers else cpus
        self.address = address

    def share(self, obj: Any) -> Any:
        return self._ray.put(obj)

    def map(
        self, fn: TaskFn, items: Sequence[Any], retries: int = RETRIES,
        progress: Tick | None = None, timeout_s: float | None = None,
    ) -> Iterator[Outcome]:  # fmt: skip
        ray = self._ray
        task = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(_ray_stream)
        task = task.options(name=getattr(fn, "__name__", "task"))  # the worker's title: ray::NAME
        fn_ref, digest = ray.put(fn), self.digest
        waiting = list(range(len(items)))[::-1]
        running: dict[Any, int] = {}  # the task's stream -> its index
        began: dict[int, float] = {}  # task -> when the driver heard it began
        try:
            while waiting or running:
                while waiting and len(running) < self.workers:
                    i = waiting.pop()
                    running[task.remote(fn_ref, items[i], digest)] = i
                ready, _ = ray.wait(list(running), num_returns=1, timeout=0.5)
                if ready:  # every stream with an item waiting, not only the first
                    ready, _ = ray.wait(list(running), num_returns=len(running), timeout=0)
                for stream in ready:
                    i = running[stream]
                    try:
                        got = self._next(stream, i, retries)
                    except BaseException:
                        del running[stream]  # its error was read: the task ends by itself
                        raise
                    if isinstance(got, int):
                        if i not in began:
                            began[i] = time.monotonic()
                        if got and progress is not None:
                            progress(got)
                        continue
                    del running[stream]
                    yield got
                if timeout_s is None:
                    continue
                now = time.monotonic()
                for stream, i in list(running.items()):
                    if i in began and now - began[i] > timeout_s:
                        if not self._cancel_idle(stream):
                            continue  # its next item (its result, maybe) is read first
                        del running[stream]
                        yield Failed(i, f"timed out after {timeout_s:g} s", 1)
        finally:
            for stream in running:  # a task left to finish ends with its job at the latest
                self._cancel_idle(stream)

    def _cancel_idle(self, stream: Any) -> bool:
        """Force-cancel a task whose stream has nothing to read; whether it did.

        A force-cancel that races a task's last reply aborts the driver in Ray's core
        worker ("Check failed: ... Tried to complete task that was not pending", Ray
        2.61): it ended a CI run here when the stream whose error had just been read was
        cancelled. So a task with an item waiting is left alone.
        """
        ray = self._ray
        if ray.wait([stream], timeout=0)[0]:
            return False
        ray.cancel(stream, force=True)
        return True

    def _next(self, stream: Any, i: int, retries: int) -> int | Outcome:
        """The next item of a task's stream (ready): a count of progress units, or the
        task's outcome."""
        try:
            ref = next(stream)
        except StopIteration:  # ended without its value: cannot happen unless Ray lost it
            return Failed(i, "the task's stream ended without its result", 1)
        got = self._outcome(ref, i, retries)
        if isinstance(got, Done) and not isinstance(got.value, _Result):
            return int(got.value)
        return Done(i, got.value.value) if isinstance(got, Done) else got

    def _outcome(self, ref: Any, i: int, retries: int) -> Outcome:
        ray = self._ray
        x = ray.exceptions
        lost = (x.WorkerCrashedError, x.NodeDiedError, x.OutOfMemoryError, x.ObjectLostError)
        try:
            return Done(i, ray.get(ref))
        except ray.exceptions.RayTaskError as exc:
            cause = exc.cause
            if isinstance(cause, MoreError):
                raise type(cause)(str(cause)) from None
            if isinstance(cause, x.RaySystemError):  # the task or its input did not load
                first = str(cause).strip().splitlines()[0].removeprefix("System error: ")
                raise VersionMismatch(
                    f"a Ray node could not load task {i} ({first}): install the same "
                    "version of this package on every node"
                ) from None
            raise cause from None
        except lost as exc:
            reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            return Failed(i, f"{type(exc).__name__}: {reason}", retries + 1)

    def close(self) -> None:
        if self._owner and self._ray.is_initialized():
            self._ray.shutdown()


def make_executor(workers: int = 0, ray: str | None = None) -> Executor:
    """The one place that reads ``--workers`` and ``--ray``.

    ``workers``: 0 or 1 runs in this process without ``--ray``; N > 1 starts N local
    processes. With ``--ray`` it bounds the tasks in flight (0: every CPU of the
    cluster; ``local`` starts an instance with that many CPUs, 0: this machine's).
    ``ray``: ``local`` (a private instance on the loopback address), ``auto`` (the
    cluster this machine belongs to: ``RAY_ADDRESS`` or ``ray start``'s), or
    ``HOST:PORT`` of a head node.
    """
    check_parallel(workers, ray)
    if ray is not None:
        return RayExecutor(ray, workers)
    return LocalProcesses(workers) if workers > 1 else InProcess()


def check_parallel(workers: int, ray: str | None) -> None:
    """Validate ``--workers`` and ``--ray`` (called from configs' ``__post_init__``)."""
    if workers < 0:
        raise MoreError(f"--workers must be >= 0, got {workers}")
    if ray is not None and not ray.strip():
        raise MoreError("--ray needs local, auto or HOST:PORT")
    if ray is not None and ray not in ("local", "auto"):
        _host_port(ray)  # the form, before anything starts

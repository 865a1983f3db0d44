"""Running per-shard tasks on Dask, with progress, resuming from committed partials.

Tasks are pure functions of (item, parameters) that return their result; the driver commits
each result as a partial of the artifact being written, in whatever order tasks finish, and
the stage assembles the partials in a fixed order afterwards. So the output does not depend
on the number of workers, on the scheduler or on completion order.

Without a scheduler, one worker (``--workers 1``) or a single task runs in this process
(:func:`runs_in_process`): the same task functions on the same items, each result committed
as it comes, so partials, resuming and the bytes are those of a cluster run, without the
cluster's start (~2-3 s) or the transfer of every result from a worker process.
"""

from __future__ import annotations

import contextlib
import contextvars
import logging
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import CancelledError
from dataclasses import dataclass
from typing import Any

log = logging.getLogger("pipelines")


@dataclass(frozen=True)
class Execution:
    """Where tasks run.

    Attributes:
        workers: processes of the default LocalCluster (0 = one per core).
        scheduler: address of an existing Dask scheduler (`tcp://host:port`); overrides workers.
        progress: show a progress bar (None: only on a terminal).
    """

    workers: int = 0
    scheduler: str | None = None
    progress: bool | None = None

    def num_workers(self) -> int:
        return self.workers if self.workers > 0 else (os.cpu_count() or 1)


def runs_in_process(execution: Execution, tasks: int) -> bool:
    """True where `tasks` tasks run in this process rather than on Dask: no scheduler was
    named and one worker is asked for, or there is at most one task (a cluster would add its
    start and a result transfer, and run it no faster)."""
    return execution.scheduler is None and (execution.num_workers() == 1 or tasks <= 1)


_shared: contextvars.ContextVar[contextlib.ExitStack | None] = contextvars.ContextVar(
    "shared_clients", default=None)
_clients: dict[Execution, Any] = {}


@contextlib.contextmanager
def shared_clients() -> Iterator[None]:
    """Within this block, stages that run tasks share one client per Execution (started on
    first use, so cache hits start nothing), instead of each starting its own cluster."""
    with contextlib.ExitStack() as stack:
        token = _shared.set(stack)
        try:
            yield
        finally:
            _shared.reset(token)
            _clients.clear()


@contextlib.contextmanager
def dask_client(execution: Execution) -> Iterator[Any]:
    """A `distributed.Client`: on the given scheduler, or on a new LocalCluster."""
    stack = _shared.get()
    if stack is None:
        with _new_client(execution) as client:
            yield client
        return
    if execution not in _clients:
        _clients[execution] = stack.enter_context(_new_client(execution))
    yield _clients[execution]


@contextlib.contextmanager
def _new_client(execution: Execution) -> Iterator[Any]:
    from distributed import Client, LocalCluster

    if execution.scheduler:
        try:
            client = Client(execution.scheduler, timeout="10s")
        except OSError as e:
            raise RuntimeError(f"cannot reach Dask scheduler {execution.scheduler}: {e}") from None
        with client:
            yield client
        return
    import dask

    method = _start_method()
    env = None
    if method == "forkserver":
        _ensure_forkserver()
        env = _worker_env()
    # One thread per process: the tasks are CPU-bound Python, so processes give parallelism.
    # Worker logs are silenced below CRITICAL: a failing task's exception is re-raised here
    # and reported as one line, so the workers' own "Compute Failed" tracebacks are noise.
    # The scheduler's HTTP server takes any free port (":0"; None would still try 8787 and
    # warn over four lines whenever another cluster, e.g. a second run, holds it).
    # The start method is set for the workers' start only, not for other clusters of this
    # process (a worker restarted later is spawned).
    with dask.config.set({_METHOD_KEY: method}):
        cluster = LocalCluster(n_workers=execution.num_workers(), threads_per_worker=1,
                               processes=True, dashboard_address=":0",
                               silence_logs=logging.CRITICAL, env=env)
    with cluster, Client(cluster) as client:
        yield client


_METHOD_KEY = "distributed.worker.multiprocessing-method"
_preload: set[str] = set()
_WARM_MODULE = "pipelines.worker_warm"  # imported last by the forkserver: see that module
WARM_ENV = "EV_WARM_MODULES"  # the forkserver's: the task modules whose warm_up() it runs


def preload_task_modules(modules: Sequence[str]) -> None:
    """Name the modules whose tasks the local workers will run: a forkserver (see
    `start_local_workers`) imports them once, before forking the workers."""
    _preload.update(modules)


def _start_method() -> str:
    """How the default LocalCluster starts its worker processes: the method the user gave
    Dask (``distributed.worker.multiprocessing-method``, e.g. by its environment variable) is
    kept; else ``forkserver`` where the platform has it, else Dask's ``spawn``."""
    import multiprocessing

    import dask
    import distributed  # noqa: F401  (its configuration defaults)

    configured = dask.config.get(_METHOD_KEY)
    if configured != "spawn" or "DASK_DISTRIBUTED__WORKER__MULTIPROCESSING_METHOD" in os.environ:
        return configured
    return "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"


def start_local_workers(execution: Execution, tasks: int) -> None:
    """Begin what a LocalCluster for `tasks` tasks needs before it is asked for, so that it
    overlaps the driver's own work (e.g. hashing the inputs): the forkserver, a clean process
    that imports the task modules once, runs their `warm_up()` (`pipelines.worker_warm`: the
    tasks' compiled functions loaded) and forks each worker from there (ready in ~0.1 s with
    nothing left to load, instead of 1-2 s of imports and ~0.5 s of numba on its first task
    for a spawned process). Plain fork is not used: it would copy the driver's threads' state
    (Dask's event loop, polars' and BLAS's pools). The workers' environment is the driver's
    when the cluster starts (`_worker_env`); their `sys.path` is the driver's when the
    forkserver started. Nothing happens where the tasks run in this process or on a given
    scheduler."""
    if not (runs_in_process(execution, tasks) or execution.scheduler) \
            and _start_method() == "forkserver":
        _ensure_forkserver()


def _ensure_forkserver() -> None:
    """Start the forkserver with the task modules as its preload (no-op where it runs)."""
    import multiprocessing.forkserver

    import dask
    import distributed.utils

    multiprocessing.get_context("forkserver").set_forkserver_preload(
        ["distributed", *sorted(_preload), _WARM_MODULE])
    # What Dask sets before it spawns a worker, one BLAS / OpenMP thread per worker: the
    # forkserver's imports must see it, since the workers inherit the server's environment.
    # Not its MALLOC_TRIM_THRESHOLD_: returning freed memory to the system at once doubled
    # the time of curate's tasks here (each record's arrays are mapped and unmapped again).
    env = {k: str(v) for k, v in dask.config.get("distributed.nanny.pre-spawn-environ").items()
           if k != "MALLOC_TRIM_THRESHOLD_"} | {WARM_ENV: ",".join(sorted(_preload))}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        multiprocessing.forkserver.ensure_running()  # returns at once; the server imports
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k)
            else:
                os.environ[k] = v
    # Dask would otherwise import its own preload list (pandas among it) into this process.
    if hasattr(distributed.utils, "_forkserver_preload_set"):
        distributed.utils._forkserver_preload_set = True


def _worker_env() -> dict[str, str]:
    """The environment of workers forked from the forkserver: this process's now (credentials,
    paths set since the server started), as a spawned worker would inherit it, less what
    Dask sets for its workers itself."""
    import dask

    own = {*dask.config.get("distributed.nanny.pre-spawn-environ"), "PYTHONHASHSEED"}
    return {k: v for k, v in os.environ.items() if k not in own}


class Progress:
    """Shards done, scenarios/s and ETA: a bar on a terminal, log lines otherwise."""

    def __init__(self, label: str, total: int, enabled: bool | None) -> None:
        self.label, self.total = label, total
        self.done = self.records = 0
        self.t0 = time.monotonic()
        self._last_log = 0.0
        use_bar = sys.stderr.isatty() if enabled is None else enabled
        self.bar = None
        if use_bar and total:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=label, unit="shard", file=sys.stderr, leave=False)

    def update(self, records: int) -> None:
        self.done += 1
        self.records += records
        rate = self.records / max(time.monotonic() - self.t0, 1e-9)
        if self.bar is not None:
            self.bar.set_postfix_str(f"{rate:,.0f} scenarios/s")
            self.bar.update(1)
            return
        now = time.monotonic()
        if self.done == self.total or now - self._last_log >= 5.0:
            self._last_log = now
            eta = (self.total - self.done) * (now - self.t0) / self.done
            log.info("%s: %d/%d shards, %d scenarios, %.0f scenarios/s, ETA %.0f s",
                     self.label, self.done, self.total, self.records, rate, eta)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def map_tasks(label: str, fn: Callable[[Any], Any], items: Sequence[Any],
               execution: Execution) -> list[Any]:
    """``[fn(item) for item in items]`` as Dask tasks (in item order); the first error raises."""
    if not items:
        return []
    if runs_in_process(execution, len(items)):
        return [fn(item) for item in items]
    with dask_client(execution) as client:
        from distributed import KilledWorker

        futures = client.map(fn, list(items), key=[f"{label}-{i}-{os.getpid()}-{time.time_ns()}"
                                                    for i in range(len(items))], pure=False)
        try:
            return client.gather(futures)
        except KilledWorker:
            raise RuntimeError(f"{label}: every Dask worker that ran a task died (out of "
                               f"memory or killed)") from None
        finally:
            client.cancel(futures)


def input_hasher(execution: Execution, remote: bool) -> Callable[[list[str]], list[str]] | None:
    """How raw input digests are computed: as Dask tasks where the inputs are (on the
    workers) with ``--scheduler``, and always for object URLs, so that the driver reads only
    metadata; None (the driver hashes local files itself, with threads) otherwise."""
    if not (execution.scheduler or remote):
        return None
    from pipelines.artifacts.digests import sha256_input

    def hasher(paths: list[str]) -> list[str]:
        log.info("digest: hashing %d inputs on the Dask workers", len(paths))
        return map_tasks("digest", sha256_input, paths, execution)

    return hasher


def run_tasks(label: str, fn: Callable[..., Any], items: Sequence[Any], keys: Sequence[str],
              done: Callable[[str], bool], commit: Callable[[str, Any], int],
              execution: Execution, **params: Any) -> int:
    """Run `fn(item, **params)` for every item whose key is not `done`, committing each result.

    `commit(key, result)` stores a result and returns the number of records it covers (for
    the progress line). Returns the number of tasks run. The first task error stops the run
    (after cancelling the rest) and is raised; results committed before it stay committed.
    A task whose workers keep dying (Dask retries it on another worker first) or a lost
    scheduler is a RuntimeError with a one-line message naming the item.
    """
    todo = [(k, it) for k, it in zip(keys, items) if not done(k)]
    if len(todo) < len(items):
        log.info("%s: resuming, %d of %d shards already done", label, len(items) - len(todo),
                 len(items))
    if not todo:
        return 0
    progress = Progress(label, len(todo), execution.progress)
    try:
        if runs_in_process(execution, len(todo)):
            for key, item in todo:
                progress.update(commit(key, fn(item, **params)))
            return len(todo)
        with dask_client(execution) as client:
            from distributed import KilledWorker, as_completed

            by_key = dict(todo)
            futures = {client.submit(fn, it, key=f"{label}-{k}-{os.getpid()}", pure=False,
                                     **params): k for k, it in todo}
            key = None
            try:
                for future in as_completed(futures):
                    key = futures[future]
                    result = future.result()  # re-raises the task's exception here
                    progress.update(commit(key, result))
            except BaseException as e:
                client.cancel(list(futures))
                what = getattr(by_key.get(key), "path", key)
                if isinstance(e, KilledWorker):
                    raise RuntimeError(f"{label}: every Dask worker that ran the task of {what} "
                                       f"died (out of memory or killed); finished shards are "
                                       f"kept") from None
                if isinstance(e, CancelledError):
                    raise RuntimeError(f"{label}: the Dask scheduler cancelled the task of "
                                       f"{what} (scheduler or connection lost); finished shards "
                                       f"are kept") from None
                raise
    finally:
        progress.close()
    return len(todo)


class _Stopped(Exception):
    """The tasks failed: an assembly waiting for their results stops."""


class Assembly:
    """Runs ``consume(wait)`` in a thread beside the tasks, so that assembling their results
    in key order overlaps the tasks instead of following them.

    ``wait(key)`` returns once ``key`` is done (committed before, ``done(key)``, or announced
    by :meth:`committed` from the commit callback). :meth:`result` joins the thread and returns
    what ``consume`` returned, or raises its error. Leaving the with-block on an error (a task
    failed) stops a waiting ``consume``. The output is that of assembling after the tasks:
    ``consume`` sees the results in the same order either way.
    """

    def __init__(self, consume: Callable[[Callable[[str], None]], Any],
                 done: Callable[[str], bool]) -> None:
        self._consume, self._done = consume, done
        self._cond = threading.Condition()
        self._keys: set[str] = set()
        self._stop = False
        self._value: Any = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="assembly", daemon=True)

    def __enter__(self) -> Assembly:
        self._thread.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            with self._cond:
                self._stop = True
                self._cond.notify_all()
            self._thread.join()

    def committed(self, key: str) -> None:
        with self._cond:
            self._keys.add(key)
            self._cond.notify_all()

    def _wait(self, key: str) -> None:
        if self._done(key):
            return
        with self._cond:
            while key not in self._keys:
                if self._stop:
                    raise _Stopped
                self._cond.wait()

    def _run(self) -> None:
        try:
            self._value = self._consume(self._wait)
        except _Stopped:
            pass
        except BaseException as e:  # re-raised by result(), in the driver's thread
            self._error = e

    def result(self) -> Any:
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value

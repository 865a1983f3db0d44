"""The default LocalCluster's worker processes: forked from a forkserver that imported the
stages' task modules once, with one BLAS / OpenMP thread each and the C library's own malloc
settings; a start method the user gave Dask is kept."""

from __future__ import annotations

import dask
import distributed  # noqa: F401  (its configuration defaults, before any dask.config.set)

from pipelines.execution import (Execution, _start_method, dask_client, preload_task_modules,
                                 start_local_workers)


def test_a_start_method_the_user_configured_is_kept():
    with dask.config.set({"distributed.worker.multiprocessing-method": "fork"}):
        assert _start_method() == "fork"


def test_local_workers_come_from_a_forkserver_with_the_task_modules_imported():
    import multiprocessing.forkserver

    def probe():
        import os
        import sys

        return (os.getppid(), "pipelines.stages.features" in sys.modules,
                os.environ.get("OMP_NUM_THREADS"), os.environ.get("OPENBLAS_NUM_THREADS"))

    preload_task_modules(["pipelines.stages.features"])
    execution = Execution(workers=2)
    start_local_workers(execution, tasks=8)
    with dask_client(execution) as client:
        seen = list(client.run(probe).values())
    server = multiprocessing.forkserver._forkserver._forkserver_pid
    assert len(seen) == 2
    assert all(s == (server, True, "1", "1") for s in seen), seen


def test_local_workers_start_with_the_tasks_compiled_functions_loaded():
    """The forkserver ran the stage modules' warm_up(): a worker's decoder and map kernels are
    loaded before its first task (numba's start, ~0.5 s, is not paid per worker)."""
    def probe():
        import sys

        from features import _pieces_jit
        from womd_curation.wire_walk import walk

        return (len(walk.overloads), len(_pieces_jit.layout.overloads),
                sys.modules["pipelines.worker_warm"].WARMED)

    import multiprocessing.forkserver

    multiprocessing.forkserver._forkserver._stop()  # one started by an earlier test preloaded
    preload_task_modules(["pipelines.stages.curate", "pipelines.stages.features"])  # others
    execution = Execution(workers=2)
    start_local_workers(execution, tasks=8)
    with dask_client(execution) as client:
        seen = list(client.run(probe).values())
    assert seen == [(1, 1, ["pipelines.stages.curate", "pipelines.stages.features"])] * 2


def test_the_forkserver_warms_only_the_modules_it_was_asked_to(monkeypatch):
    """A stage that imports the decoding stages (pca does) does not pay for their warm-up;
    a warm-up that fails is skipped."""
    import pipelines.worker_warm as ww

    assert ww.warm_task_modules([]) == []
    assert ww.warm_task_modules(["pipelines.stages.pca", "no.such.module"]) == []
    monkeypatch.setattr("pipelines.stages.features._warm_extraction", lambda: 1 / 0)
    assert ww.warm_task_modules(["pipelines.stages.curate", "pipelines.stages.features"]) \
        == ["pipelines.stages.curate"]


def test_local_workers_see_the_environment_of_when_the_cluster_starts(monkeypatch):
    """Set after the forkserver started (as credentials often are): the workers still see
    it, as spawned ones would."""
    def probe():
        import os

        return os.environ.get("EV_TEST_LATE_SETTING")

    execution = Execution(workers=2)
    start_local_workers(execution, tasks=8)
    monkeypatch.setenv("EV_TEST_LATE_SETTING", "set late")
    with dask_client(execution) as client:
        assert set(client.run(probe).values()) == {"set late"}

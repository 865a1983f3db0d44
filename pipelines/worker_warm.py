"""Imported last by the forkserver that forks the local Dask workers (see
`pipelines.execution.start_local_workers`): runs `warm_up()` of the task modules the
forkserver preloaded (named in its environment, `EV_WARM_MODULES`), so that every worker
forked from it starts with the tasks' compiled functions loaded (numba's start and on-disk
cache, ~0.5 s that each worker would otherwise pay on its first task). A failure only loses
that head start, and must not stop the forkserver (an exception other than ImportError here
would).

Then it freezes what the imports made out of the cyclic garbage collector (`gc.freeze()`,
before the forks, as Python's documentation advises for a forking server): the workers'
collections skip those objects (their pages stay shared with the server), and the server's
own exit, which a pipe to the `pipelines` command waits for, does not walk them (~1 s)."""

from __future__ import annotations

import gc
import importlib
import os

from pipelines.execution import WARM_ENV  # (that module imports Dask only where it runs it)


def warm_task_modules(names: list[str]) -> list[str]:
    """Run `warm_up()` of each module named that has one; the names of those that ran
    without error."""
    warmed = []
    for name in names:
        try:
            warm = getattr(importlib.import_module(name), "warm_up", None)
            if callable(warm):
                warm()
                warmed.append(name)
        except Exception:  # noqa: BLE001  (the first task reports a real problem)
            continue
    return warmed


# Only in the forkserver (which has WARM_ENV): imported elsewhere (a test), nothing happens.
WARMED: list[str] = []
if WARM_ENV in os.environ:
    WARMED = warm_task_modules([n for n in os.environ[WARM_ENV].split(",") if n])
    gc.freeze()

"""The `pipelines` process: the console script and `python -m pipelines` run :func:`entry`."""

from __future__ import annotations

import gc

from pipelines.cli import main


def entry() -> int:
    """`main()`, then the objects it made frozen out of the cyclic garbage collector, whose
    collections at interpreter exit would walk them all (~200k, from the imports: 0.3-0.6 s
    of a 1.5-2 s 1-shard `run curate`, `benchmarks/bench_cli.py --only-fixed`). atexit
    handlers still run, and every file is closed already; `main()` alone, as the tests call
    it in a process that goes on, freezes nothing."""
    code = main()
    gc.freeze()
    return code

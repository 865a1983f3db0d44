"""Helpers shared by the reliability tests (tests/test_reliability_*.py); not collected.

- :func:`cli`: run the ``pipelines`` command line in-process and capture rc, stdout, stderr.
- :func:`dask_cluster`: a LocalCluster whose address the runs pass with ``--scheduler``, so
  that a test does not pay a cluster start per run (the determinism tests use ``--workers``
  and ``dask scheduler`` processes instead: the paths users take).
- :func:`artifact_content`: what "byte-identical artifact" means here: the fingerprint, the
  counts and the sha256 of every file (the manifest's own ``created`` / ``wall_time_s`` are
  the only fields allowed to differ, and the file digests are checked against the disk).
- :data:`DRIVER`: a ``python -c`` program running the CLI with fault hooks: ``EV_KILL_AT=N``
  SIGKILLs the whole process group just before the N-th durable file operation (``os.fsync``,
  ``os.replace``, ``os.rename``) of the driver, ``EV_COUNT_FILE`` records those operations
  (one line each: name and first argument), and ``EV_HOLD_DIR`` makes the artifact writer
  hold its lock until the file ``EV_HOLD_DIR/go`` exists.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from pipelines.artifacts import ArtifactStore, Manifest
from pipelines.cli import main

REPO = Path(__file__).resolve().parents[1]
PYTHON = sys.executable


@dataclass(frozen=True)
class Result:
    rc: int
    out: str
    err: str

    @property
    def errors(self) -> list[str]:
        """stderr lines that report an error (the CLI's one-line messages)."""
        return [ln for ln in self.err.splitlines()
                if ln.startswith(("pipelines: error:", "pipelines: config error:"))]

    def assert_one_line_error(self, rc: int, *needles: str) -> str:
        """The run failed with exit code rc and exactly one error line holding every needle,
        and no traceback; returns that line."""
        assert self.rc == rc, (self.rc, self.err[-2000:])
        assert "Traceback" not in self.err, self.err[-2000:]
        assert len(self.errors) == 1, self.err[-2000:]
        line = self.errors[0]
        for needle in needles:
            assert needle in line, (needle, line)
        return line


def cli(*argv: str) -> Result:
    """``pipelines ARGV`` in this process."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as e:  # argparse's usage errors
            rc = e.code if isinstance(e.code, int) else 1
    return Result(rc, out.getvalue(), err.getvalue())


def run_stage(stage: str, art: Path, *args: str) -> Result:
    return cli("run", stage, "--artifacts", art, "--no-progress", *args)


@contextlib.contextmanager
def dask_cluster(workers: int = 1) -> Iterator[str]:
    """A LocalCluster of `workers` single-threaded processes; yields its address."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=logging.CRITICAL) as cluster:
        yield cluster.scheduler_address


@contextlib.contextmanager
def dask_processes(workers: int, tmp: Path) -> Iterator[str]:
    """A `dask scheduler` and `workers` `dask worker` processes on 127.0.0.1."""
    bindir = Path(PYTHON).parent
    sched_file = tmp / "scheduler.json"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    procs = [subprocess.Popen([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--no-dashboard", "--scheduler-file",
                               str(sched_file)], **quiet)]
    try:
        deadline = time.monotonic() + 60
        while not (sched_file.exists() and sched_file.stat().st_size):
            assert time.monotonic() < deadline, "dask scheduler did not start"
            time.sleep(0.05)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(workers):
            procs.append(subprocess.Popen(
                [str(bindir / "dask"), "worker", address, "--nworkers", "1", "--nthreads", "1",
                 "--no-dashboard", "--host", "127.0.0.1"], **quiet))
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(workers, timeout=60)
        yield address
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def store(art: Path) -> ArtifactStore:
    return ArtifactStore(art)


def only(art: Path, stage: str) -> Manifest:
    """The one committed artifact of `stage` in the store at `art`."""
    ms = store(art).list_stage(stage)
    assert len(ms) == 1, [m.ref for m in ms]
    return ms[0]


def artifact_content(art: Path, stage: str) -> tuple[str, dict, dict]:
    """(fingerprint, counts, files table) of the one committed `stage` artifact, after
    checking its files against the table."""
    m = only(art, stage)
    assert store(art).verify(m.stage, m.fingerprint) == []
    return m.fingerprint, m.counts, m.files


def chain_content(art: Path, stages: tuple[str, ...]) -> dict[str, tuple[str, dict, dict]]:
    return {s: artifact_content(art, s) for s in stages}


def leftovers(art: Path) -> list[str]:
    """Staging directories and temporary files left in a store (lock files are expected)."""
    return sorted(str(p.relative_to(art)) for p in art.rglob("*")
                  if ".partial" in p.name or ".tmp." in p.name or ".trash-" in p.name)


def committed_partials(art: Path, stage: str) -> list[str]:
    """Names of the committed partial results of the (one) staging directory of `stage`."""
    return sorted(p.name for p in (art / stage).glob(".*.partial/parts/[!.]*"))


def assert_store_consistent(art: Path) -> None:
    """Every final-looking directory in the store is a complete, verified artifact, and `ls`
    lists exactly those."""
    st = store(art)
    problems = st.verify_all()
    assert all(not v for v in problems.values()), problems
    listed = cli("ls", "--artifacts", art)
    assert listed.rc == 0, listed.err
    refs = sorted(ln.split()[0] for ln in listed.out.splitlines() if "@" in ln.split()[0])
    assert refs == sorted(problems), (refs, sorted(problems))


DRIVER = r"""
import os, signal, sys
kill_at = int(os.environ.get("EV_KILL_AT", "0"))
count_file = os.environ.get("EV_COUNT_FILE")
hold_dir = os.environ.get("EV_HOLD_DIR")
events = []

def hook(name, fn):
    def wrapped(*args, **kwargs):
        events.append(f"{name} {args[0] if args else ''}")
        if len(events) == kill_at:
            os.killpg(0, signal.SIGKILL)
        return fn(*args, **kwargs)
    return wrapped

for name in ("fsync", "replace", "rename"):
    setattr(os, name, hook(name, getattr(os, name)))
if count_file:
    import atexit
    atexit.register(lambda: open(count_file, "w").write("\n".join(events) + "\n"))
if hold_dir:
    import time
    from pipelines.artifacts import ArtifactWriter
    enter = ArtifactWriter.__enter__

    def held(self):
        out = enter(self)
        open(os.path.join(hold_dir, "locked"), "w").close()
        while not os.path.exists(os.path.join(hold_dir, "go")):
            time.sleep(0.01)
        return out

    ArtifactWriter.__enter__ = held
from pipelines.cli import main
sys.exit(main(sys.argv[1:]))
"""


def driver(argv: list[str], *, env: dict[str, str] | None = None, stdout=None,
           stderr=None) -> subprocess.Popen:
    """Start ``pipelines ARGV`` under :data:`DRIVER` in a new session (its own group)."""
    return subprocess.Popen([PYTHON, "-c", DRIVER, *map(str, argv)], cwd=REPO,
                            env=os.environ | {"PYTHONHASHSEED": "0"} | (env or {}),
                            start_new_session=True, stdout=stdout or subprocess.DEVNULL,
                            stderr=stderr or subprocess.DEVNULL)

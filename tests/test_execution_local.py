"""`pipelines.execution` without a cluster: which runs stay in this process, and that they keep
a cluster run's semantics (resume from done keys, commit as results come, the first error
raises with earlier commits kept); `Assembly` consumes results in key order beside the tasks."""

from __future__ import annotations

import threading

import pytest

from pipelines.execution import Assembly, Execution, run_tasks, runs_in_process


def test_which_runs_stay_in_process():
    assert runs_in_process(Execution(workers=1), 8)
    assert runs_in_process(Execution(workers=4), 1)
    assert not runs_in_process(Execution(workers=2), 2)
    assert not runs_in_process(Execution(workers=1, scheduler="tcp://h:1"), 8)


def _square(item: int, offset: int) -> int:
    if item < 0:
        raise ValueError(f"bad item {item}")
    return item * item + offset


def test_in_process_run_resumes_and_commits_each_result():
    committed = {}
    ran = run_tasks("t", _square, [1, 2, 3], ["a", "b", "c"], lambda k: k == "b",
                    lambda k, r: committed.setdefault(k, r) and 1, Execution(workers=1),
                    offset=10)
    assert ran == 2 and committed == {"a": 11, "c": 19}


def test_in_process_run_stops_at_the_first_error_keeping_earlier_commits():
    committed = {}
    with pytest.raises(ValueError, match="bad item -1"):
        run_tasks("t", _square, [2, -1, 3], ["a", "b", "c"], lambda k: False,
                  lambda k, r: committed.setdefault(k, r) and 1, Execution(workers=1),
                  offset=0)
    assert committed == {"a": 4}


def test_assembly_consumes_in_key_order_whatever_the_commit_order():
    keys = ["k0", "k1", "k2"]
    seen = []

    def consume(wait):
        for k in keys:
            wait(k)
            seen.append(k)
        return len(seen)

    with Assembly(consume, lambda k: k == "k0") as a:  # k0 was committed by an earlier run
        a.committed("k2")
        assert seen in (["k0"], [])
        a.committed("k1")
    assert a.result() == 3 and seen == keys


def test_assembly_stops_when_the_tasks_fail_and_reraises_its_own_error():
    with pytest.raises(RuntimeError, match="task failed"):
        with Assembly(lambda wait: wait("never"), lambda k: False) as a:
            raise RuntimeError("task failed")
    assert not any(t.name == "assembly" and t.is_alive() for t in threading.enumerate())

    def broken(wait):
        wait("k")
        raise OSError("disk full")

    with Assembly(broken, lambda k: False) as b:
        b.committed("k")
    with pytest.raises(OSError, match="disk full"):
        b.result()

"""A background thread that assembles the next training batches while the current one trains.

Batch assembly (gathering rows, decompressing streamed map chunks, building tensors, pinning
them) is numpy / Blosc / torch work that mostly releases the GIL, so one thread overlaps it
with the forward and backward pass. Batches are made in step order, `depth` ahead; an
exception in the thread is raised in the consumer at the step it happened.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any, Generic, TypeVar

T = TypeVar("T")
_DONE = object()


class Prefetcher(Generic[T]):
    """make(step) for step in [start, stop), `depth` ahead, in one daemon thread.

    Use as a context manager (the thread stops on exit) and call get(step) in order.
    depth 0 makes each batch in the caller's thread (no thread).
    """

    def __init__(self, make: Callable[[int], T], start: int, stop: int, depth: int = 2
                 ) -> None:
        self.make, self.start, self.stop, self.depth = make, start, stop, depth
        self.next = start
        self._queue: queue.Queue[tuple[int, Any]] = queue.Queue(maxsize=max(depth, 1))
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> Prefetcher[T]:
        if self.depth > 0:
            self._thread = threading.Thread(target=self._work, name="batch-prefetch",
                                            daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._halt.set()
        if self._thread is not None:
            while self._thread.is_alive():        # unblock a put() waiting for room
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    pass
                self._thread.join(timeout=0.05)

    def _work(self) -> None:
        for step in range(self.start, self.stop):
            if self._halt.is_set():
                return
            try:
                item: Any = self.make(step)
            except BaseException as e:  # handed to the consumer, raised there
                self._put((step, e))
                return
            if not self._put((step, item)):
                return

    def _put(self, item: tuple[int, Any]) -> bool:
        while not self._halt.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def get(self, step: int) -> T:
        """The batch of `step` (the next one in order)."""
        if step != self.next:
            raise ValueError(f"prefetch: asked for step {step}, the next one is {self.next}")
        self.next += 1
        if self._thread is None:
            return self.make(step)
        got, item = self._queue.get()
        if isinstance(item, BaseException):
            raise item
        assert got == step, (got, step)
        return item

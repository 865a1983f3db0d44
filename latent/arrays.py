"""Shapes, validation and chunking of future-trajectory arrays.

Every function of this package takes plain numpy arrays:

- ``future``: ``(num_samples, 80, 2)`` waypoints in metres (ego frame, x forward, y left),
  any float dtype; converted to float64 before any arithmetic.
- ``future_valid``: ``(num_samples, 80)`` bool, ``None`` meaning "all valid".

A *chunk* is one ``(future, future_valid)`` pair; streamed fits consume an iterable of chunks.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np

FUTURE_STEPS = 80
"""Waypoints of the future (8 s at 10 Hz)."""
FUTURE_DIM = 2 * FUTURE_STEPS
"""Length of one flattened future, ``(x0, y0, x1, y1, ...)``."""

Chunk = tuple[np.ndarray, "np.ndarray | None"]
"""``(future (n, 80, 2), future_valid (n, 80) | None)``."""


def check_future(future: np.ndarray, future_valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Validate one chunk and return it as ``(float64 (n, 80, 2), bool (n, 80))``.

    Raises:
        ValueError: wrong shapes, or a valid waypoint that is not finite.
    """
    future = np.asarray(future)
    if future.ndim != 3 or future.shape[1:] != (FUTURE_STEPS, 2):
        raise ValueError(f"future must have shape (n, {FUTURE_STEPS}, 2), got {future.shape}")
    future = future.astype(np.float64, copy=False)
    if future_valid is None:
        valid = np.ones(future.shape[:2], dtype=bool)
    else:
        valid = np.asarray(future_valid)
        if valid.shape != future.shape[:2]:
            raise ValueError(f"future_valid must have shape {future.shape[:2]}, got {valid.shape}")
        valid = valid.astype(bool, copy=False)
    if (valid & ~np.isfinite(future).all(axis=-1)).any():
        raise ValueError("future has non-finite values at valid waypoints")
    return future, valid


def complete_rows(future_valid: np.ndarray) -> np.ndarray:
    """``(n,)`` bool: the samples whose 80 waypoints are all valid."""
    return np.asarray(future_valid, dtype=bool).all(axis=1)


def flatten(future: np.ndarray) -> np.ndarray:
    """``(..., 80, 2) -> (..., 160)``, interleaved ``(x0, y0, x1, y1, ...)`` (a view if possible)."""
    if future.shape[-2:] != (FUTURE_STEPS, 2):
        raise ValueError(f"expected trailing shape ({FUTURE_STEPS}, 2), got {future.shape}")
    return future.reshape(*future.shape[:-2], FUTURE_DIM)


def unflatten(flat: np.ndarray) -> np.ndarray:
    """``(..., 160) -> (..., 80, 2)``."""
    if flat.shape[-1] != FUTURE_DIM:
        raise ValueError(f"expected trailing size {FUTURE_DIM}, got {flat.shape}")
    return flat.reshape(*flat.shape[:-1], FUTURE_STEPS, 2)


def iter_chunks(
    future: np.ndarray, future_valid: np.ndarray | None = None, chunk_size: int = 65536
) -> Iterator[Chunk]:
    """Split arrays that fit in memory into chunks (views) along the sample axis."""
    if chunk_size < 1:
        raise ValueError("chunk_size must be >= 1")
    n = len(future)
    for start in range(0, n, chunk_size):
        stop = min(start + chunk_size, n)
        yield future[start:stop], None if future_valid is None else future_valid[start:stop]


def as_chunks(data: Iterable[Chunk] | tuple[np.ndarray, np.ndarray | None] | np.ndarray) -> Iterable[Chunk]:
    """Accept a chunk iterable, one ``(future, valid)`` pair or a bare ``future`` array."""
    if isinstance(data, np.ndarray):
        return [(data, None)]
    if isinstance(data, tuple) and len(data) == 2 and isinstance(data[0], np.ndarray):
        return [data]
    return data


def readonly_float64(a: np.ndarray) -> np.ndarray:
    """A float64 copy that cannot be written to (for the fields of frozen fitted parameters)."""
    a = np.array(a, dtype=np.float64, copy=True)
    a.flags.writeable = False
    return a

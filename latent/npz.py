"""Byte-reproducible ``.npz`` files of plain numeric arrays, read back without pickle.

``numpy.savez`` stamps each zip member with the current time, so two saves of the same arrays
differ. Here members are written in sorted name order with a fixed timestamp (1980-01-01),
uncompressed (the arrays are small), in the standard ``.npy`` format: ``numpy.load(path,
allow_pickle=False)`` reads them. Object arrays are refused.
"""

from __future__ import annotations

import io
import os
import zipfile
from pathlib import Path

import numpy as np

_EPOCH = (1980, 1, 1, 0, 0, 0)


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> Path:
    """Write ``arrays`` (name -> numeric array) to ``path``; returns the path."""
    path = Path(path)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            a = np.asarray(arrays[name])
            if a.dtype.hasobject:
                raise TypeError(f"array {name!r} has an object dtype; only plain arrays are stored")
            buf = io.BytesIO()
            np.lib.format.write_array(buf, a, allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_EPOCH)
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())
    return path


def load_npz(path: str | os.PathLike, required: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read every array of ``path`` (no pickle); ``required`` names must be present."""
    with np.load(Path(path), allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    missing = [k for k in required if k not in out]
    if missing:
        raise ValueError(f"{path}: missing arrays {missing}")
    return out

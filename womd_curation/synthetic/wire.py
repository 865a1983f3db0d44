"""Protobuf wire format written with numpy: varints, length-delimited fields, and
repeated MapPoint / ObjectState messages in bulk (fixed 29 / 61-byte layouts)."""

from __future__ import annotations

import functools
import struct

import numpy as np

@functools.lru_cache(maxsize=65536)
def varint(n: int) -> bytes:
    out = bytearray()
    n &= (1 << 64) - 1
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def len_field(tag: int, payload: bytes) -> bytes:
    return bytes((tag,)) + varint(len(payload)) + payload


POINT = np.dtype([("tag", "u1"), ("len", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"),
                   ("y", "<f8"), ("tz", "u1"), ("z", "<f8")])
_STATE = np.dtype([("tag", "u1"), ("len", "u1"), ("t2", "u1"), ("cx", "<f8"), ("t3", "u1"),
                   ("cy", "<f8"), ("t4", "u1"), ("cz", "<f8"), ("t5", "u1"), ("ln", "<f4"),
                   ("t6", "u1"), ("wd", "<f4"), ("t7", "u1"), ("ht", "<f4"), ("t8", "u1"),
                   ("hd", "<f4"), ("t9", "u1"), ("vx", "<f4"), ("t10", "u1"), ("vy", "<f4"),
                   ("t11", "u1"), ("valid", "u1")])
_INVALID = np.frombuffer(b"\x1a\x0b\x21" + struct.pack("<d", -1.0) + b"\x58\x00", dtype=np.uint8)


def points(tags: np.ndarray, xyz: np.ndarray) -> bytes:
    """Repeated MapPoint fields (29 bytes each): per-point field tag, then x, y, z."""
    a = np.empty(len(xyz), dtype=POINT)
    a["tag"], a["len"], a["tx"], a["ty"], a["tz"] = tags, 27, 0x09, 0x11, 0x19
    a["x"], a["y"], a["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return a.tobytes()


def track_states(cols: dict[str, np.ndarray], valid: np.ndarray) -> tuple[bytes, np.ndarray]:
    """All tracks' repeated ObjectState fields, concatenated; and byte offsets per track (N+1)."""
    n = valid.size
    a = np.empty(n, dtype=_STATE)
    a["tag"], a["len"] = 0x1A, 59
    for t, name in zip(range(2, 12), ("cx", "cy", "cz", "ln", "wd", "ht", "hd", "vx", "vy", "valid")):
        a[f"t{t}"] = (t << 3) | (1 if t <= 4 else 5 if t <= 10 else 0)
        if name != "valid":
            a[name] = cols[name].reshape(-1)
    a["valid"] = 1
    flat_valid = valid.reshape(-1)
    buf = a.tobytes()
    edges = np.flatnonzero(np.diff(flat_valid.astype(np.int8))) + 1  # runs of equal validity
    bounds = np.concatenate(([0], edges, [n])).tolist()
    inv = _INVALID.tobytes()
    size = _STATE.itemsize
    parts = []
    for r0, r1, ok in zip(bounds[:-1], bounds[1:], flat_valid[bounds[:-1]].tolist()):
        parts.append(buf[r0 * size:r1 * size] if ok else inv * (r1 - r0))
    row_len = np.where(flat_valid, size, len(inv))
    per_track = row_len.reshape(valid.shape).sum(axis=1)
    return b"".join(parts), np.concatenate(([0], np.cumsum(per_track)))



"""Compiled primitives of the wire walk (`womd_curation.wire_walk`): varints, keys,
little-endian fixed-width values, length-delimited bounds, closed enums, packed runs, and
the learned layouts of fixed-size messages. All are inlined into the walk.

Numba's on-disk cache of `walk` is keyed on wire_walk.py alone: after editing only this
module, delete womd_curation/__pycache__/wire_walk.*.nb[ic] (or touch wire_walk.py)."""

from __future__ import annotations

import numpy as np
from numba import njit

_MAX_FIELD = (1 << 29) - 1


@njit(cache=True, inline="always")
def _varint(buf, pos, end):
    """(value, position after it); position -1 past `end` or beyond 10 bytes. The value is
    the varint's low 64 bits as int64 (two's complement, as protobuf reads them)."""
    if pos >= end:
        return 0, -1
    b = np.int64(buf[np.uint64(pos)])  # unsigned index: no wraparound branch
    if b < 0x80:  # the common case first: LLVM keeps this path short
        return b, pos + 1
    result = b & 0x7F
    shift = 7
    pos += 1
    while pos < end:
        b = np.int64(buf[np.uint64(pos)])
        pos += 1
        if shift < 64:
            result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift >= 70:
            return result, -1
    return result, -1


@njit(cache=True, inline="always")
def _key(buf, pos, end):
    """(field number, wire type, position after the key); position -1 when invalid."""
    key, pos = _varint(buf, pos, end)
    num = key >> 3
    if pos < 0 or num < 1 or num > _MAX_FIELD:
        return 0, 0, -1
    return num, key & 7, pos


@njit(cache=True, inline="always")
def _i64(buf, p):
    # An unsigned index: numba then emits no negative-index wraparound, and LLVM merges the
    # eight byte loads into one (about 8x faster than the signed form on this machine).
    q = np.uint64(p)
    return (np.int64(buf[q]) | (np.int64(buf[q + np.uint64(1)]) << 8)
            | (np.int64(buf[q + np.uint64(2)]) << 16) | (np.int64(buf[q + np.uint64(3)]) << 24)
            | (np.int64(buf[q + np.uint64(4)]) << 32) | (np.int64(buf[q + np.uint64(5)]) << 40)
            | (np.int64(buf[q + np.uint64(6)]) << 48) | (np.int64(buf[q + np.uint64(7)]) << 56))


@njit(cache=True, inline="always")
def _u32(buf, p):
    q = np.uint64(p)
    return np.uint32(np.int64(buf[q]) | (np.int64(buf[q + np.uint64(1)]) << 8)
                     | (np.int64(buf[q + np.uint64(2)]) << 16)
                     | (np.int64(buf[q + np.uint64(3)]) << 24))


@njit(cache=True, inline="always")
def _sub(buf, pos, end):
    """(start, stop) of a length-delimited value at pos; stop -1 when it does not fit."""
    n, pos = _varint(buf, pos, end)
    if pos < 0 or n < 0 or n > end - pos:
        return 0, -1
    return pos, pos + n


@njit(cache=True, inline="always")
def _enum(v, largest):
    """A closed proto2 enum's value, -1 outside 0..largest (declined: protobuf would move it
    to the unknown fields)."""
    e = np.int64(np.int32(v))
    return e if 0 <= e <= largest else -1


@njit(cache=True, inline="always")
def _kind_of(num):
    """MapFeature field number -> FeatureKind code of its feature_data member (0: none)."""
    if 3 <= num <= 5:
        return num - 2
    if 7 <= num <= 10:
        return num - 3
    return 0



@njit(cache=True, inline="always")
def _packed(buf, start, stop, fill, out, k, int32):
    """A packed run of varint scalars appended at out[k]; returns (ok, new k)."""
    pos = start
    while pos < stop:
        v, pos = _varint(buf, pos, stop)
        if pos < 0:
            return False, k
        if fill:
            out[k] = np.int64(np.int32(v)) if int32 else v
        k += 1
    return True, k


# Learned layouts of the fixed-size messages (ObjectState, MapPoint, a lane state's stop
# point): per message, _SLOTS layouts of [length, fields, (offset, tag) x fields].
_SLOTS, _MAX_FIELDS = 4, 16


@njit(cache=True, inline="always")
def _match(lay, t, buf, start, length):
    """The slot of a learned layout of message type t that the message at buf[start:start +
    length] has (every tag byte where the layout has it, one-byte varints), or -1."""
    for s in range(_SLOTS):
        n = lay[t, s, 1]
        if lay[t, s, 0] != length or n == 0:
            continue
        for j in range(n):
            off = np.uint64(start + lay[t, s, 2 + 2 * j])
            tag = lay[t, s, 3 + 2 * j]
            if buf[off] != tag or ((tag & 7) == 0 and buf[off + np.uint64(1)] >= 0x80):
                break
        else:
            return s
    return -1


@njit(cache=True, inline="always")
def _fill(lay, t, slot, buf, start, row, st64, st32, st8, pts, sigp):
    """Write the fields of the message at buf[start:] by its learned layout `slot` of type t
    (0 ObjectState, 1 MapPoint, 2 a lane state's stop point) into output row `row`."""
    for j in range(lay[t, slot, 1]):
        p = start + lay[t, slot, 2 + 2 * j] + 1
        tag = lay[t, slot, 3 + 2 * j]
        f, w = tag >> 3, tag & 7
        if t == 0:
            if w == 1 and 2 <= f <= 4:
                st64[f - 2, row] = _i64(buf, p)
            elif w == 5 and 5 <= f <= 10:
                st32[f - 5, row] = _u32(buf, p)
            elif w == 0 and f == 11:
                st8[row] = 1 if buf[p] != 0 else 0
        elif w == 1 and f <= 3:
            if t == 1:
                pts[row, f - 1] = _i64(buf, p)
            else:
                sigp[row, f - 1] = _i64(buf, p)


@njit(cache=True, inline="always")
def _zero_state(st64, st32, st8, row):
    """A new ObjectState row: every field at its default until read."""
    for j in range(3):
        st64[j, row] = 0
    for j in range(6):
        st32[j, row] = 0
    st8[row] = 0

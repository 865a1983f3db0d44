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
# point): per message type, _SLOTS layouts of [length, fields, simple, (offset, key bytes,
# key length, value length) x fields]. Any key (up to 5 bytes) and any value (varints of any
# length, length-delimited unknown fields) is learnable: a message matches a layout when it
# has its length, its key bytes where the layout has them and values of the same lengths
# there, so its fields tile it exactly as the learned one's did. `simple` layouts (one-byte
# keys, fixed-width or one-byte varint values: what writers usually produce) are checked by
# their first key byte alone. A zero layout matches the empty message.
_SLOTS, _MAX_FIELDS = 4, 24  # ObjectState has 10 fields; room for unknown ones around them
_LAYOUT = 3 + 4 * _MAX_FIELDS


@njit(cache=True, inline="always")
def _learn(cur, buf, key_at, pos, learn_start):
    """Add the field whose key spans buf[key_at:pos] to the layout being learned (closing the
    previous field's value length); False when the message is not learnable."""
    n = cur[1]
    kl = pos - key_at
    if n >= _MAX_FIELDS or kl > 5:
        return False
    if n:
        cur[2 + 4 * n] = key_at - learn_start - cur[4 * n - 1] - cur[4 * n + 1]
    kbytes = np.int64(0)
    for i in range(kl):
        kbytes |= np.int64(buf[key_at + i]) << (8 * i)
    cur[3 + 4 * n], cur[4 + 4 * n], cur[5 + 4 * n] = key_at - learn_start, kbytes, kl
    cur[1] = n + 1
    return True


@njit(cache=True, inline="always")
def _close_layout(cur, length):
    """Finish the layout being learned: the message's length, the last value's length, and
    whether it is simple."""
    n = cur[1]
    cur[0] = length
    cur[2 + 4 * n] = length - cur[4 * n - 1] - cur[4 * n + 1]
    simple = 1
    for j in range(n):
        w, kl, vl = cur[4 + 4 * j] & 7, cur[5 + 4 * j], cur[6 + 4 * j]
        if kl != 1 or w == 2 or (w == 0 and vl != 1):
            simple = 0
    cur[2] = simple


@njit(cache=True, inline="always")
def _match(lay, t, buf, start, length):
    """The slot of a learned layout of message type t that the message at buf[start:start +
    length] has, or -1."""
    for s in range(_SLOTS):
        if lay[t, s, 0] != length:
            continue
        good = True
        if lay[t, s, 2]:
            for j in range(lay[t, s, 1]):
                off = np.uint64(start + lay[t, s, 3 + 4 * j])
                tag = lay[t, s, 4 + 4 * j]
                if buf[off] != tag or ((tag & 7) == 0 and buf[off + np.uint64(1)] >= 0x80):
                    good = False
                    break
        else:
            for j in range(lay[t, s, 1]):
                if not _field_matches(buf, start + lay[t, s, 3 + 4 * j], lay[t, s, 4 + 4 * j],
                                      lay[t, s, 5 + 4 * j], lay[t, s, 6 + 4 * j]):
                    good = False
                    break
        if good:
            return s
    return -1


@njit(cache=True, inline="always")
def _field_matches(buf, off, kbytes, kl, vl):
    """The field at buf[off] has these key bytes and a value of vl bytes."""
    for i in range(kl):
        if buf[off + i] != ((kbytes >> (8 * i)) & 0xFF):
            return False
    w, v0 = kbytes & 7, off + kl
    if w == 0:  # a varint of the same length: its continuation bits
        for i in range(vl - 1):
            if buf[v0 + i] < 0x80:
                return False
        return buf[v0 + vl - 1] < 0x80
    if w == 2:  # a length-delimited value of the same length
        ln, p2 = _varint(buf, v0, v0 + vl)
        return p2 >= 0 and p2 - v0 + ln == vl
    return True


@njit(cache=True, inline="always")
def _fill(lay, t, slot, buf, start, row, st64, st32, st8, pts, sigp):
    """Write the fields of the message at buf[start:] by its learned layout `slot` of type t
    (0 ObjectState, 1 MapPoint, 2 a lane state's stop point) into output row `row`. The
    fields read have one-byte keys (numbers < 16); longer keys are unknown fields."""
    for j in range(lay[t, slot, 1]):
        if lay[t, slot, 5 + 4 * j] != 1:
            continue
        p = start + lay[t, slot, 3 + 4 * j] + 1
        tag = lay[t, slot, 4 + 4 * j]
        f, w = tag >> 3, tag & 7
        if t == 0:
            if w == 1 and 2 <= f <= 4:
                st64[f - 2, row] = _i64(buf, p)
            elif w == 5 and 5 <= f <= 10:
                st32[f - 5, row] = _u32(buf, p)
            elif w == 0 and f == 11:
                v, _ = _varint(buf, p, p + lay[t, slot, 6 + 4 * j])
                st8[row] = 1 if v != 0 else 0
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


@njit(cache=True, inline="always")
def _canonical_point(buf, start, length):
    """The MapPoint at buf[start:] is x, y, z in field order, nothing else (as WOMD's writer
    lays them out): read without a layout lookup."""
    q = np.uint64(start)
    return (length == 27 and buf[q] == 0x09 and buf[q + np.uint64(9)] == 0x11
            and buf[q + np.uint64(18)] == 0x19)


@njit(cache=True, inline="always")
def _canonical_state(buf, start, length):
    """The ObjectState at buf[start:] is its ten fields in field order with a one-byte
    `valid` (as WOMD's writer lays them out): read without a layout lookup."""
    if length != 59:
        return False
    q = np.uint64(start)
    for j in range(3):  # center_x, center_y, center_z: doubles
        if buf[q + np.uint64(9 * j)] != 0x11 + 8 * j:
            return False
    for j in range(6):  # length .. velocity_y: floats
        if buf[q + np.uint64(27 + 5 * j)] != 0x2D + 8 * j:
            return False
    return buf[q + np.uint64(57)] == 0x58 and buf[q + np.uint64(58)] < 0x80


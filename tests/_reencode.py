"""Re-encode a serialised protobuf message the way other writers lay it out (a test helper).

Every variation keeps the message's value (protobuf parses it to the same message): field order
reversed (descending field numbers, as one public real-scenario writer does), fields equal to
their default dropped, unknown fields added, repeated scalars packed or unpacked. Message
structure comes from the descriptor, so the helper knows which fields to recurse into.
"""

from __future__ import annotations

import struct

from google.protobuf.descriptor import FieldDescriptor as FD

_FIXED64 = (FD.TYPE_DOUBLE, FD.TYPE_FIXED64, FD.TYPE_SFIXED64)
_FIXED32 = (FD.TYPE_FLOAT, FD.TYPE_FIXED32, FD.TYPE_SFIXED32)
_VARINT = (FD.TYPE_INT32, FD.TYPE_INT64, FD.TYPE_UINT32, FD.TYPE_UINT64, FD.TYPE_BOOL,
           FD.TYPE_ENUM, FD.TYPE_SINT32, FD.TYPE_SINT64)
# Unknown fields added to every message: a varint, a fixed64, a length-delimited, a fixed32.
UNKNOWN = (b"\xb8\x3e\x96\x01" + b"\xc1\x3e" + bytes(range(8)) + b"\xca\x3e\x03xyz"
           + b"\xd5\x3e" + bytes(4))


def varint(v: int) -> bytes:
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _read_varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7


def parse(buf: bytes) -> list[tuple[int, int, bytes | int]]:
    """(number, wire type, value) per field: the int for varints, the payload bytes else."""
    out, pos = [], 0
    while pos < len(buf):
        key, pos = _read_varint(buf, pos)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, pos = _read_varint(buf, pos)
        elif wire == 1:
            v, pos = buf[pos:pos + 8], pos + 8
        elif wire == 5:
            v, pos = buf[pos:pos + 4], pos + 4
        elif wire == 2:
            n, pos = _read_varint(buf, pos)
            v, pos = buf[pos:pos + n], pos + n
        else:
            raise ValueError(f"wire type {wire}")
        out.append((num, wire, v))
    return out


def _emit(num: int, wire: int, v) -> bytes:
    key = varint(num << 3 | wire)
    if wire == 0:
        return key + varint(v)
    if wire == 2:
        return key + varint(len(v)) + v
    return key + v


def _is_default(fd, wire: int, v) -> bool:
    if wire == 0:
        return v == 0
    if wire in (1, 5):
        return not any(v)  # +0.0 / 0
    return fd.type in (FD.TYPE_STRING, FD.TYPE_BYTES) and not v


def _scalars(fd, wire: int, v) -> list[tuple[int, bytes | int]]:
    """The elements of one occurrence of a repeated scalar (packed or not) as (wire, value)."""
    if wire != 2:
        return [(wire, v)]
    if fd.type in _FIXED64:
        return [(1, v[i:i + 8]) for i in range(0, len(v), 8)]
    if fd.type in _FIXED32:
        return [(5, v[i:i + 4]) for i in range(0, len(v), 4)]
    out, pos = [], 0
    while pos < len(v):
        x, pos = _read_varint(v, pos)
        out.append((0, x))
    return out


def reencode(buf: bytes, desc, *, reverse: bool = False, drop_defaults: bool = False,
             unknown: bool = False, packed: bool | None = None) -> bytes:
    """buf (a message of type `desc`) laid out anew; packed None keeps each repeated scalar's
    encoding, True packs all its occurrences into one field, False writes one per element."""
    fields = []
    repeated: dict[int, list] = {}
    for num, wire, v in parse(buf):
        fd = desc.fields_by_number.get(num)
        if fd is None:
            fields.append((num, _emit(num, wire, v)))
            continue
        if fd.type == FD.TYPE_MESSAGE:
            sub = reencode(v, fd.message_type, reverse=reverse, drop_defaults=drop_defaults,
                           unknown=unknown, packed=packed)
            fields.append((num, _emit(num, 2, sub)))
        elif fd.is_repeated and packed is not None:
            if num not in repeated:
                repeated[num] = []
                fields.append((num, num))  # placeholder where the field first occurs
            repeated[num].extend(_scalars(fd, wire, v))
        elif drop_defaults and not fd.is_repeated and _is_default(fd, wire, v):
            continue
        else:
            fields.append((num, _emit(num, wire, v)))
    out = []
    for num, item in fields:
        if isinstance(item, int):  # a repeated scalar, re-packed or unpacked
            elems = repeated[num]
            if packed and elems:
                body = b"".join(varint(x) if w == 0 else x for w, x in elems)
                item = _emit(num, 2, body)
            else:
                item = b"".join(_emit(num, w, x) for w, x in elems)
        out.append((num, item))
    if reverse:
        out.sort(key=lambda f: -f[0])  # stable: repeated fields keep their order
    body = b"".join(item for _, item in out)
    return UNKNOWN + body + UNKNOWN if unknown else body


def tf_example(features: dict[str, list]) -> bytes:
    """A tf.Example (Features map<string, Feature>): str values -> bytes_list, floats ->
    float_list, ints -> int64_list."""
    entries = b""
    for key, values in features.items():
        if all(isinstance(v, str) for v in values):
            kind = _emit(1, 2, b"".join(_emit(1, 2, v.encode()) for v in values))
        elif all(isinstance(v, int) for v in values):
            kind = _emit(3, 2, _emit(1, 2, b"".join(varint(v) for v in values)))
        else:
            kind = _emit(2, 2, _emit(1, 2, struct.pack(f"<{len(values)}f", *values)))
        entries += _emit(1, 2, _emit(1, 2, key.encode()) + _emit(2, 2, kind))
    return _emit(1, 2, entries)

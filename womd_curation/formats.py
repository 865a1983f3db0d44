"""Recognising records that are not Scenarios but another known format, to say so.

WOMD ships the same data as tf.Example shards (`uncompressed/tf_example/...`: a
`tensorflow.Example` per scenario, a map of named features such as "state/x",
"roadgraph_samples/xyz", "scenario/id"). Parsed as a Scenario, such a record fails with
protobuf's "Wire format was corrupt"; `other_format(data)` tells the user what it is instead.
"""

from __future__ import annotations

# Key prefixes of WOMD's tf.Example features.
_WOMD_PREFIXES = ("state/", "roadgraph_samples/", "scenario/", "traffic_light_state/",
                  "sdc/", "interaction/")
_ENTRIES_CHECKED = 8


def _varint(buf: bytes, pos: int, end: int) -> tuple[int, int]:
    result = shift = 0
    while pos < end and shift < 70:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
    raise ValueError("bad varint")


def _fields(buf: bytes, pos: int, end: int):
    """(field number, start, stop) of the length-delimited fields of buf[pos:end]; ValueError
    for any other wire type or an overrun (a tf.Example has only length-delimited fields
    down to its entries' values)."""
    while pos < end:
        key, pos = _varint(buf, pos, end)
        if key & 7 != 2:
            raise ValueError("not length-delimited")
        n, pos = _varint(buf, pos, end)
        if pos + n > end:
            raise ValueError("overrun")
        yield key >> 3, pos, pos + n
        pos += n


def _example_keys(data: bytes) -> list[str]:
    """Feature names of the first entries of a tf.Example; ValueError when it is not one."""
    keys: list[str] = []
    for num, start, stop in _fields(data, 0, len(data)):  # Example.features (1)
        if num != 1:
            raise ValueError("not Example.features")
        for num, e_start, e_stop in _fields(data, start, stop):  # Features.feature map (1)
            if num != 1:
                raise ValueError("not a Features map entry")
            key, kinds = None, []
            for n, s, t in _fields(data, e_start, e_stop):  # entry: key (1), value (2)
                if n == 1:
                    key = data[s:t].decode("utf-8")
                elif n == 2:  # Feature: bytes_list (1), float_list (2), int64_list (3)
                    kinds = [k for k, _, _ in _fields(data, s, t)]
                    if not kinds or any(k not in (1, 2, 3) for k in kinds):
                        raise ValueError("not a Feature")
                else:
                    raise ValueError("not a map entry")
            if key is None or not kinds:
                raise ValueError("incomplete map entry")
            keys.append(key)
            if len(keys) >= _ENTRIES_CHECKED:
                return keys
    if not keys:
        raise ValueError("no features")
    return keys


def other_format(data: bytes) -> str | None:
    """A one-line cause naming the record's format when it is a known non-Scenario one
    (a tf.Example, WOMD's or another), else None."""
    try:
        keys = _example_keys(data)
    except (ValueError, UnicodeDecodeError, IndexError):
        return None
    womd = [k for k in keys if k.startswith(_WOMD_PREFIXES)]
    if womd:
        return (f"a tf.Example record (WOMD's tf_example format, features such as "
                f"{womd[0]!r}), not a Scenario protobuf: use WOMD's scenario shards "
                f"(uncompressed/scenario/...) as the input")
    return (f"a tf.Example record (features such as {keys[0]!r}), not a Scenario protobuf: "
            f"the input must be WOMD scenario shards (uncompressed/scenario/...)")

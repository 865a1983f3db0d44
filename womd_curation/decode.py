"""Scenario bytes -> `womd_curation.scenario.Scenario`: the fast path, and the reference path
where the fast one declines.

- `womd_curation.decode_wire.decode_wire(data)`: the hot path, a compiled walk over the wire
  bytes that reads each field where its tag puts it (any field order, omitted defaults,
  unknown fields, packed or unpacked repeated scalars: all at full speed).
- `womd_curation.decode_reference.scenario_from_proto(msg)`: the reference, attribute access
  on a parsed message (ours or the official one); ~10x slower.

`decode_scenario` tries the first and falls back to the second only for what the wire decoder
declines (bytes that do not parse, enum values outside their enum, two members of one oneof):
the result never depends on how the writer laid the bytes out. A `DecodeTally` passed in
counts the records that took each path, so that a slow input is visible (the curate and
features stages report it in their manifest counts).
"""

from __future__ import annotations

from dataclasses import dataclass

from google.protobuf.message import DecodeError as _PbDecodeError

from womd_curation.decode_reference import scenario_from_proto
from womd_curation.decode_wire import NotGatherable, decode_wire
from womd_curation.errors import DecodeError
from womd_curation.formats import other_format
from womd_curation.proto import scenario_pb2 as pb
from womd_curation.scenario import Scenario


@dataclass
class DecodeTally:
    """How many records each decoder read (mutable: one per shard task, summed by a stage)."""

    fast: int = 0
    reference: int = 0


def decode_scenario(data: bytes, *, path: str = "<bytes>", offset: int | None = None,
                    record_index: int | None = None, with_map: bool = True,
                    tally: DecodeTally | None = None) -> Scenario:
    """Decode one serialised Scenario.

    Args:
        with_map: False skips what curation does not need (map points, lane attributes and
            signal states are not read): map features then carry only their ids and kinds,
            with no points, and there are no signal states. Tracks and everything else are
            decoded in full.
        tally: where to count the path the record took (fast or reference).
    Raises:
        DecodeError: the bytes are not a Scenario (naming path, record and offset): they do
            not parse, or they are empty or parse to a message without a scenario_id (every
            WOMD Scenario has one). WOMD's tf.Example records are recognised and named as
            such, with the advice to use the scenario shards.
    """
    if not data:
        raise DecodeError(path, "empty record (0 bytes): not a Scenario", offset, record_index)
    try:
        scenario = decode_wire(data, with_map)
        if tally is not None:
            tally.fast += 1
    except NotGatherable:
        try:
            msg = pb.Scenario.FromString(data)
        except _PbDecodeError as e:
            raise DecodeError(path, other_format(data) or f"not a Scenario protobuf ({e})",
                              offset, record_index) from None
        scenario = scenario_from_proto(msg)
        if tally is not None:
            tally.reference += 1
    if not scenario.scenario_id:
        raise DecodeError(path, other_format(data) or
                          f"not a Scenario: {len(data)} bytes that parse to a message "
                          f"without a scenario_id", offset, record_index)
    return scenario


_WARM_RECORD = b"\x2a\x04warm"  # a Scenario with only scenario_id = "warm" (field 5)


def warm_up() -> None:
    """Load the compiled decoder: numba's on-disk cache of the walk and numba's own start
    (~0.5 s in a fresh process, paid by the first record otherwise), on a one-field record."""
    decode_scenario(_WARM_RECORD)


__all__ = ["DecodeTally", "decode_scenario", "scenario_from_proto", "warm_up"]

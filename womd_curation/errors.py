"""Errors a user can cause with bad input; each renders as one line naming where."""

from __future__ import annotations


class WomdError(Exception):
    """Base class for input errors; `str()` is a one-line message for the CLI."""


class ShardError(WomdError):
    """A shard cannot be read: bad framing, bad CRC, truncation, unreadable file.

    Attributes:
        path: the shard.
        offset: byte offset of the record (its length header) where the problem is, or None.
        record_index: index of the record in the shard, or None.
        cause: what is wrong, short.
    """

    def __init__(self, path: str, cause: str, offset: int | None = None,
                 record_index: int | None = None) -> None:
        self.path = str(path)
        self.cause = cause
        self.offset = offset
        self.record_index = record_index
        where = self.path
        if record_index is not None:
            where += f" record {record_index}"
        if offset is not None:
            where += f" at byte {offset}"
        super().__init__(f"{where}: {cause}")

    def __reduce__(self):  # picklable across Dask workers despite the custom signature
        return (type(self), (self.path, self.cause, self.offset, self.record_index))


class DecodeError(ShardError):
    """A record's bytes are framed correctly but are not a valid Scenario."""


class NoShardsError(WomdError):
    """A path, folder or glob that names no shard."""

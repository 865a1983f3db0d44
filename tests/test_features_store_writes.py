"""The features stage writes its Zarr arrays in whole chunks: samples arrive shard by shard,
in blocks that rarely end on a chunk boundary, and are buffered so that each chunk is encoded
once (same bytes as writing them as they come, one encode instead of several)."""

from __future__ import annotations

import numpy as np
import zarr

from pipelines.stages.features import _ChunkAligned


class _Recording:
    """A Zarr array that records the row ranges written to it."""

    def __init__(self, array: zarr.Array) -> None:
        self.array, self.chunks, self.writes = array, array.chunks, []

    def __setitem__(self, key: slice, value: np.ndarray) -> None:
        self.writes.append((key.start, key.stop))
        self.array[key] = value


def test_blocks_are_written_in_whole_chunks_and_in_order(tmp_path):
    rng = np.random.default_rng(0)
    blocks = [rng.normal(size=(n, 3)).astype(np.float32) for n in (3, 5, 1, 2, 7, 4, 1)]
    total = sum(len(b) for b in blocks)  # 23
    array = zarr.create_array(tmp_path / "a.zarr", shape=(total, 3), chunks=(4, 3),
                              dtype="float32", fill_value=0)
    recording = _Recording(array)
    writer = _ChunkAligned(recording)
    for block in blocks:
        writer.append(block)
    writer.flush()
    np.testing.assert_array_equal(array[:], np.concatenate(blocks))
    assert recording.writes == [(0, 8), (8, 16), (16, 20), (20, 23)]
    assert all(start % 4 == 0 for start, _ in recording.writes)
    assert all(stop % 4 == 0 for _, stop in recording.writes[:-1])


def test_chunk_bytes_equal_writing_each_block_as_it_comes(tmp_path):
    from pipelines.stages.features import _CODEC

    rng = np.random.default_rng(1)
    blocks = [rng.normal(size=(n, 5, 7)).astype(np.float32) for n in (9, 30, 2, 17, 25, 11)]
    total = sum(len(b) for b in blocks)

    def create(name: str) -> zarr.Array:
        return zarr.create_array(tmp_path / name, shape=(total, 5, 7), chunks=(16, 5, 7),
                                 dtype="float32", fill_value=0, compressors=_CODEC)

    direct, aligned = create("direct.zarr"), create("aligned.zarr")
    start = 0
    for block in blocks:  # what the stage did before: one write per shard's block
        direct[start:start + len(block)] = block
        start += len(block)
    writer = _ChunkAligned(aligned)
    for block in blocks:
        writer.append(block)
    writer.flush()
    chunk_files = sorted(p.relative_to(tmp_path / "direct.zarr")
                         for p in (tmp_path / "direct.zarr" / "c").rglob("*") if p.is_file())
    assert len(chunk_files) == 6
    for rel in chunk_files:
        assert (tmp_path / "aligned.zarr" / rel).read_bytes() == \
            (tmp_path / "direct.zarr" / rel).read_bytes(), rel

"""features.numpy_iter: seeded, streamed, batched numpy iteration, checked value by value
against SampleDataset; needs neither torch nor TensorFlow."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from _sample_store import random_arrays, write_store
from features import numpy_iter
from features.dataset import SampleDataset

N = 45  # 12 map blocks of 4 rows, the last one short


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path_factory.mktemp("npiter")
    arrays = random_arrays(N, seed=1)
    write_store(root, "training", arrays)
    write_store(root, "validation", random_arrays(7, seed=2))
    return root, arrays


def _collect(it) -> dict[str, np.ndarray]:
    parts = list(it)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def test_batches_equal_sample_dataset_items(store):
    root, arrays = store
    ds = SampleDataset(root / "samples.zarr" / "training")
    seen = []
    for batch in numpy_iter.batches(root, "training", batch_size=8, seed=3, buffer_blocks=2):
        assert set(batch) == set(ds.names) | {"index"}
        for j, i in enumerate(batch["index"]):
            item = ds[int(i)]
            for name in ds.names:
                t = item[name].numpy()
                assert batch[name].dtype == t.dtype, name
                assert batch[name].shape[1:] == t.shape, name
                np.testing.assert_array_equal(batch[name][j], t, err_msg=name)
        seen.extend(int(i) for i in batch["index"])
    assert sorted(seen) == list(range(N))        # every sample once per epoch
    assert seen != sorted(seen)                   # and shuffled


def test_order_is_a_function_of_seed_and_epoch(store):
    root, _ = store
    order = lambda **kw: _collect(numpy_iter.batches(root, "training", 5, **kw))["index"]
    a = order(seed=0)
    np.testing.assert_array_equal(a, order(seed=0))
    assert not np.array_equal(a, order(seed=1))
    two = order(seed=0, num_epochs=2)
    np.testing.assert_array_equal(two[:N], a)
    np.testing.assert_array_equal(two[N:], order(seed=0, epoch=1))
    assert not np.array_equal(two[N:], a)
    np.testing.assert_array_equal(order(shuffle=False), np.arange(N))


def test_batch_sizes_remainder_and_single_samples(store):
    root, arrays = store
    sizes = [len(b["index"]) for b in numpy_iter.batches(root, "training", 8, seed=0)]
    assert sizes == [8] * 5 + [5]
    sizes = [len(b["index"]) for b in numpy_iter.batches(root, "training", 8, seed=0,
                                                         drop_remainder=True)]
    assert sizes == [8] * 5
    items = list(numpy_iter.batches(root, "training", None, shuffle=False))
    assert len(items) == N
    assert items[3]["map"].shape == arrays["map"].shape[1:]
    np.testing.assert_array_equal(items[3]["goal_endpoint_valid"], arrays["goal_endpoint_valid"][3])


def test_names_shards_and_paths(store):
    root, arrays = store
    only = list(numpy_iter.batches(root / "samples.zarr" / "training", None, 100,
                                   names=["future", "future_valid"], return_index=False))
    assert len(only) == 1 and set(only[0]) == {"future", "future_valid"}
    shares = [_collect(numpy_iter.batches(root, "training", 4, seed=5, num_shards=3,
                                          shard_index=s))["index"] for s in range(3)]
    union = np.concatenate(shares)
    assert sorted(union.tolist()) == list(range(N))        # disjoint, together the split
    # Reading only the small arrays: blocks follow their own (longer) chunks.
    small = _collect(numpy_iter.batches(root, "training", 7, names=["future"], seed=0))
    np.testing.assert_array_equal(small["future"], arrays["future"][small["index"]])
    with pytest.raises(FileNotFoundError, match="no sample-store split"):
        list(numpy_iter.batches(root, "testing"))
    with pytest.raises(KeyError, match="nope"):
        list(numpy_iter.batches(root, "training", names=["nope"]))
    spec = numpy_iter.element_spec(root, "validation")
    assert spec["map"] == (arrays["map"].shape[1:], np.dtype(np.float32))
    assert spec["index"] == ((), np.dtype(np.int64))
    assert numpy_iter.num_samples(root, "validation") == 7


def test_each_small_chunk_is_decoded_once(store, monkeypatch):
    root, _ = store
    reader = numpy_iter.SplitReader(numpy_iter.split_group_path(root, "training"))
    calls = []
    real = reader._chunk.__func__

    def counting(self, name, c):
        if c not in self._chunks[name]:
            calls.append((name, c))
        return real(self, name, c)

    monkeypatch.setattr(numpy_iter.SplitReader, "_chunk", counting)
    for b in np.random.default_rng(0).permutation(reader.num_blocks):
        reader.read_block("future", int(b))
    assert len(calls) == len(set(calls)) == -(-N // reader.info["future"].chunk_rows)


def test_needs_neither_torch_nor_tensorflow(store):
    root, _ = store
    code = ("import sys; from features import numpy_iter; "
            f"b = next(numpy_iter.batches({str(root)!r}, 'training', 4)); "
            "bad = [m for m in ('torch', 'tensorflow', 'jax') if m in sys.modules]; "
            "assert not bad, bad; print(sorted(b))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    assert "map" in out.stdout


def test_jax_device_put_when_jax_is_installed(store):
    jax = pytest.importorskip("jax", reason="jax not installed (optional: pip install jax)")
    root, arrays = store
    batch = next(numpy_iter.batches(root, "training", 8, seed=0))
    on_device = jax.device_put(batch)
    np.testing.assert_array_equal(np.asarray(on_device["map"]), arrays["map"][batch["index"]])

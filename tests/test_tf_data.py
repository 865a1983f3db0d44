"""features.tf_data: a tf.data.Dataset over the sample store, value by value against
SampleDataset. Needs the [tf] extra (tensorflow-cpu); skipped where it is absent."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

tf = pytest.importorskip("tensorflow", reason="TensorFlow not installed: pip install "
                         "'efficient-virtuoso[tf]' (tensorflow-cpu) to run the tf.data tests")

from _sample_store import random_arrays, write_store  # noqa: E402
from features import numpy_iter  # noqa: E402
from features.dataset import SampleDataset  # noqa: E402
from features.tf_data import dataset, element_signature  # noqa: E402

N = 45


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path_factory.mktemp("tfdata")
    arrays = random_arrays(N, seed=4)
    write_store(root, "training", arrays)
    return root, arrays


def _indices(ds) -> list[int]:
    return [int(i) for b in ds for i in b["index"].numpy()]


def test_dataset_values_names_shapes_dtypes_equal_sample_dataset(store):
    root, _ = store
    torch_ds = SampleDataset(root / "samples.zarr" / "training")
    ds = dataset(root / "samples.zarr", "training", batch_size=8, seed=7, buffer_blocks=3)
    assert len(ds) == 6  # ceil(45 / 8): the cardinality is known
    spec = ds.element_spec
    assert set(spec) == set(torch_ds.names) | {"index"}
    seen = []
    for batch in ds:
        for name in torch_ds.names:
            assert batch[name].dtype == spec[name].dtype
        for j, i in enumerate(batch["index"].numpy()):
            item = torch_ds[int(i)]
            for name in torch_ds.names:
                t = item[name].numpy()
                got = batch[name].numpy()[j]
                assert got.dtype == t.dtype and got.shape == t.shape, name
                np.testing.assert_array_equal(got, t, err_msg=name)
        seen.extend(int(i) for i in batch["index"].numpy())
    assert sorted(seen) == list(range(N)) and seen != sorted(seen)
    # the same rows as the numpy iterator, in the same order
    ref = [int(i) for b in numpy_iter.batches(root, "training", 8, seed=7, buffer_blocks=3)
           for i in b["index"]]
    assert seen == ref


def test_seeded_order_reshuffles_each_iteration(store):
    root, _ = store
    ds = dataset(root, "training", batch_size=10, seed=1)
    first, second = _indices(ds), _indices(ds)
    again = dataset(root, "training", batch_size=10, seed=1)
    assert _indices(again) == first and _indices(again) == second   # a function of the seed
    assert first != second                                           # epoch 0, then epoch 1
    fixed = dataset(root, "training", batch_size=10, seed=1, reshuffle_each_iteration=False)
    assert _indices(fixed) == _indices(fixed) == first
    assert _indices(dataset(root, "training", 10, seed=2)) != first
    assert _indices(dataset(root, "training", 10, shuffle=False)) == list(range(N))
    rep = _indices(dataset(root, "training", 10, seed=1).repeat(2))
    assert rep[:N] == first and sorted(rep[N:]) == list(range(N))


def test_static_batches_unbatched_and_keras_style_map(store):
    root, arrays = store
    ds = dataset(root, "training", batch_size=8, drop_remainder=True, seed=0)
    assert ds.element_spec["map"].shape == (8, *arrays["map"].shape[1:])
    assert len(ds) == 5
    pairs = ds.map(lambda b: (b["ego_history"], b["future"]))
    x, y = next(iter(pairs))
    assert x.shape == (8, 11, 6) and y.shape == (8, 80, 2)
    single = dataset(root, "training", batch_size=None, shuffle=False,
                     names=["goal_endpoint", "goal_endpoint_valid"], return_index=False)
    items = list(single)
    assert len(items) == N and items[0]["goal_endpoint_valid"].shape == ()
    np.testing.assert_array_equal(items[5]["goal_endpoint"].numpy(), arrays["goal_endpoint"][5])
    sig = element_signature(root, "training")
    assert sig["agents_valid"].dtype == tf.bool and sig["index"].dtype == tf.int64

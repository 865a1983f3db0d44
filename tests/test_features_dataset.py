"""The Zarr sample store readers: SampleDataset (lazy, chunk-cached, fork-safe) and load_split."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
import zarr
from torch.utils.data import DataLoader

from _sample_store import CFG, random_arrays
from features import sample_arrays
from features.dataset import SampleDataset, load_split

N, CHUNK = 37, 8


def write_store(path, arrays, chunks=CHUNK) -> None:
    group = zarr.open_group(str(path), mode="w")
    for i, (name, arr) in enumerate(arrays.items()):
        c = chunks if i % 2 == 0 else chunks + 3  # arrays may be chunked differently
        group.create_array(name, shape=arr.shape, chunks=(c, *arr.shape[1:]), dtype=arr.dtype,
                           compressors=zarr.codecs.ZstdCodec(level=3))
        group[name][...] = arr


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    arrays = random_arrays(N, seed=0)
    path = tmp_path_factory.mktemp("store") / "samples.zarr"
    write_store(path, arrays)
    return path, arrays


def check_item(item, arrays, i):
    for name, arr in arrays.items():
        t = item[name]
        assert isinstance(t, torch.Tensor)
        assert t.dtype == (torch.bool if arr.dtype == np.bool_ else torch.float32), name
        np.testing.assert_array_equal(t.numpy(), arr[i], err_msg=name)


def test_items_in_any_order(store):
    path, arrays = store
    ds = SampleDataset(path)
    assert len(ds) == N
    assert ds.names == tuple(s.name for s in sample_arrays(CFG))
    for i in list(range(N)) + list(np.random.default_rng(1).permutation(N)) + [-1]:
        item = ds[i]
        check_item(item, arrays, int(i) % N)
        assert int(item["index"]) == int(i) % N
    with pytest.raises(IndexError):
        ds[N]


def test_items_do_not_alias_the_cache(store):
    path, arrays = store
    ds = SampleDataset(path, names=["future"], return_index=False)
    a = ds[3]
    a["future"].fill_(123.0)
    np.testing.assert_array_equal(ds[3]["future"].numpy(), arrays["future"][3])
    assert set(a) == {"future"}


def test_chunk_cache_reads_each_chunk_once(store, monkeypatch):
    path, _ = store
    ds = SampleDataset(path, names=["agents"])
    ds[0]
    reads = []
    arr = ds._arrays["agents"]
    orig = type(arr).__getitem__
    monkeypatch.setattr(type(arr), "__getitem__",
                        lambda self, key: reads.append(key) or orig(self, key))
    for i in range(N):
        ds[i]
    assert len(reads) == -(-N // CHUNK) - 1  # chunk 0 was already cached


def test_pickle_and_dataloader_workers(store):
    path, arrays = store
    ds = SampleDataset(path)
    ds[0]  # opened in this process; workers must reopen their own
    clone = pickle.loads(pickle.dumps(ds))
    check_item(clone[5], arrays, 5)
    loader = DataLoader(ds, batch_size=8, num_workers=2, shuffle=False,
                        multiprocessing_context="fork")
    batches = list(loader)
    got = {name: torch.cat([b[name] for b in batches]).numpy() for name in arrays}
    for name, arr in arrays.items():
        np.testing.assert_array_equal(got[name], arr, err_msg=name)
    np.testing.assert_array_equal(torch.cat([b["index"] for b in batches]).numpy(), np.arange(N))


def test_transform(store):
    path, arrays = store
    ds = SampleDataset(path, names=["future", "future_valid"],
                       transform=lambda d: d["future"][d["future_valid"]])
    np.testing.assert_array_equal(ds[2].numpy(), arrays["future"][2][arrays["future_valid"][2]])


def test_load_split(store):
    path, arrays = store
    loaded = load_split(path)
    assert list(loaded) == list(arrays)
    for name, arr in arrays.items():
        assert loaded[name].dtype == arr.dtype
        np.testing.assert_array_equal(loaded[name], arr)
    assert list(load_split(path, names=["map"])) == ["map"]
    with pytest.raises(KeyError, match="nope"):
        load_split(path, names=["nope"])


def test_length_mismatch_is_an_error(tmp_path):
    arrays = random_arrays(5, seed=2)
    arrays["future"] = arrays["future"][:4]
    write_store(tmp_path / "bad.zarr", arrays)
    with pytest.raises(ValueError, match="disagree"):
        SampleDataset(tmp_path / "bad.zarr")

"""The training input path by value: the prefetch thread, the per-rank batch slices of the
global batch, the map's memory bound, and the device-dependent choices made on CPU."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import psutil
import pytest
import torch
import zarr

import _ddp
from models import distributed
from models.data import (BatchOrder, InputPipeline, load_split_data, map_memory_budget,
                         used_slots)
from models.draws import shard_slices, step_generator
from models.prefetch import Prefetcher
from models.train import resolve_precision


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("input")
    _ddp.make_store(root)
    return root


def _data(root, limit=None):
    group = zarr.open_group(root / "split", mode="r")
    return load_split_data(group, np.load(root / "z.npy"), np.ones(_ddp.N, bool),
                           memory_limit_bytes=limit)


@pytest.mark.parametrize("depth", [0, 1, 3])
def test_prefetch_gives_every_step_in_order(depth):
    with Prefetcher(lambda s: s * s, 4, 12, depth) as p:
        assert [p.get(s) for s in range(4, 12)] == [s * s for s in range(4, 12)]
        with pytest.raises(ValueError, match="next one is 12"):
            p.get(3)


def test_prefetch_raises_the_threads_error_at_its_step_and_stops_early():
    def make(step):
        if step == 5:
            raise KeyError("bad row")
        return step

    with Prefetcher(make, 0, 10, 2) as p:
        assert [p.get(s) for s in range(5)] == list(range(5))
        with pytest.raises(KeyError, match="bad row"):
            p.get(5)
    made = []
    with Prefetcher(lambda s: made.append(s) or s, 0, 10_000, 2) as p:
        p.get(0)
    thread = p._thread
    assert thread is not None and not thread.is_alive() and len(made) < 10


def test_two_ranks_slices_make_the_global_batch(root):
    data = _data(root)
    order = BatchOrder(data, 12, seed=3)
    one = InputPipeline(data, order, _ddp.MODEL)
    ranks = [InputPipeline(data, order, _ddp.MODEL, rank=r, world_size=2) for r in (0, 1)]
    for step in range(8):
        full, parts = one.host_batch(step), [r.host_batch(step) for r in ranks]
        assert [(p.lo, p.hi, p.total) for p in parts] == [(0, 6, 12), (6, 12, 12)]
        for key in full.scene:        # slots trimmed to the global batch's in every rank
            joined = torch.cat([p.scene[key] for p in parts])
            assert torch.equal(joined, full.scene[key]), key
        for key in full.target:
            assert torch.equal(torch.cat([p.target[key] for p in parts]), full.target[key])
        pos = order.batch(step)
        assert full.scene["agents"].shape[1] == used_slots(data.small["agents_valid"][pos])
        assert full.scene["map"].shape[1] == used_slots(data.map_valid[pos])
        assert full.weight == 1.0 and [p.weight for p in parts] == [1.0, 1.0]
    # the BC-MLP's loss is a mean over valid future steps: weights follow the counts
    bc = replace(_ddp.MODEL, model="bc_mlp")
    pos = order.batch(0)
    fv = data.small["future_valid"]
    weights = [InputPipeline(data, order, bc, rank=r, world_size=2).host_batch(0).weight
               for r in (0, 1)]
    expected = [2 * fv[pos[lo:hi]].sum() / fv[pos].sum() for lo, hi in shard_slices(12, 2)]
    np.testing.assert_allclose(weights, expected)
    assert np.mean(weights) == pytest.approx(1.0)


def test_uneven_world_sizes_split_the_batch_and_refuse_empty_ranks(root):
    assert shard_slices(10, 3) == [(0, 4), (4, 7), (7, 10)]
    data = _data(root)
    order = BatchOrder(data, 10, seed=0)
    weights = [InputPipeline(data, order, _ddp.MODEL, rank=r, world_size=3).host_batch(0).weight
               for r in range(3)]
    np.testing.assert_allclose(weights, [1.2, 0.9, 0.9])
    with pytest.raises(ValueError, match="smaller than the 12 processes"):
        InputPipeline(data, BatchOrder(data, 10, seed=0), _ddp.MODEL, rank=11, world_size=12)


def test_step_draws_are_a_function_of_seed_and_step():
    a = torch.rand(5, generator=step_generator(3, 7))
    assert torch.equal(a, torch.rand(5, generator=step_generator(3, 7)))
    assert not torch.equal(a, torch.rand(5, generator=step_generator(3, 8)))
    assert not torch.equal(a, torch.rand(5, generator=step_generator(4, 7)))


def test_map_bound_is_a_share_of_available_memory(root):
    available = psutil.virtual_memory().available
    assert map_memory_budget(0.5) == pytest.approx(0.5 * available, rel=0.05)
    assert map_memory_budget(0.5, processes=4) == pytest.approx(0.125 * available, rel=0.05)
    map_bytes = _ddp.N * 6 * 4 * 17 * 4
    held = _data(root, limit=map_bytes)
    streamed = _data(root, limit=map_bytes - 1)
    assert held.map_in_memory is not None and streamed.map_in_memory is None
    np.testing.assert_array_equal(streamed.map_valid, held.map_valid)
    assert _data(root).map_in_memory is not None         # default: the budget, not 4 GiB
    assert not held.map_spilled and not streamed.map_spilled


def test_a_map_above_the_bound_is_spilled_to_an_unlinked_local_file(root, tmp_path):
    group = zarr.open_group(root / "split", mode="r")
    z = np.load(root / "z.npy")
    select = np.arange(_ddp.N) % 3 != 1
    held = load_split_data(group, z, select, 4, memory_limit_bytes=1 << 40)
    spilled = load_split_data(group, z, select, 4, memory_limit_bytes=0, spill_dir=tmp_path)
    assert spilled.map_spilled and isinstance(spilled.map_in_memory[0], np.memmap)
    np.testing.assert_array_equal(spilled.map_in_memory[0], held.map_in_memory[0])
    assert list(tmp_path.iterdir()) == []                # unlinked: nothing left behind
    order = BatchOrder(held, 12, seed=1)
    a, b = (InputPipeline(d, order, _ddp.MODEL) for d in (held, spilled))
    for step in range(3):
        x, y = a.host_batch(step), b.host_batch(step)
        assert all(torch.equal(x.scene[k], y.scene[k]) for k in x.scene)


def test_device_choices_on_cpu(root, tmp_path, monkeypatch):
    cpu = torch.device("cpu")
    assert resolve_precision("auto", cpu) == "fp32"
    assert resolve_precision("bf16", cpu) == "bf16" and resolve_precision("fp32", cpu) == "fp32"
    trainer = _ddp.trainer(root, tmp_path)
    assert trainer.precision == "fp32" and trainer.inputs.pin is False
    batch = trainer.inputs.host_batch(0)
    assert all(not t.is_pinned() for t in batch.scene.values())
    assert batch.to(cpu).scene["map"].device == cpu
    # one process: no process group, the device unchanged
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    place, device = distributed.init(distributed.from_env(), cpu, 5.0)
    assert not place.enabled and place.backend is None and device == cpu
    assert not torch.distributed.is_initialized()
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("LOCAL_RANK", "1")
    monkeypatch.setenv("LOCAL_WORLD_SIZE", "2")
    assert distributed.from_env() == distributed.Dist(3, 4, 1, 2)

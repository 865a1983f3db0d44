"""Training, by value: tiny models overfit a few samples, checkpoints round-trip (and refuse
what is not one), a killed run resumes onto the uninterrupted run's loss curve, and the batch
order is a function of (seed, step) that reads the same map from memory or streamed.

CPU only, tiny models, seeded."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr

from latent.fit import fit_codec_arrays
from latent.synthetic import smooth_trajectories, truncated_valid
from latent.torch_codec import TorchTrajectoryCodec
from models.checkpoint import (CheckpointError, check_matches, load_checkpoint, model_payload,
                               restore_model, save_checkpoint)
from models.config import ModelConfig, TrainConfig
from models.data import (SMALL_ARRAYS, BatchOrder, MapReader, batch_arrays, gather_rows,
                         load_split_data)
from models.inputs import input_statistics, scene_batch
from models.networks import BCMLP, InputShapes, LatentDiffusion, build_model
from models.planner import Planner
from models.train import BEST, LATEST, Trainer

TINY = ModelConfig(d_model=32, num_layers=1, num_heads=4, ff_dim=64, time_dim=16,
                   denoiser_hidden=64, bc_hidden=64)
A, P, K = 4, 6, 4
SHAPES = InputShapes(map_points=K)
ISO = (-150.0, 190.0)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def store_arrays(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Every array of a sample store split that training reads (numpy, the store's names)."""
    r = np.random.default_rng(seed)
    agents_valid = r.random((n, A)) < 0.7
    map_valid = r.random((n, P)) < 0.7
    map_valid[:, 0] = True
    return {
        "ego_history": r.normal(size=(n, 11, 6)).astype(np.float32),
        "ego_history_valid": np.ones((n, 11), bool),
        "agents": r.normal(size=(n, A, 11)).astype(np.float32),
        "agents_valid": agents_valid,
        "map": r.normal(size=(n, P, K, 17)).astype(np.float32),
        "map_valid": map_valid,
        "goal_route": (r.normal(size=(n, 5, 2)) * 10).astype(np.float32),
        "goal_route_valid": np.ones((n, 5), bool),
        "goal_endpoint": (r.normal(size=(n, 2)) * 20).astype(np.float32),
        "goal_endpoint_valid": np.ones(n, bool),
        "future": smooth_trajectories(n, seed=seed + 1).astype(np.float32),
        "future_valid": truncated_valid(n, seed=seed + 2, share=0.2),
    }


@pytest.fixture(scope="module")
def codec():
    return fit_codec_arrays(smooth_trajectories(2000, seed=1, noise_m=0.02))


@dataclass
class Store:
    group: zarr.Group
    arrays: dict[str, np.ndarray]
    z: np.ndarray


CHUNK = 4


@pytest.fixture(scope="module")
def store(tmp_path_factory, codec) -> Store:
    """A 30-sample zarr split, chunks of 4 samples along the sample axis."""
    arrays = store_arrays(30, seed=4)
    group = zarr.open_group(tmp_path_factory.mktemp("store") / "train", mode="w")
    for name, a in arrays.items():
        group.create_array(name, data=a, chunks=(CHUNK,) + a.shape[1:])
    z = codec.encode(arrays["future"].astype(np.float64)).astype(np.float32)
    return Store(group, arrays, z)


# -- overfitting -----------------------------------------------------------------------------

def _repeat(batch: dict[str, torch.Tensor], r: int) -> dict[str, torch.Tensor]:
    return {k: v.repeat(r, *[1] * (v.dim() - 1)) for k, v in batch.items()}


@pytest.mark.parametrize("prediction", ["epsilon", "v"])
def test_diffusion_overfits_eight_samples(codec, prediction):
    arrays = store_arrays(8, seed=0)
    cfg = replace(TINY, dropout=0.0, denoiser_hidden=128, num_train_timesteps=100,
                  prediction=prediction)
    torch.manual_seed(0)
    model = LatentDiffusion(cfg, SHAPES, input_statistics(arrays, "route"))
    batch = scene_batch(arrays, slice(None), "route")
    z0 = torch.rand(8, 16, generator=torch.Generator().manual_seed(5)) * 2 - 1
    # the loss is measured on a fixed set of 32 (t, noise) draws per sample
    g = torch.Generator().manual_seed(1)
    ev_batch, ev_z = _repeat(batch, 32), z0.repeat(32, 1)
    ev_t = torch.randint(0, 100, (256,), generator=g)
    ev_noise = torch.randn((256, 16), generator=g)

    def fixed_loss() -> float:
        model.eval()
        with torch.no_grad():
            return float(model.loss(ev_batch, ev_z, ev_t, ev_noise))

    before = fixed_loss()
    steps = 400
    ratio = 10 if prediction == "epsilon" else 4   # v's loss starts lower (its target mixes z0)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-2, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    tr_batch, tr_z = _repeat(batch, 4), z0.repeat(4, 1)
    model.train()
    for _ in range(steps):                       # random (t, noise) as in training
        loss = model.loss(tr_batch, tr_z)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    after = fixed_loss()
    assert before > 0.5 and after < before / ratio, (before, after)
    # Each scene has one future: the planner's samples are near that scene's latent (and
    # far from the other scenes'), so the conditioning reaches the right rows.
    planner = Planner(model, TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64))
    for steps in (20, 100):
        z = planner.sample_latents(batch, k=4, num_steps=steps, seed=0)
        dist = (z[:, :, None, :] - z0[None, None]).abs().mean(-1).mean(1)     # (8, 8)
        own = dist.diagonal()
        others = dist[~torch.eye(8, dtype=torch.bool)].reshape(8, 7)
        assert float(own.max()) < 0.15 and bool((others.min(1).values > 2 * own).all()), (
            steps, own, others.min(1).values)
    if prediction == "v":  # well-posed at t = T - 1: unclipped sampling is the clipped one
        free = Planner(model, TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64),
                       clip_sample=False)
        for steps in (20, 100):
            a = planner.sample_latents(batch, k=4, num_steps=steps, seed=0)
            b = free.sample_latents(batch, k=4, num_steps=steps, seed=0)
            assert float((a - b).abs().mean() / a.abs().mean()) < 0.05


def test_bc_mlp_overfits_eight_samples():
    arrays = store_arrays(8, seed=0)
    torch.manual_seed(0)
    model = BCMLP(replace(TINY, model="bc_mlp", dropout=0.0), SHAPES,
                  input_statistics(arrays, "route"), ISO)
    batch = scene_batch(arrays, slice(None), "route")
    future = torch.from_numpy(arrays["future"])
    valid = torch.from_numpy(arrays["future_valid"])
    with torch.no_grad():
        before = float(model.loss(batch, future, valid))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    for _ in range(200):
        loss = model.loss(batch, future, valid)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        after = float(model.loss(batch, future, valid))
        pred = model.predict(batch)
    assert after < before / 10, (before, after)
    # predict() is in metres: its error is the normalised error scaled by (max - min) / 2
    err = ((pred - future) ** 2 * valid[..., None]).sum() / (valid.sum() * 2)
    assert float(err) == pytest.approx(after * ((ISO[1] - ISO[0]) / 2) ** 2, rel=1e-3)


def test_bc_mlp_loss_ignores_invalid_steps():
    arrays = store_arrays(4, seed=2)
    torch.manual_seed(0)
    model = BCMLP(replace(TINY, model="bc_mlp"), SHAPES, None, ISO).eval()
    batch = scene_batch(arrays, slice(None), "route")
    future = torch.from_numpy(arrays["future"])
    valid = torch.from_numpy(arrays["future_valid"])
    assert not bool(valid.all())
    with torch.no_grad():
        ref = model.loss(batch, future, valid)
        moved = model.loss(batch, torch.where(valid[..., None], future, 1e4), valid)
        pred = model(batch)
    np.testing.assert_allclose(float(moved), float(ref), rtol=1e-6)
    target = 2 * (future - ISO[0]) / (ISO[1] - ISO[0]) - 1
    manual = ((pred - target) ** 2)[valid].mean()
    np.testing.assert_allclose(float(ref), float(manual), rtol=1e-5)


# -- checkpoints -----------------------------------------------------------------------------

LINEAGE = {"features": "f" * 8, "latents": "l" * 8, "pca": "p" * 8}


def _payload(model, mcfg, codec, step=7, tcfg=TrainConfig(steps=20)):
    tcodec = TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64)
    return model_payload(model, mcfg, tcfg, SHAPES, tcodec, LINEAGE, "demo", step)


@pytest.mark.parametrize("kind", ["diffusion", "bc_mlp"])
def test_checkpoint_round_trip(tmp_path, codec, kind):
    arrays = store_arrays(5, seed=8)
    mcfg = replace(TINY, model=kind)
    torch.manual_seed(0)
    model = build_model(mcfg, SHAPES, input_statistics(arrays, "route"), ISO).eval()
    path = save_checkpoint(tmp_path / "m.pt", _payload(model, mcfg, codec))
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]     # no temporary file left
    payload = load_checkpoint(path)
    assert payload["step"] == 7 and payload["lineage"] == LINEAGE
    assert payload["preset"] == "demo"
    restored, rcodec = restore_model(payload)
    assert not restored.training and type(restored) is type(model)
    a, b = model.state_dict(), restored.state_dict()
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    batch = scene_batch(arrays, slice(None), "route")
    with torch.no_grad():
        if kind == "diffusion":
            z, t = torch.randn(5, 16), torch.tensor([0, 3, 99, 250, 499])
            ref = model.predict(z, t, model.encoder(batch))
            out = restored.predict(z, t, restored.encoder(batch))
        else:
            ref, out = model.predict(batch), restored.predict(batch)   # metres: iso bounds
    torch.testing.assert_close(out, ref, rtol=0, atol=0)
    # the codec travels too (restored in float32: ~1e-4 m from the float64 decode)
    zs = torch.rand(6, 16, dtype=torch.float64) * 2 - 1
    np.testing.assert_allclose(rcodec.decode(zs).double(), codec.decode(zs.numpy()), atol=1e-3)


def test_planner_from_checkpoint(tmp_path, codec):
    arrays = store_arrays(2, seed=8)
    torch.manual_seed(0)
    model = LatentDiffusion(TINY, SHAPES, input_statistics(arrays, "route")).eval()
    path = save_checkpoint(tmp_path / "best.pt", _payload(model, TINY, codec))
    batch = scene_batch(arrays, slice(None), "route")
    tcodec = TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64)
    ref = Planner(model, tcodec).sample_latents(batch, 3, 10, seed=1)
    planner = Planner.from_checkpoint(path)
    torch.testing.assert_close(planner.sample_latents(batch, 3, 10, seed=1), ref,
                               rtol=0, atol=0)
    bc_cfg = replace(TINY, model="bc_mlp")
    bc = save_checkpoint(tmp_path / "bc.pt", _payload(build_model(bc_cfg, SHAPES), bc_cfg,
                                                      codec))
    with pytest.raises(CheckpointError, match="bc_mlp"):
        Planner.from_checkpoint(bc)


@dataclass
class NotATensor:
    x: int = 1


@pytest.mark.parametrize("content", ["garbage", "foreign", "pickle", "missing", "empty"])
def test_load_checkpoint_refuses(tmp_path, content):
    path = tmp_path / "x.pt"
    if content == "garbage":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif content == "foreign":
        torch.save({"x": 1}, path)
    elif content == "pickle":                    # an arbitrary object: weights_only refuses
        torch.save({"format": "efficient-virtuoso.checkpoint/1", "x": NotATensor()}, path)
    elif content == "empty":
        path.write_bytes(b"")
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path)
    message = str(e.value)
    assert "\n" not in message and str(path) in message, message


def test_check_matches_names_the_key(codec):
    mcfg, tcfg = TINY, TrainConfig(steps=20)
    payload = _payload(LatentDiffusion(TINY, SHAPES), mcfg, codec, tcfg=tcfg)
    check_matches(payload, "p.pt", mcfg, tcfg)                   # the same: no error
    check_matches(payload, "p.pt", mcfg)
    with pytest.raises(CheckpointError, match=r"model_config\.d_model is 32.*64") as e:
        check_matches(payload, "p.pt", replace(mcfg, d_model=64, num_heads=4), tcfg)
    assert "\n" not in str(e.value) and "p.pt" in str(e.value)
    with pytest.raises(CheckpointError, match=r"train_config\.lr"):
        check_matches(payload, "p.pt", mcfg, replace(tcfg, lr=1e-3))
    with pytest.raises(CheckpointError, match=r"model_config\.goal\b"):
        check_matches(payload, "p.pt", replace(mcfg, goal="endpoint"))


# -- resuming --------------------------------------------------------------------------------

TRAIN_CFG = TrainConfig(steps=20, batch_size=4, lr=3e-3, restart_period=8, eta_min=1e-5,
                        checkpoint_every=5, val_every=5, val_samples=0, log_every=1, seed=3)
RESUME_MODEL = replace(TINY, goal_dropout=0.5)                 # dropout + goal dropout: RNG


class Killed(Exception):
    pass


def _trainer(store: Store, codec, directory: Path, cls=Trainer, model_cfg=RESUME_MODEL,
             train_cfg=TRAIN_CFG):
    train = load_split_data(store.group, store.z, np.arange(30) < 20)
    val = load_split_data(store.group, store.z, np.arange(30) >= 20)
    torch.manual_seed(TRAIN_CFG.seed)                          # as the train stage does
    model = build_model(model_cfg, SHAPES, input_statistics(train.small | {
        "map": train.map_in_memory[0], "map_valid": train.map_in_memory[1]}, "route"), ISO)
    return cls(model, model_cfg, train_cfg, train, val, directory,
               TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64), SHAPES, LINEAGE, "demo")


def _curve(history):
    return [(r["step"], r["loss"], r.get("val_loss"), r["lr"]) for r in history]


# the tuned levers too: v prediction, an EMA (its state is resumed) and 3 noise draws
TUNED_TRAIN = replace(TRAIN_CFG, ema_decay=0.9, noise_draws=3)


@pytest.mark.parametrize("kind, tcfg", [("diffusion", TRAIN_CFG), ("bc_mlp", TRAIN_CFG),
                                        ("diffusion", TUNED_TRAIN), ("bc_mlp", TUNED_TRAIN)])
def test_killed_run_resumes_onto_the_same_curve(tmp_path, store, codec, kind, tcfg):
    mcfg = replace(RESUME_MODEL, model=kind,
                   prediction="v" if tcfg is TUNED_TRAIN else "epsilon")
    full = _trainer(store, codec, tmp_path / "a", model_cfg=mcfg, train_cfg=tcfg).run()
    assert full.step == 20 and full.resumed_from == 0
    assert [r["step"] for r in full.history] == list(range(1, 21))
    assert [r["step"] for r in full.history if "val_loss" in r] == [5, 10, 15, 20]

    class KilledAt12(Trainer):
        def _train_step(self, step: int) -> float:
            if step == 12:
                raise Killed
            return super()._train_step(step)

    with pytest.raises(Killed):
        _trainer(store, codec, tmp_path / "b", KilledAt12, mcfg, tcfg).run()
    assert load_checkpoint(tmp_path / "b" / LATEST)["step"] == 10
    seen = []
    resumed_trainer = _trainer(store, codec, tmp_path / "b", model_cfg=mcfg, train_cfg=tcfg)
    resumed_trainer.on_metrics = seen.append
    resumed = resumed_trainer.run()
    assert resumed.resumed_from == 10 and resumed.step == 20
    assert [r["step"] for r in seen] == list(range(11, 21))
    assert _curve(resumed.history) == _curve(full.history)     # exactly
    assert resumed.best_val_loss == full.best_val_loss
    full_a, full_b = (load_checkpoint(tmp_path / d / LATEST) for d in "ab")
    for key in ("model", "train_model", "ema") if tcfg.ema_decay else ("model",):
        a, b = full_a[key], full_b[key]
        assert all(torch.equal(a[k], b[k]) for k in a), key
    if tcfg.ema_decay:   # inference weights are the average, not the raw weights
        assert not all(torch.equal(full_a["model"][k], full_a["train_model"][k])
                       for k in full_a["model"] if full_a["model"][k].is_floating_point())
    best = load_checkpoint(tmp_path / "b" / BEST)
    vals = {r["step"]: r["val_loss"] for r in full.history if "val_loss" in r}
    assert best["step"] == min(vals, key=vals.get)
    # a finished run resumes to nothing, and another config refuses the checkpoint
    again = _trainer(store, codec, tmp_path / "a", model_cfg=mcfg, train_cfg=tcfg).run()
    assert again.step == 20 and _curve(again.history) == _curve(full.history)
    with pytest.raises(CheckpointError, match=r"model_config\.goal_dropout"):
        _trainer(store, codec, tmp_path / "a", model_cfg=replace(mcfg, goal_dropout=0.2),
                 train_cfg=tcfg).run()


def test_training_loss_falls(tmp_path, store, codec):
    result = _trainer(store, codec, tmp_path, model_cfg=replace(RESUME_MODEL, model="bc_mlp"))
    first = result.run().history
    assert np.mean([r["loss"] for r in first[-5:]]) < 0.5 * np.mean(
        [r["loss"] for r in first[:3]])


# -- data order and the map reader -----------------------------------------------------------

def test_batch_order_is_a_function_of_seed_and_step(store):
    data = load_split_data(store.group, store.z, np.ones(30, bool))
    a, b = BatchOrder(data, 4, seed=0), BatchOrder(data, 4, seed=0)
    steps = [0, 1, 6, 7, 15, 40, 3]
    backwards = {s: b.batch(s) for s in reversed(steps)}       # random access, another order
    for s in steps:
        np.testing.assert_array_equal(a.batch(s), backwards[s])
        assert bool((np.diff(a.batch(s)) > 0).all())           # sorted, no repeats
    other = BatchOrder(data, 4, seed=1)
    assert any(not np.array_equal(a.batch(s), other.batch(s)) for s in steps)
    assert not np.array_equal(a.epoch_order(0), a.epoch_order(1))


@pytest.mark.parametrize("n, batch", [(24, 4), (30, 4), (30, 7)])
def test_each_position_once_per_epoch(store, n, batch):
    data = load_split_data(store.group, store.z, np.arange(30) < n)
    order = BatchOrder(data, batch, seed=5)
    per_epoch = n // batch
    assert order.steps_per_epoch == per_epoch
    for epoch in range(3):
        seen = np.concatenate([order.batch(epoch * per_epoch + k) for k in range(per_epoch)])
        assert len(np.unique(seen)) == len(seen) == per_epoch * batch   # drop-last, no repeats
        if n % batch == 0:
            np.testing.assert_array_equal(np.sort(seen), np.arange(n))
        assert set(seen) <= set(range(n))
    assert BatchOrder(data, 100, seed=5).batch_size == n           # capped at the split


def test_streamed_order_keeps_chunks_together(store):
    """Streaming with one chunk in the buffer: an epoch reads the chunks one after another."""
    select = np.ones(30, bool)
    select[[1, 9, 10, 22]] = False
    data = load_split_data(store.group, store.z, select, memory_limit_bytes=0)
    assert data.map_in_memory is None and data.map_chunk_rows == CHUNK
    order = BatchOrder(data, 4, seed=2, buffer_chunks=1)
    for epoch in range(3):
        seq = order.epoch_order(epoch)
        np.testing.assert_array_equal(np.sort(seq), np.arange(len(data)))
        chunks = data.rows[seq] // CHUNK
        runs = chunks[np.r_[True, chunks[1:] != chunks[:-1]]]
        assert len(runs) == len(np.unique(chunks))                # each chunk one run


@pytest.mark.parametrize("polylines", [0, 3])
def test_streamed_map_equals_in_memory(store, polylines):
    select = np.ones(30, bool)
    select[[0, 5, 6, 17, 29]] = False
    mem = load_split_data(store.group, store.z, select, polylines)
    stream = load_split_data(store.group, store.z, select, polylines, memory_limit_bytes=0)
    assert mem.map_in_memory is not None and stream.map_in_memory is None
    np.testing.assert_array_equal(stream.rows, np.flatnonzero(select))
    p = polylines or P
    readers = [MapReader(mem), MapReader(stream), MapReader(stream, cache_chunks=1)]
    order = BatchOrder(stream, 6, seed=1)
    for step in range(8):
        pos = order.batch(step)
        rows = stream.rows[pos]
        out = [r.read(pos) for r in readers]
        for m, v in out:
            np.testing.assert_array_equal(m, store.arrays["map"][rows, :p])
            np.testing.assert_array_equal(v, store.arrays["map_valid"][rows, :p])
        arrays = batch_arrays(stream, pos, readers[2])
        np.testing.assert_array_equal(arrays["z_norm"], store.z[rows])
        for name in SMALL_ARRAYS:
            np.testing.assert_array_equal(arrays[name], store.arrays[name][rows], err_msg=name)
    # cache_chunks=1 keeps no more than the chunks the last batch needed at once
    assert len(readers[2]._cache) <= len(np.unique(rows // CHUNK))


def test_batch_order_is_the_same_in_memory_and_streamed(store):
    """The data order depends on (seed, step) only, not on whether the map fits in memory."""
    select = np.ones(len(store.z), bool)
    mem = load_split_data(store.group, store.z, select)
    stream = load_split_data(store.group, store.z, select, memory_limit_bytes=0)
    a, b = BatchOrder(mem, 4, seed=5, buffer_chunks=2), BatchOrder(stream, 4, seed=5,
                                                                    buffer_chunks=2)
    for step in range(3 * a.steps_per_epoch):
        assert a.batch(step).tolist() == b.batch(step).tolist()


def test_gather_rows_reads_chunk_by_chunk_the_same_rows(store):
    rows = np.array([0, 1, 5, 9, 10, 11, 29])
    for name in ("map", "map_valid"):
        expected = np.asarray(store.group[name][:, :3])[rows]
        np.testing.assert_array_equal(gather_rows(store.group[name], rows, 3), expected)

"""Model benchmark on CPU: training samples/s, data-loader samples/s, sampling latency and
evaluation throughput of the latent-diffusion planner, side by side in one run.

    python benchmarks/bench_models.py [--quick] [--steps 5] [--store-samples 4096]

1. Training, 2 threads (``--train-threads``), batch 256: full optimiser steps as
   ``models.train.Trainer._train_step`` takes them (goal-dropout draw, forward + loss, backward,
   ``clip_grad_norm_`` 1.0, AdamW, LR-scheduler step) on fixed synthetic batches built with
   ``models.inputs.scene_batch`` (64 polylines x 10 points x 17 channels, 75-100 % valid; 16
   agent slots, about half valid; 5 route points). Models: the paper architecture
   (``preset("paper")``), the same with ``ModelConfig(dropout=0.0)`` (what dropout costs;
   ``model.eval()`` would not be a training step), the demo preset (also at batch 256), and a
   plain MLP of the paper model's parameter count on the flattened per-sample features
   (+ z_t + the timestep embedding -> noise, same loss and optimiser). The models' steps are
   interleaved round by round, so that a change of machine load hits them alike; the first
   ``--warmup`` rounds are dropped (the first one also counts FLOPs with
   ``torch.utils.flop_counter``: matmuls and convolutions, forward + backward). "CPU busy" is
   process CPU time / wall time during the timed steps: below the thread count means that
   other processes took the cores (the load average is printed with every section).
2. Data loading, 2 threads, batches of 256, on a sample store (``--store-samples`` synthetic
   samples written with the features stage's layout: one Zarr v3 array per
   ``features.schema`` name, Blosc zstd-5 + shuffle, chunks of a multiple of 64 samples and at
   most 4 MiB; or ``--store DIR``, an existing ``samples.zarr/<split>`` group): (a)
   ``features.dataset.SampleDataset`` through a shuffled ``torch.utils.data.DataLoader`` with
   0 and 2 workers (from the iterator's creation on), and the same dataset with its chunk cache
   emptied before each item (every array misses, as shuffled reads of a store much larger
   than one chunk per array do); (b) the training path (``models.data.load_split_data`` ->
   ``BatchOrder`` -> ``MapReader`` -> ``batch_arrays`` -> ``scene_batch`` + target tensors, as
   ``Trainer._batch``), map in memory and streamed (``memory_limit_bytes=0``), over one
   epoch from a fresh reader (a streamed epoch decompresses every map chunk once). The
   one-off ``load_split_data`` time is printed beside it. Ratios are against the paper
   model's training samples/s (target: >= 5x).
3. Sampling, 1 thread, untrained paper weights and a codec fitted on synthetic futures:
   ``Planner.sample`` (DDIM, K = 20, N = 100, decode to metres) on 1 scene (latency; target
   <= 85 ms), its parts (encoder; ``sample_latents`` = encoder + the denoising loop), then
   batches of B scenes. FLOPs per scene = N K 2 (16 * 512 + 512 * 512 * 2 + 512 * 16), the
   denoiser's multiply-adds per row through ``forward_conditioned``, + the encoder once
   (counted with ``flop_counter`` on the scene).
4. Evaluation, 2 threads (``--eval-threads``): ``models.evaluation.evaluate`` with
   ``diffusion_predict`` (K = 20, N = 100) and ``batch_scenes=64`` (the evaluate stage's
   default) on ``--eval-scenes`` scenes, metrics for K in (20, 6) as the stage computes them;
   predict-only and end-to-end scenes/s.

Every time is a median over repeats (the count is printed). The default run takes 2-4 minutes
on 2 cores (more when other processes load the machine), ``--quick`` about 1 minute. On a
shared machine read the "CPU busy" columns: a 2-thread run that gets one core can be slower
than a 1-thread run (each OpenMP region waits for the descheduled thread); rerun with
``--train-threads 1 --eval-threads 1`` to compare like with like.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
import zarr
from torch import Tensor, nn
from torch.utils.data import DataLoader

from features.dataset import SampleDataset
from latent.codec import TrajectoryCodec
from latent.fit import fit_codec_arrays
from latent.torch_codec import TorchTrajectoryCodec
from models.config import ModelConfig, preset
from models.data import BatchOrder, MapReader, SplitData, batch_arrays, load_split_data
from models.denoiser import SinusoidalTimeEmbedding
from models.evaluation import diffusion_predict, evaluate, score
from models.inputs import scene_batch
from models.networks import LatentDiffusion, parameter_count
from models.planner import Planner
from models.schedule import NoiseSchedule

from _cli import parser
from _model_inputs import (BATCH, TRAIN_READS, chunk_rows, store_bytes, synthetic_arrays,
                           write_store)
from _timing import Timed, flops_of, load_average, repeat, timed

class PlainMLP(nn.Module):
    """The simplest honest stand-in: flattened per-sample features + z_t + timestep embedding
    -> hidden -> hidden -> predicted noise (Mish), same schedule and loss as LatentDiffusion."""

    def __init__(self, feature_dim: int, hidden: int, config: ModelConfig) -> None:
        super().__init__()
        self.time_embedding = SinusoidalTimeEmbedding(config.time_dim)
        d_in = feature_dim + config.latent_dim + config.time_dim
        self.net = nn.Sequential(nn.Linear(d_in, hidden), nn.Mish(), nn.Linear(hidden, hidden),
                                 nn.Mish(), nn.Linear(hidden, config.latent_dim))
        self.schedule = NoiseSchedule(config.num_train_timesteps, config.schedule_s,
                                      config.beta_min, config.beta_max)

    @staticmethod
    def features(batch: dict[str, Tensor]) -> Tensor:
        b = batch["ego_history"].shape[0]
        return torch.cat([v.reshape(b, -1).float() for _, v in sorted(batch.items())], dim=1)

    def loss(self, batch: dict[str, Tensor], z0: Tensor) -> Tensor:
        t = torch.randint(0, self.schedule.num_timesteps, (z0.shape[0],))
        noise = torch.randn_like(z0)
        z_t = self.schedule.add_noise(z0, noise, t)
        x = torch.cat([self.features(batch), z_t, self.time_embedding(t)], dim=1)
        return F.mse_loss(self.net(x), noise)


def plain_hidden(target_params: int, d_in: int, d_out: int) -> int:
    """Hidden width h with d_in h + h + h h + h + h d_out + d_out ~ target_params."""
    b = d_in + d_out + 2
    return int(round((-b + (b * b + 4 * (target_params - d_out)) ** 0.5) / 2))


class TrainJob:
    """One model, its AdamW + CosineAnnealingWarmRestarts (paper TrainConfig values) and a
    fixed batch; `step()` is one Trainer step without the data loading."""

    def __init__(self, name: str, model: nn.Module, config: ModelConfig,
                 batch: dict[str, Tensor], z0: Tensor) -> None:
        _, tcfg = preset("paper")
        self.name, self.model, self.config, self.batch, self.z0 = name, model, config, batch, z0
        self.opt = torch.optim.AdamW(model.parameters(), lr=tcfg.lr,
                                     weight_decay=tcfg.weight_decay)
        self.sched = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
            self.opt, T_0=tcfg.restart_period, eta_min=tcfg.eta_min)
        self.clip = tcfg.grad_clip_norm
        self.flops = 0
        self.times = Timed([], [])

    def step(self) -> float:
        self.model.train()
        if isinstance(self.model, LatentDiffusion):
            drop = None
            if self.config.goal != "none" and self.config.goal_dropout > 0:
                drop = torch.rand(self.z0.shape[0]) < self.config.goal_dropout
            loss = self.model.loss(self.batch, self.z0, drop_goal=drop)
        else:
            loss = self.model.loss(self.batch, self.z0)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.model.parameters(), self.clip)
        self.opt.step()
        self.sched.step()
        return float(loss.detach())


def bench_training(args: argparse.Namespace, arrays: dict[str, np.ndarray], z: np.ndarray
                   ) -> dict[str, TrainJob]:
    torch.set_num_threads(args.train_threads)
    paper, _ = preset("paper")
    demo, _ = preset("demo")
    rows = slice(0, args.batch)
    z0 = torch.from_numpy(z[rows])
    full = scene_batch(arrays, rows, paper.goal, paper.num_map_polylines)
    jobs = {}
    for name, cfg in (("paper", paper), ("paper, dropout=0", replace(paper, dropout=0.0)),
                      ("demo preset", demo)):
        torch.manual_seed(0)
        batch = full if cfg.num_map_polylines == paper.num_map_polylines else \
            scene_batch(arrays, rows, cfg.goal, cfg.num_map_polylines)
        jobs[name] = TrainJob(name, LatentDiffusion(cfg), cfg, batch, z0)
    target = parameter_count(jobs["paper"].model)
    d_feat = PlainMLP.features(full).shape[1]
    hidden = plain_hidden(target, d_feat + paper.latent_dim + paper.time_dim, paper.latent_dim)
    torch.manual_seed(0)
    jobs["plain MLP"] = TrainJob(f"plain MLP ({d_feat} features, hidden {hidden})",
                                 PlainMLP(d_feat, hidden, paper), paper, full, z0)
    for r in range(args.warmup + args.steps):
        for job in jobs.values():
            if r == 0:
                job.flops = flops_of(job.step)
            elif r < args.warmup:
                job.step()
            else:
                w, c = timed(job.step)
                job.times.wall.append(w)
                job.times.cpu.append(c)
    return jobs


def print_training(jobs: dict[str, TrainJob], args: argparse.Namespace) -> float:
    print(f"## 1. Training: batch {args.batch}, {args.train_threads} threads, full optimiser steps "
          f"(median of {args.steps} after {args.warmup} warm-up, interleaved; {load_average()})\n")
    print("| model | params | encoder | denoiser | GFLOP/step | step (s) | samples/s | GFLOP/s "
          "| CPU busy | vs paper |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    base = jobs["paper"].times.median
    for job in jobs.values():
        m, t = job.model, job.times.median
        enc = f"{parameter_count(m.encoder):,}" if hasattr(m, "encoder") else "-"
        den = f"{parameter_count(m.denoiser):,}" if hasattr(m, "denoiser") else "-"
        print(f"| {job.name} | {parameter_count(m):,} | {enc} | {den} | {job.flops / 1e9:.1f} "
              f"| {t:.3f} | {args.batch / t:,.1f} | {job.flops / 1e9 / t:.1f} "
              f"| {job.times.busy:.2f} "
              f"| {base / t:.2f}x |")
    ours, plain = args.batch / base, args.batch / jobs["plain MLP"].times.median
    nodrop = jobs["paper, dropout=0"].times.median
    flop_ratio = jobs["paper"].flops / jobs["plain MLP"].flops
    print(f"\nours / plain MLP of its size: {ours / plain:.4f} (the plain MLP is "
          f"{plain / ours:,.0f}x faster; it does {flop_ratio:,.0f}x fewer FLOPs per sample)")
    print(f"dropout costs {100 * (base - nodrop) / base:.1f} % of the paper model's step "
          f"({base:.3f} s with, {nodrop:.3f} s without)\n")
    return ours


# -- 2. data loading -----------------------------------------------------------------------------

def _loader_rate(dataset: SampleDataset, workers: int, batches: int, batch: int) -> Timed:
    """Seconds per batch of a shuffled DataLoader; the first includes creating the iterator
    (the workers' start: fork), so prefetching cannot make the rate look higher than it is."""
    loader = DataLoader(dataset, batch_size=batch, shuffle=True, num_workers=workers,
                        generator=torch.Generator().manual_seed(0))
    out = Timed([], [])
    t0, c0 = time.perf_counter(), time.process_time()
    it = iter(loader)
    for _ in range(batches):
        next(it)
        t1, c1 = time.perf_counter(), time.process_time()
        out.wall.append(t1 - t0)
        out.cpu.append(c1 - c0)
        t0, c0 = t1, c1
    del it
    return out


def _cold_rate(dataset: SampleDataset, items: int) -> Timed:
    rng = np.random.default_rng(0)
    out = Timed([], [])
    for i in rng.integers(0, len(dataset), items):
        def get(i: int = int(i)) -> None:
            dataset._cache.clear()  # noqa: SLF001 - every array misses (store >> chunk)
            dataset[i]
        w, c = timed(get)
        out.wall.append(w)
        out.cpu.append(c)
    return out


def _training_epoch(data: SplitData, cfg: ModelConfig, batch_size: int) -> Timed:
    """One epoch of Trainer._batch from a fresh MapReader: seconds per batch."""
    order = BatchOrder(data, batch_size, seed=0)
    reader = MapReader(data)
    out = Timed([], [])
    for step in range(order.steps_per_epoch):
        def batch(step: int = step) -> None:
            arrays = batch_arrays(data, order.batch(step), reader)
            scene_batch(arrays, slice(None), cfg.goal, cfg.num_map_polylines)
            {k: torch.from_numpy(arrays[k]) for k in ("z_norm", "future", "future_valid")}
        w, c = timed(batch)
        out.wall.append(w)
        out.cpu.append(c)
    return out


def bench_loaders(args: argparse.Namespace, store: Path, z: np.ndarray, model_rate: float
                  ) -> list[tuple[str, float, str]]:
    torch.set_num_threads(2)
    paper, _ = preset("paper")
    group = zarr.open_group(str(store), mode="r")
    n = int(group["future"].shape[0])
    rows: list[tuple[str, float, str]] = []   # (loader, samples/s, note)
    ds = SampleDataset(store, names=TRAIN_READS)
    for workers in (0, 2):
        if workers > args.max_workers:
            continue
        t = _loader_rate(ds, workers, args.loader_batches, args.batch)
        rows.append((f"SampleDataset, shuffled DataLoader, {workers} workers",
                     args.batch * len(t.wall) / sum(t.wall), f"{len(t.wall)} batches"))
    t = _cold_rate(SampleDataset(store, names=TRAIN_READS, return_index=False), args.cold_items)
    rows.append(("SampleDataset, every array misses (shuffled, store >> chunks)",
                 len(t.wall) / sum(t.wall), f"{len(t.wall)} items, in-process"))
    for label, limit in (("map in memory", 4 << 30), ("map streamed", 0)):
        t0 = time.perf_counter()
        data = load_split_data(group, z, np.ones(n, bool), paper.num_map_polylines, limit)
        w = time.perf_counter() - t0
        assert (data.map_in_memory is not None) == (limit > 0)
        t = _training_epoch(data, paper, args.batch)
        rows.append((f"training path (models.data), {label}",
                     args.batch * len(t.wall) / sum(t.wall),
                     f"1 epoch, {len(t.wall)} batches; load_split_data {w:.2f} s"))
    print(f"## 2. Data loading: batches of {args.batch}, {n:,} samples, 2 threads "
          f"({load_average()})\n")
    print("| loader | samples/s | ms per batch | loader / paper training | notes |")
    print("|---|---:|---:|---:|---|")
    for name, rate, note in rows:
        print(f"| {name} | {rate:,.0f} | {1e3 * args.batch / rate:,.1f} "
              f"| {rate / model_rate:,.1f}x "
              f"| {note} |")
    print()
    return rows


# -- 3. sampling ---------------------------------------------------------------------------------

def denoiser_macs_per_row(cfg: ModelConfig) -> int:
    h = cfg.denoiser_hidden
    return cfg.latent_dim * h + h * h * (cfg.denoiser_layers - 1) + h * cfg.latent_dim


def encoder_flops(model: LatentDiffusion, batch: dict[str, Tensor]) -> int:
    """Counted in train mode: the same matmuls, and no fused eval-only kernel that the counter
    would not see (as nn.TransformerEncoder's fast path is)."""
    model.encoder.train()
    with torch.no_grad():
        f = flops_of(lambda: model.encoder(batch))
    model.eval()
    return f


def bench_sampling(args: argparse.Namespace, arrays: dict[str, np.ndarray],
                   codec: TrajectoryCodec) -> dict[str, float]:
    torch.set_num_threads(1)
    cfg, _ = preset("paper")
    torch.manual_seed(0)
    planner = Planner(LatentDiffusion(cfg), TorchTrajectoryCodec.from_codec(codec))
    model = planner.model
    k, steps = args.k, args.num_steps
    one = scene_batch(arrays, slice(0, 1), cfg.goal, cfg.num_map_polylines)
    enc_flops = encoder_flops(model, one)
    den_flops = steps * k * 2 * denoiser_macs_per_row(cfg)
    per_scene = den_flops + enc_flops
    print(f"## 3. Sampling: DDIM K = {k}, N = {steps}, paper architecture (untrained), 1 thread "
          f"({load_average()})\n")
    print(f"FLOPs per scene: denoiser {den_flops / 1e9:.3f} G (N K 2 x "
          f"{denoiser_macs_per_row(cfg):,} MACs per row) + encoder {enc_flops / 1e9:.3f} G "
          f"= {per_scene / 1e9:.3f} G\n")
    print("| call | scenes B | runs | ms per call | ms per scene | scenes/s | GFLOP/s | CPU busy |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")

    def row(name: str, b: int, t: Timed, flops: float) -> None:
        s = t.median
        print(f"| {name} | {b} | {len(t.wall)} | {1e3 * s:,.1f} | {1e3 * s / b:,.2f} "
              f"| {b / s:,.1f} | {flops * b / s / 1e9:.1f} | {t.busy:.2f} |", flush=True)

    with torch.no_grad():
        row("encoder", 1, repeat(lambda: model.encoder(one), args.latency_repeats, 3), enc_flops)
    row("sample_latents", 1, repeat(lambda: planner.sample_latents(one, k, steps),
                                    args.latency_repeats, 3), per_scene)
    latency = repeat(lambda: planner.sample(one, k, steps), args.latency_repeats, 3)
    row("sample (latency)", 1, latency, per_scene)
    out = {"latency_s": latency.median}
    for b in args.batch_scenes:
        batch = scene_batch(arrays, slice(0, b), cfg.goal, cfg.num_map_polylines)
        t = repeat(lambda: planner.sample(batch, k, steps), args.batch_repeats, 0,
                   args.batch_budget)
        row("sample", b, t, per_scene)
        out[f"scenes_per_s_{b}"] = b / t.median
    print()
    out["flops_per_scene"] = per_scene
    return out


# -- 4. evaluation -------------------------------------------------------------------------------

def bench_eval(args: argparse.Namespace, arrays: dict[str, np.ndarray], codec: TrajectoryCodec,
               sampling: dict[str, float]) -> None:
    torch.set_num_threads(args.eval_threads)
    cfg, _ = preset("paper")
    torch.manual_seed(0)
    planner = Planner(LatentDiffusion(cfg), TorchTrajectoryCodec.from_codec(codec))
    n = min(args.eval_scenes, len(arrays["future"]))
    sub = {name: a[:n] for name, a in arrays.items()}
    ks = sorted({args.k, min(6, args.k)}, reverse=True)
    predict = diffusion_predict(planner, args.k, args.num_steps, seed=0)
    bs = 64
    planner.sample(scene_batch(sub, slice(0, 2), cfg.goal, cfg.num_map_polylines), 2, 2)  # warm
    runs, predict_s, busy = [], [], []
    for _ in range(args.eval_repeats):
        w, c = timed(lambda: predict_s.append(
            evaluate(predict, sub, cfg.goal, cfg.num_map_polylines, ks, bs)[1].sum()))
        runs.append(w)
        busy.append(c / w)
    wall, pred = statistics.median(runs), statistics.median(predict_s)
    mb = min(bs, n)                      # the metrics' batch: at most the scenes there are
    fake = np.zeros((mb, args.k, 80, 2))
    metric_s = repeat(lambda: score(fake, sub, slice(0, mb), ks), 3).median
    print(f"## 4. Evaluation: models.evaluation.evaluate, K = {args.k}, N = {args.num_steps}, "
          f"batch_scenes = {bs}, {n} scenes, metrics for K in {tuple(ks)}, "
          f"{args.eval_threads} threads "
          f"(median of {len(runs)} runs; CPU busy {statistics.median(busy):.2f}; "
          f"{load_average()})\n")
    print("| what | scenes/s | ms per scene | GFLOP/s |")
    print("|---|---:|---:|---:|")
    fps = sampling["flops_per_scene"]
    print(f"| predict (Planner.sample, batches of {bs}) | {n / pred:,.1f} | {1e3 * pred / n:,.2f} "
          f"| {fps * n / pred / 1e9:.1f} |")
    print(f"| metrics alone (score, batch of {mb}) | {mb / metric_s:,.0f} "
          f"| {1e3 * metric_s / mb:.3f} | - |")
    print(f"| evaluate end to end (predict + batching + metrics) | {n / wall:,.1f} "
          f"| {1e3 * wall / n:,.2f} | {fps * n / wall / 1e9:.1f} |")
    print(f"| beside: latency of 1 scene, 1 thread | {1 / sampling['latency_s']:,.1f} "
          f"| {1e3 * sampling['latency_s']:,.2f} | {fps / sampling['latency_s'] / 1e9:.1f} |\n")


# -- main ----------------------------------------------------------------------------------------

def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--quick", action="store_true",
                    help="about 1 minute: fewer steps, repeats, scenes and a smaller store")
    ap.add_argument("--batch", type=int, default=BATCH,
                    help="training and data-loading batch size")
    ap.add_argument("--steps", type=int, default=5, help="timed training steps per model")
    ap.add_argument("--warmup", type=int, default=2, help="warm-up training steps per model")
    ap.add_argument("--store-samples", type=int, default=4096,
                    help="samples in the synthetic store")
    ap.add_argument("--store", type=Path, default=None,
                    help="use this samples.zarr/<split> group instead of a synthetic store")
    ap.add_argument("--loader-batches", type=int, default=5,
                    help="DataLoader batches timed (the first included)")
    ap.add_argument("--max-workers", type=int, default=2, help="largest DataLoader num_workers")
    ap.add_argument("--cold-items", type=int, default=64,
                    help="SampleDataset items read with every array missing its cache")
    ap.add_argument("--k", type=int, default=20, help="samples per scene K")
    ap.add_argument("--num-steps", type=int, default=100, help="DDIM steps N")
    ap.add_argument("--latency-repeats", type=int, default=30,
                    help="timed 1-scene sampling calls (median)")
    ap.add_argument("--batch-scenes", type=int, nargs="+", default=[16, 64, 256],
                    help="scene batch sizes B of the batched sampling rows")
    ap.add_argument("--batch-repeats", type=int, default=3,
                    help="timed runs per batch size (median)")
    ap.add_argument("--batch-budget", type=float, default=15.0,
                    help="seconds of timed runs per batch size (at least one run)")
    ap.add_argument("--eval-scenes", type=int, default=128, help="scenes evaluated")
    ap.add_argument("--eval-repeats", type=int, default=1, help="evaluation runs (median)")
    ap.add_argument("--train-threads", type=int, default=2, help="torch threads of section 1")
    ap.add_argument("--eval-threads", type=int, default=2, help="torch threads of section 4")
    args = ap.parse_args()
    if args.quick:
        args.steps, args.warmup, args.store_samples = 2, 1, 1024
        args.loader_batches, args.cold_items, args.latency_repeats = 2, 32, 7
        args.batch_scenes, args.batch_repeats, args.batch_budget = [16, 64], 1, 5.0
        args.eval_scenes = 64

    t_start = time.perf_counter()
    print(f"# bench_models: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"torch {torch.__version__}, numpy {np.__version__}, zarr {zarr.__version__}; "
          f"load average {os.getloadavg()[0]:.2f} at the start\n")
    with tempfile.TemporaryDirectory() as tmp:
        store = args.store
        t = time.perf_counter()
        if store is None:
            arrays = synthetic_arrays(args.store_samples, seed=0)
            store = Path(tmp) / "samples.zarr" / "training"
            write_store(store, arrays)
            n = args.store_samples
            raw = sum(a.nbytes for a in arrays.values())
            print(f"synthetic store: {n:,} samples, {store_bytes(store) / n:,.0f} bytes/sample "
                  f"stored ({raw / n:,.0f} raw; map chunks of "
                  f"{chunk_rows((64, 10, 17), np.float32)} samples), made in "
                  f"{time.perf_counter() - t:.1f} s")
        else:
            g = zarr.open_group(str(store), mode="r")
            arrays = {name: np.asarray(g[name][...]) for name in g.array_keys()}
            n = len(arrays["future"])
            print(f"store {store}: {n:,} samples, "
                  f"{store_bytes(store) / n:,.0f} bytes/sample stored")
        if n < args.batch:
            raise SystemExit(f"the store needs at least {args.batch} samples (--batch), it "
                             f"has {n}")
        codec = fit_codec_arrays(arrays["future"].astype(np.float64), arrays["future_valid"])
        z = np.clip(codec.encode(arrays["future"].astype(np.float64)), -1, 1).astype(np.float32)
        print()

        jobs = bench_training(args, arrays, z)
        model_rate = print_training(jobs, args)
        loaders = bench_loaders(args, store, z, model_rate)
        sampling = bench_sampling(args, arrays, codec)
        bench_eval(args, arrays, codec, sampling)

    lat = 1e3 * sampling["latency_s"]
    print("## Targets\n")
    print(f"- sampling latency, 1 scene, K = {args.k}, N = {args.num_steps}, 1 thread: "
          f"{lat:.1f} ms (target <= 85 ms: {'met' if lat <= 85 else 'NOT met'})")
    for name, rate, _ in loaders:
        ratio = rate / model_rate
        print(f"- {name}: {ratio:,.1f}x the paper model's {model_rate:.1f} training samples/s "
              f"(target >= 5x: {'met' if ratio >= 5 else 'NOT met'})")
    print(f"\n# done in {time.perf_counter() - t_start:.0f} s; {load_average()} at the end (it counts "
          f"this run's own threads; above ~2 on this {os.cpu_count()}-core machine, other "
          f"processes shared the cores: see the CPU busy columns)")


if __name__ == "__main__":
    main()

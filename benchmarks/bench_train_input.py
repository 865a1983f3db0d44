"""Input-path benchmark: samples/s the training input path delivers per process, map in memory
and streamed, against what one accelerator consumes.

    python benchmarks/bench_train_input.py [--store-samples 8192] [--epochs 1] [--device cpu]
                                           [--path current|legacy] [--threads 1]

The store is synthetic with the features stage's layout (benchmarks/_model_inputs.py: 64
polylines x 10 points x 17 channels, 16 agents, Blosc zstd-5 + shuffle, map chunks of 64
samples), or `--store DIR` (an existing samples.zarr/<split> group). Batches of 256 (`--batch`) over
`--epochs` epochs from a fresh reader (a streamed epoch decompresses every map chunk once).

Paths:
- current: what models.train.Trainer consumes: models.data.InputPipeline (the step's global
  batch, this process's rows, trimmed to the global batch's used entity slots), tensors on
  `--device` (pinned host memory + non_blocking copies on CUDA). Three loops: (1) batches
  made in the consumer's thread and nothing else (what one process's input path delivers);
  (2) the same, the consumer then "computing" each step for the time the accelerator below
  would take (a sleep, which releases the GIL as waiting for a GPU does); (3) as (2) with
  the background prefetch thread (models.prefetch.Prefetcher, `--depth` batches ahead):
  (3) against (2) shows how much of batch assembly the thread hides.
- legacy: the path before issue 21 (BatchOrder -> MapReader.read -> batch_arrays ->
  scene_batch + target tensors, synchronously). It only uses interfaces that older trees
  have, so `PYTHONPATH=/path/to/old/tree python benchmarks/bench_train_input.py --path
  legacy` measures an older tree.

The current path also runs with the map spilled: above the memory bound, decompressed once
into an unlinked uncompressed local file (`load_split_data(spill_dir=...)`, the train
stage's `train.map_spill_dir`) and read through the page cache; here the file fits the page
cache, so this is the rate of a spill the OS keeps in memory (one larger than memory reads
from the disk: bounded by its random-read bandwidth, 43.5 KB per sample).

Also printed: the store's raw map decompression rate (every map chunk read once, the
decompression threads as set by `--threads`), the streamed path's ceiling.

What an accelerator consumes: FLOPs per training sample of the paper model, counted with
torch.utils.flop_counter (matmuls and convolutions, forward + backward) on one batch, divided
by an assumed sustained rate: `--accel-tflops` (default 100 TFLOP/s: about a tenth of an
H100 SXM's dense bf16 peak of 989 TFLOP/s; the model's matmuls are small, d_model 256, so a
low utilisation is the realistic case; an assumption, not a measurement). The input path of
each process must deliver that many samples/s to keep its GPU busy.
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import zarr

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _cli import parser  # noqa: E402
from _model_inputs import BATCH, synthetic_arrays, write_store  # noqa: E402

from models.config import preset  # noqa: E402
from models.data import BatchOrder, MapReader, batch_arrays, load_split_data  # noqa: E402
from models.inputs import scene_batch  # noqa: E402


def legacy_epochs(data, cfg, epochs: int, batch_size: int) -> list[float]:
    order = BatchOrder(data, batch_size, seed=0)
    reader = MapReader(data)
    times = []
    for step in range(epochs * order.steps_per_epoch):
        t0 = time.perf_counter()
        arrays = batch_arrays(data, order.batch(step), reader)
        scene_batch(arrays, slice(None), cfg.goal, cfg.num_map_polylines)
        {k: torch.from_numpy(arrays[k]) for k in ("z_norm", "future", "future_valid")}
        times.append(time.perf_counter() - t0)
    return times


def current_epochs(data, cfg, epochs: int, device: torch.device, depth: int,
                   compute_s: float = 0.0, batch_size: int = BATCH) -> list[float]:
    """Seconds per step of a loop that takes each batch (to `device`) and then "computes" for
    `compute_s` (a sleep: the GIL released, as while a GPU runs the step)."""
    from models.data import InputPipeline
    from models.prefetch import Prefetcher

    order = BatchOrder(data, batch_size, seed=0)
    pipeline = InputPipeline(data, order, cfg, rank=0, world_size=1,
                             pin_memory=device.type == "cuda")
    steps = epochs * order.steps_per_epoch
    times = []
    with Prefetcher(pipeline.host_batch, 0, steps, depth) as prefetch:
        for step in range(steps):
            t0 = time.perf_counter()
            batch = prefetch.get(step).to(device)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
            if compute_s:
                time.sleep(compute_s)
            times.append(time.perf_counter() - t0)
            del batch
    return times


def decompress_rate(group: zarr.Group, p: int) -> float:
    m = group["map"]
    cl = int(m.chunks[0])
    t0 = time.perf_counter()
    for start in range(0, int(m.shape[0]), cl):
        np.asarray(m[start:start + cl, :p])
    return int(m.shape[0]) / (time.perf_counter() - t0)


def flops_per_sample(cfg, arrays: dict[str, np.ndarray], z: np.ndarray, batch_size: int
                     ) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    from models.networks import LatentDiffusion
    torch.manual_seed(0)
    model = LatentDiffusion(cfg)
    batch = scene_batch(arrays, slice(0, batch_size), cfg.goal, cfg.num_map_polylines)
    z0 = torch.from_numpy(z[:batch_size])
    with FlopCounterMode(display=False) as counter:
        model.loss(batch, z0).backward()
    return counter.get_total_flops() / batch_size


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--store-samples", type=int, default=8192,
                    help="samples in the synthetic store")
    ap.add_argument("--store", type=Path, default=None,
                    help="an existing samples.zarr/<split> group instead")
    ap.add_argument("--batch", type=int, default=BATCH, help="batch size")
    ap.add_argument("--epochs", type=int, default=1, help="epochs per run")
    ap.add_argument("--repeats", type=int, default=3, help="runs per path; medians reported")
    ap.add_argument("--path", choices=("current", "legacy"), default="current",
                    help="input path measured (see above)")
    ap.add_argument("--device", default="cpu", help="where the batches go (cpu, cuda)")
    ap.add_argument("--depth", type=int, default=4, help="prefetch depth (current path)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads and Blosc decompression threads")
    ap.add_argument("--accel-tflops", type=float, default=100.0,
                    help="assumed sustained accelerator TFLOP/s (see above)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    paper, _ = preset("paper")
    print(f"# bench_train_input: {os.cpu_count()} CPUs, torch {torch.__version__}, zarr "
          f"{zarr.__version__}, path {args.path}, device {device}, {args.threads} thread(s); "
          f"load average {os.getloadavg()[0]:.2f}\n")
    with tempfile.TemporaryDirectory() as tmp:
        if args.store is None:
            arrays = synthetic_arrays(args.store_samples, seed=0)
            store = Path(tmp) / "samples.zarr" / "training"
            write_store(store, arrays)
        else:
            store = args.store
            g = zarr.open_group(str(store), mode="r")
            arrays = {n: np.asarray(g[n][...]) for n in g.array_keys()}
        group = zarr.open_group(str(store), mode="r")
        n = len(arrays["future"])
        z = np.clip(np.random.default_rng(0).normal(0, 0.3, (n, 16)), -1, 1).astype(np.float32)
        fps = flops_per_sample(paper, arrays, z, args.batch)
        need = args.accel_tflops * 1e12 / fps
        step_s = args.batch / need          # what the accelerator takes per batch
        rows = []
        kinds = [("map in memory", 64 << 30, None), ("map streamed", 0, None)]
        if args.path == "current":
            kinds.append(("map spilled to a local file", 0, tmp))
        for label, limit, spill in kinds:
            extra = {} if spill is None else {"spill_dir": spill}
            data = load_split_data(group, z, np.ones(n, bool), paper.num_map_polylines,
                                   memory_limit_bytes=limit, **extra)
            runs: dict[str, list[float]] = {}
            for _ in range(args.repeats):
                if args.path == "legacy":
                    t = legacy_epochs(data, paper, args.epochs, args.batch)
                    runs.setdefault(f"legacy, {label}", []).append(args.batch * len(t) / sum(t))
                    continue
                for name, depth, compute in (
                        (f"current, {label}, no thread", 0, 0.0),
                        (f"current, {label}, + {1e3 * step_s:.1f} ms compute, no prefetch",
                         0, step_s),
                        (f"current, {label}, + {1e3 * step_s:.1f} ms compute, prefetch "
                         f"{args.depth}", args.depth, step_s)):
                    t = current_epochs(data, paper, args.epochs, device, depth, compute,
                                       args.batch)
                    runs.setdefault(name, []).append(args.batch * len(t) / sum(t))
            rows += [(k, statistics.median(v), v) for k, v in runs.items()]
        raw = decompress_rate(group, paper.num_map_polylines or 64)
    print(f"store: {n:,} samples; map decompression alone: {raw:,.0f} samples/s\n")
    print(f"paper model: {fps / 1e6:,.1f} MFLOP per training sample (forward + backward); "
          f"an accelerator at {args.accel_tflops:g} TFLOP/s sustained consumes "
          f"{need:,.0f} samples/s\n")
    print("| input path | samples/s (median) | runs | / accelerator need |")
    print("|---|---:|---|---:|")
    for label, rate, rates in rows:
        print(f"| {label} | {rate:,.0f} | "
              f"{', '.join(f'{r:,.0f}' for r in rates)} | {rate / need:.2f}x |")


if __name__ == "__main__":
    main()

"""Training samples/s with torch.distributed: 2 gloo ranks (torchrun) against 1 process, on
the same machine, at the same global batch.

    python benchmarks/bench_train_ddp.py [--preset demo] [--steps 30] [--batch 256]
                                         [--store-samples 4096] [--device cpu|cuda]

Runs models.train.Trainer end to end (input pipeline + prefetch thread, forward, backward,
DDP gradient average, AdamW, EMA on rank 0) on a synthetic store with the features stage's
layout (benchmarks/_model_inputs.py), map in memory, for `--steps` steps, and reads the
samples/s of its metric lines (every 5 steps; the first line, which holds start-up, is
dropped; median over the rest of `--rounds` interleaved runs). Configurations:

- 1 process, 1 thread;  1 process, 2 threads;  2 ranks x 1 thread (torchrun --standalone).

On a 2-core CPU, 2 ranks cannot be 2x one process with 2 threads: both use the same two
cores (the 2-thread process already runs its matmuls on both), and the ranks add work a
single process does not do: the gradient all-reduce (gloo over loopback TCP, the model's
parameters in float32 every step), each rank drawing the dropout masks and noise of the
*global* batch (models.draws: the price of draws that do not depend on the split), and each
rank's own Python, optimiser step and input pipeline. Against 1 process with 1 thread the
ideal is 2x. With `--device cuda` and N GPUs, use --nproc N (NCCL).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from _cli import parser  # noqa: E402


def train_once(store: Path, out: Path, args: argparse.Namespace) -> None:
    """One run (this process, or this rank under torchrun); rank 0 writes out/rates.json."""
    import numpy as np
    import torch
    import zarr

    from latent.fit import fit_codec_arrays
    from latent.torch_codec import TorchTrajectoryCodec
    from models import distributed
    from models.config import preset
    from models.data import load_split_data
    from models.inputs import input_statistics
    from models.networks import InputShapes, build_model
    from models.train import Trainer

    torch.set_num_threads(args.threads)
    place, device = distributed.init(distributed.from_env(), torch.device(args.device), 300)
    mcfg, tcfg = preset(args.preset)
    tcfg = replace(tcfg, steps=args.steps, batch_size=args.batch, log_every=5,
                   val_every=10 ** 9, checkpoint_every=10 ** 9, precision=args.precision)
    group = zarr.open_group(str(store), mode="r")
    arrays = {k: np.asarray(group[k][...]) for k in ("future", "future_valid")}
    codec = fit_codec_arrays(arrays["future"].astype(np.float64), arrays["future_valid"])
    z = np.clip(codec.encode(arrays["future"].astype(np.float64)), -1, 1).astype(np.float32)
    n = len(z)
    data = load_split_data(group, z, np.ones(n, bool), mcfg.num_map_polylines, 64 << 30)
    stats = input_statistics(data.small | {"map": data.map_in_memory[0],
                                           "map_valid": data.map_in_memory[1]},
                             mcfg.goal, mcfg.num_map_polylines)
    torch.manual_seed(0)
    model = build_model(mcfg, InputShapes(), stats, (codec.isotropic.min, codec.isotropic.max),
                        codec.metres_per_unit())
    trainer = Trainer(model, mcfg, tcfg, data, None, out / f"ckpt{place.world_size}",
                      TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64),
                      InputShapes(), {}, args.preset, device, place=place,
                      compile_model=args.compile)
    result = trainer.run()
    if place.is_main:
        rates = [r["samples_per_s"] for r in result.history[1:]]
        (out / "rates.json").write_text(json.dumps(rates))
    distributed.shutdown()


def run(cmd: list[str], threads: int, out: Path) -> list[float]:
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    (out / "rates.json").unlink(missing_ok=True)
    for old in out.glob("ckpt*"):          # a fresh run each time, not a resume
        shutil.rmtree(old)
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
    return json.loads((out / "rates.json").read_text())


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--preset", default="demo", help="train.preset of the model")
    ap.add_argument("--steps", type=int, default=30,
                    help="training steps per run (a metric line every 5)")
    ap.add_argument("--batch", type=int, default=256, help="global batch size")
    ap.add_argument("--store-samples", type=int, default=4096,
                    help="samples in the synthetic store")
    ap.add_argument("--device", default="cpu", help="cpu or cuda")
    ap.add_argument("--precision", default="auto", help="train.precision")
    ap.add_argument("--compile", action="store_true", help="torch.compile the model")
    ap.add_argument("--single-threads", type=int, nargs="*", default=[1, 2],
                    help="thread counts of the 1-process runs (CPU; none: only the "
                         "distributed run)")
    ap.add_argument("--nproc", type=int, default=2, help="ranks of the distributed run")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds of the runs")
    ap.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--worker", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        train_once(*args.worker, args)
        return
    from _model_inputs import synthetic_arrays, write_store

    with tempfile.TemporaryDirectory() as tmp:
        store, out = Path(tmp) / "samples.zarr" / "training", Path(tmp)
        write_store(store, synthetic_arrays(args.store_samples, seed=0))
        common = ["--preset", args.preset, "--steps", str(args.steps), "--batch",
                  str(args.batch), "--device", args.device, "--precision", args.precision,
                  *(["--compile"] if args.compile else []), "--worker", str(store), str(out)]
        me = [sys.executable, str(Path(__file__).resolve())]
        single = [(1, 1)] if args.device == "cuda" else [(1, t) for t in args.single_threads]
        configs = single + [(args.nproc, 1)]
        got: dict[tuple[int, int], list[float]] = {c: [] for c in configs}
        for r in range(args.rounds):      # interleaved, alternating order: load drifts
            for procs, threads in (configs if r % 2 == 0 else configs[::-1]):
                if procs == 1:
                    cmd = [*me, "--threads", str(threads), *common]
                else:
                    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone",
                           "--nproc-per-node", str(procs), me[1], "--threads", "1", *common]
                got[(procs, threads)] += run(cmd, threads, out)
        rows = [(p, t, statistics.median(v), v) for (p, t), v in got.items()]
    print(f"# bench_train_ddp: {os.cpu_count()} CPUs, preset {args.preset}, global batch "
          f"{args.batch}, {args.steps} steps, device {args.device}; load average "
          f"{os.getloadavg()[0]:.2f} at the end\n")
    print("| processes x threads | samples/s (median) | per-5-step rates |")
    print("|---|---:|---|")
    for procs, threads, rate, rates in rows:
        print(f"| {procs} x {threads} | {rate:,.0f} | {', '.join(f'{r:,.0f}' for r in rates)} |")
    base = {(p, t): r for p, t, r, _ in rows}
    dist = base[(args.nproc, 1)]
    for key in sorted(k for k in base if k[0] == 1):
        print(f"\n{args.nproc} ranks / (1 process x {key[1]} thread(s)): "
              f"{dist / base[key]:.2f}x", end="")
    print()


if __name__ == "__main__":
    main()

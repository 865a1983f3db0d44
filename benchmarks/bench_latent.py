"""Benchmark of the latent stages: streamed fit time and memory, codec throughput.

    python benchmarks/bench_latent.py [--sizes 100000 1000000] [--chunk 65536] [--repeats 3]

Fit = the three streamed passes of ``latent.fit.fit_codec`` (isotropic min/max, PCA moments +
eigendecomposition, latent min/max) over chunks of ``--chunk`` rows of float32 synthetic
futures held in memory (as a decompressed store chunk would be); generating the data is not
timed. Peak memory of the fit is measured with ``tracemalloc`` in a separate run (numpy reports
its buffers to it), so it is the fit's own working memory, not the input. Throughput: encode
(metres -> z_norm) and decode (z_norm -> metres) of one batch, numpy float64 and torch CPU.
Every number is the median over ``--repeats`` runs.
"""

from __future__ import annotations

import os
import platform
import resource
import statistics
import time
import tracemalloc
from collections.abc import Callable

import numpy as np
import torch

from latent.arrays import iter_chunks
from latent.codec import TrajectoryCodec
from latent.fit import fit_codec, fit_latent_range, fit_pca_stream
from latent.isotropic import IsotropicConfig, fit_isotropic
from latent.synthetic import smooth_trajectories
from latent.torch_codec import TorchTrajectoryCodec

from _cli import parser


def make_data(n: int, seed: int = 0, block: int = 65536) -> np.ndarray:
    """``(n, 80, 2)`` float32 synthetic futures, generated block by block."""
    out = np.empty((n, 80, 2), dtype=np.float32)
    for i, start in enumerate(range(0, n, block)):
        stop = min(start + block, n)
        out[start:stop] = smooth_trajectories(stop - start, np.random.default_rng([seed, i]), noise_m=0.02)
    return out


def median_time(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_fit(
    data: np.ndarray, chunk: int, repeats: int, iso_config: IsotropicConfig
) -> tuple[list[float], float, TrajectoryCodec]:
    """Median seconds of [isotropic pass, PCA pass, latent-range pass, total], peak MiB, codec."""
    chunks = lambda: iter_chunks(data, None, chunk)  # noqa: E731
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        stats = fit_isotropic(chunks(), iso_config)
        t1 = time.perf_counter()
        basis = fit_pca_stream(chunks(), stats)
        t2 = time.perf_counter()
        fit_latent_range(chunks(), stats, basis)
        t3 = time.perf_counter()
        runs.append([t1 - t0, t2 - t1, t3 - t2, t3 - t0])
    medians = [statistics.median(r[i] for r in runs) for i in range(4)]
    tracemalloc.start()
    codec = fit_codec(chunks, iso_config)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return medians, peak / 2**20, codec


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000],
                    help="trajectories of each fit")
    ap.add_argument("--chunk", type=int, default=65536, help="rows per streamed chunk")
    ap.add_argument("--repeats", type=int, default=3, help="runs per number (median)")
    ap.add_argument("--batch", type=int, default=65536, help="codec throughput batch size")
    ap.add_argument("--robust", action="store_true", help="also time robust (0.1%%/99.9%% quantile) bounds")
    args = ap.parse_args()

    print(f"# bench_latent: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
          f"numpy {np.__version__}, torch {torch.__version__} ({torch.get_num_threads()} threads)")
    print(f"# fit: chunks of {args.chunk}, medians of {args.repeats} runs\n")
    print("| trajectories | bounds | isotropic pass (s) | PCA pass (s) | latent-range pass (s) | fit total (s) "
          "| trajectories/s | fit peak memory (MiB) | input (MiB) | k=16 variance kept |")
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    configs = [("min/max", IsotropicConfig())]
    if args.robust:
        configs.append(("quantile 0.1%/99.9%", IsotropicConfig(0.001, 0.999)))
    codec = None
    for n in args.sizes:
        data = make_data(n)
        for label, cfg in configs:
            (t_iso, t_pca, t_range, total), peak_mib, c = bench_fit(data, args.chunk, args.repeats, cfg)
            codec = codec if cfg.robust else c
            print(f"| {n:,} | {label} | {t_iso:.2f} | {t_pca:.2f} | {t_range:.2f} | {total:.2f} | {n / total:,.0f} "
                  f"| {peak_mib:.0f} | {data.nbytes / 2**20:.0f} | {c.pca.cumulative_explained_variance_ratio(16):.7f} |",
                  flush=True)
        del data
    assert codec is not None

    x = make_data(args.batch, seed=1)
    z = codec.encode(x)
    print(f"\n# codec throughput, batch of {args.batch}, medians of {max(args.repeats, 5)} runs\n")
    print("| backend | encode (traj/s) | decode (traj/s) |")
    print("|---|---:|---:|")
    reps = max(args.repeats, 5)
    enc = median_time(lambda: codec.encode(x), reps)
    dec = median_time(lambda: codec.decode(z), reps)
    print(f"| numpy float64 | {args.batch / enc:,.0f} | {args.batch / dec:,.0f} |")
    for dtype in (torch.float32, torch.float64):
        m = TorchTrajectoryCodec.from_codec(codec, dtype=dtype)
        xt = torch.as_tensor(x, dtype=dtype)
        zt = torch.as_tensor(z, dtype=dtype)
        with torch.no_grad():
            m.encode(xt), m.decode(zt)  # warm-up
            enc = median_time(lambda: m.encode(xt), reps)
            dec = median_time(lambda: m.decode(zt), reps)
        print(f"| torch CPU {str(dtype).removeprefix('torch.')} | {args.batch / enc:,.0f} | {args.batch / dec:,.0f} |")
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\n# process max RSS {rss:.0f} MiB (includes the in-memory input arrays)")


if __name__ == "__main__":
    main()

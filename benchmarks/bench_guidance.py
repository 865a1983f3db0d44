"""Cost-guided sampling latency: ms per scene, batched, guided vs unguided (CPU).

    python benchmarks/bench_guidance.py                 # demo and paper model sizes
    python benchmarks/bench_guidance.py --sizes demo --repeats 3 --scenes 16
    python benchmarks/bench_guidance.py --features ART/features/<fp>   # a store's scenes
    python benchmarks/bench_guidance.py --features ART/features/<fp> --model ART/train/<fp>/best.pt

For each model size (the `demo` and `paper` presets' architectures, untrained: the time does
not depend on the weights) one batch of `--scenes` synthetic scenes (benchmarks/_model_inputs:
16 agents, 64 map polylines, as the store; lanes only, so the off-road cost takes the lane
rule; `--features` takes the first scenes of a features artifact's split instead, e.g. one
built with road edges in its map, whose off-road cost is the road-edge rule; `--model`
samples with a trained checkpoint and its codec instead of the presets, so that with its
store's `--features` and `--threads 2` it times what the evaluate stage runs) is sampled with
K = 20, DDIM N = 100, unguided and
with the default `models.guidance.GuidanceConfig` (its costs and schedule: the ones evaluate
uses), alternately, `--repeats` times each. Printed: the median ms per scene of each and the
ratio of the medians (the target: guided <= 2x unguided), plus the median of the per-pair
ratios (each guided run divided by the unguided run beside it; robust to a machine whose load
changes), and the time of one guidance evaluation (decode, costs, gradient) against one
denoiser step.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _cli import parser  # noqa: E402
from _model_inputs import synthetic_arrays  # noqa: E402
from _timing import load_average  # noqa: E402

from latent.fit import fit_codec_arrays  # noqa: E402
from latent.torch_codec import TorchTrajectoryCodec  # noqa: E402
from models.config import preset  # noqa: E402
from features.config import FeatureConfig  # noqa: E402
from models.guidance import GuidanceConfig, goal_steps  # noqa: E402
from features.dataset import load_split  # noqa: E402
from models.inputs import SCENE_ARRAYS, scene_batch  # noqa: E402
from models.networks import LatentDiffusion  # noqa: E402
from models.planner import Planner  # noqa: E402


def store_arrays(features: Path, split: str, n: int) -> dict[str, np.ndarray]:
    """The first n samples of a features artifact's split: the arrays sampling and the
    guidance costs read, and the futures the codec is fitted on."""
    names = SCENE_ARRAYS + ("future", "future_valid")
    arrays = load_split(features / "samples.zarr" / split, names)
    if len(arrays["future"]) < n:
        sys.exit(f"{features}: {split} holds {len(arrays['future'])} samples, --scenes {n}")
    return {name: value[:max(n, 256)] for name, value in arrays.items()}


def _time(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def bench_size(name: str, arrays: dict[str, np.ndarray], codec: TorchTrajectoryCodec,
               args: argparse.Namespace) -> dict[str, float]:
    """One row: `name` a preset (an untrained model of its architecture, the given codec)
    or, with --model, the checkpoint (its own model and codec)."""
    if args.model is None:
        cfg, _ = preset(name)
        torch.manual_seed(0)
        planner = Planner(LatentDiffusion(cfg), codec)
    else:
        planner = Planner.from_checkpoint(args.model)
        cfg = planner.model.config
    rows = slice(0, args.scenes)
    batch = scene_batch(arrays, rows, cfg.goal, cfg.num_map_polylines)
    scene = scene_batch(arrays, rows, cfg.goal, 0)     # the costs see every stored polyline
    guidance = args.guidance
    steps = goal_steps(cfg.goal, FeatureConfig())   # the synthetic store's layout
    terms = guidance.terms(scene, steps)

    def plain() -> None:
        planner.sample(batch, k=args.k, num_steps=args.num_steps, seed=0)

    def guided() -> None:
        planner.sample(batch, k=args.k, num_steps=args.num_steps, seed=0,
                       guidance=guidance.terms(scene, steps), guidance_schedule=guidance.schedule)

    plain(), guided()                                    # warm-up
    a, b = [], []
    for _ in range(args.repeats):
        a.append(_time(plain))
        b.append(_time(guided))
    # one guidance evaluation against one denoiser step on the same (B*K, 16) batch
    z = torch.zeros(args.scenes * args.k, cfg.latent_dim)
    with torch.no_grad():
        cond = planner.model.denoiser.condition(planner.model.encoder(batch)
                                                ).repeat_interleave(args.k, dim=0)
        bias = cond + planner.model.denoiser.time_bias(
            planner.model.time_embedding(torch.tensor([10])))
    den = statistics.median(_time(lambda: planner.model.denoiser.forward_conditioned(z, bias))
                            for _ in range(5))
    guide = statistics.median(
        _time(lambda: planner._guide(z, terms, guidance.schedule, args.scenes, args.k))
        for _ in range(5))
    per = 1e3 / args.scenes
    return {"unguided_ms": per * statistics.median(a), "guided_ms": per * statistics.median(b),
            "pair_ratio": statistics.median(y / x for x, y in zip(a, b)),
            "denoiser_step_ms": 1e3 * den, "guide_eval_ms": 1e3 * guide,
            "guided_steps": sum(guidance.schedule.active(i, args.num_steps)
                                for i in range(args.num_steps)) * guidance.schedule.inner_steps}


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--sizes", default="demo,paper", help="comma-separated presets")
    ap.add_argument("--scenes", type=int, default=64, help="scenes per batch (evaluate's 64)")
    ap.add_argument("--k", type=int, default=20, help="samples per scene")
    ap.add_argument("--num-steps", type=int, default=100, help="DDIM steps N")
    ap.add_argument("--repeats", type=int, default=5, help="timed runs of each (median)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--features", type=Path, default=None,
                    help="a features artifact (ART/features/<fp>) whose scenes to sample "
                         "(default: synthetic scenes)")
    ap.add_argument("--split", default="validation", help="its split, with --features")
    ap.add_argument("--model", type=Path, default=None,
                    help="a trained checkpoint (ART/train/<fp>/best.pt) to sample with instead "
                         "of the --sizes presets, e.g. with --features its store")
    ap.add_argument("--active-fraction", type=float, default=None,
                    help="override the schedule's share of guided steps")
    ap.add_argument("--inner-steps", type=int, default=None,
                    help="override the schedule's gradient steps per guided step")
    args = ap.parse_args()
    g = GuidanceConfig()
    overrides = {k: v for k, v in (("active_fraction", args.active_fraction),
                                   ("inner_steps", args.inner_steps)) if v is not None}
    args.guidance = replace(g, schedule=replace(g.schedule, **overrides))
    torch.set_num_threads(args.threads)
    arrays = (synthetic_arrays(max(args.scenes, 256), seed=0) if args.features is None
              else store_arrays(args.features, args.split, args.scenes))
    codec = TorchTrajectoryCodec.from_codec(
        fit_codec_arrays(arrays["future"].astype(np.float64), arrays["future_valid"]))
    g = args.guidance
    where = "synthetic scenes" if args.features is None else f"{args.features} {args.split}"
    print(f"## Guided sampling, {where}, {args.scenes} scenes x K = {args.k}, DDIM N = {args.num_steps}, "
          f"{args.threads} threads, {args.repeats} runs each ({load_average()})\n")
    print(f"guidance: {g}\n")
    print("| model | unguided ms/scene | guided ms/scene | ratio of medians | median pair "
          "ratio | denoiser step ms | guidance eval ms | guidance evals |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name in args.sizes.split(",") if args.model is None else ["checkpoint"]:
        r = bench_size(name, arrays, codec, args)
        print(f"| {name} | {r['unguided_ms']:.2f} | {r['guided_ms']:.2f} | "
              f"{r['guided_ms'] / r['unguided_ms']:.2f}x | {r['pair_ratio']:.2f}x | "
              f"{r['denoiser_step_ms']:.2f} | {r['guide_eval_ms']:.2f} | {r['guided_steps']} |",
              flush=True)


if __name__ == "__main__":
    main()

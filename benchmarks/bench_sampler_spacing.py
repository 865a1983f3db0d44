"""DDIM accuracy against the number of steps, by timestep spacing and z0 clipping, for a
trained route model: where the sampler sweep's trend comes from.

    python benchmarks/bench_sampler_spacing.py [--artifacts demo_out/artifacts] [--samples 200]

Takes the newest diffusion/route train artifact in the store (run `make demo` first), scores
K = 20 samples of the first `--samples` validation samples with DDIM for N in --steps, with
"trailing" (the default: the first step at t = T - 1) and "leading" spacing (the first step at
t = (N - 1) T // N), each with and without clipping the predicted z0 to [-1, 1]. Prints
minADE / minFDE (metres) and the first timestep.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from features.dataset import load_split
from models.checkpoint import load_checkpoint, restore_model
from models.evaluation import EVAL_ARRAYS, diffusion_predict, evaluate
from models.planner import Planner
from models.samplers import DDIMConfig, DDIMSampler
from pipelines.artifacts import ArtifactStore

from _cli import parser


def _route_model(store: ArtifactStore):
    hits = [m for m in store.list_stage("train") if m.config["model"]["model"] == "diffusion"
            and m.config["model"]["goal"] == "route"]
    if not hits:
        raise SystemExit(f"no diffusion/route train artifact in {store.root}: run `make demo`")
    return hits[-1]


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--artifacts", type=Path, default=Path("demo_out/artifacts"),
                    help="artifact store with a diffusion/route train artifact")
    ap.add_argument("--samples", type=int, default=200, help="first N validation samples")
    ap.add_argument("--steps", type=int, nargs="+", default=[10, 50, 100, 200],
                    help="DDIM step counts N")
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    store = ArtifactStore(args.artifacts)
    train = _route_model(store)
    features = store.resolve(f"features@{train.inputs['features']}")
    arrays = load_split(store.path("features", features.fingerprint) / "samples.zarr"
                        / "validation", EVAL_ARRAYS)
    arrays = {k: v[:args.samples] for k, v in arrays.items()}
    model, codec = restore_model(load_checkpoint(store.path("train", train.fingerprint)
                                                 / "best.pt"))
    ab = model.schedule.alphas_cumprod
    print(f"# {train.ref}, {len(arrays['future'])} validation samples, K = 20; "
          f"alpha_bar(T-1) = {float(ab[-1]):.3g}\n")
    print("| spacing | clip z0 | N | first t | minADE (m) | minFDE (m) |\n|---|---|---:|---:|---:|---:|")
    polylines = train.config["model"]["num_map_polylines"]
    for spacing in ("trailing", "leading"):
        for clip in (True, False):
            for n in args.steps:
                planner = Planner(model, codec)
                planner.sampler = DDIMSampler(ab, DDIMConfig(
                    clip_sample=clip, timestep_spacing=spacing,
                    prediction=model.config.prediction, clip_range=model.config.latent_scale))
                metrics, _, _ = evaluate(diffusion_predict(planner, 20, n, 0), arrays, "route",
                                         polylines, [20], 64)
                first = int(planner.sampler.timesteps[0])
                print(f"| {spacing} | {clip} | {n} | {first} | "
                      f"{np.nanmean(metrics[20]['min_ade']):.3f} | "
                      f"{np.nanmean(metrics[20]['min_fde']):.3f} |")


if __name__ == "__main__":
    main()

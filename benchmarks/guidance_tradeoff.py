"""The guidance trade-off of `pipelines run evaluate --set evaluate.experiment=guidance` for one
checkpoint on one features artifact, outside the artifact store.

    python benchmarks/guidance_tradeoff.py --features ART/features/<fp> \\
        --model ART/train/<fp>/best.pt --split validation --out /tmp/guidance
    python benchmarks/guidance_tradeoff.py ... --costs no_oracle --weights 0 4

Scores the route model unguided and at each guidance weight exactly as the evaluate stage does
(the same predict function, scoring, safety columns, seeds and batches; the `[evaluate]`
defaults with `--set` overrides), prints the stage's guidance table and writes
guidance_tradeoff.png and fanout_guidance.png to `--out`. For a checkpoint whose train artifact
is not on the features artifact's latents (e.g. one trained before the features schema
changed, whose model inputs are byte-identical), where the stage cannot find it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from features.config import FeatureConfig
from features.dataset import load_split
from models.evaluation import EVAL_ARRAYS, SAFETY_ARRAYS, diffusion_predict, evaluate
from models.figures import plot_fanout, plot_guidance_tradeoff
from models.planner import Planner
from pipelines.config import load_config
from pipelines.evaluation.runs import GUIDANCE_MIXES, UNGUIDED, guidance_config
from pipelines.evaluation.tables import guidance_rows, guidance_table

from _cli import parser


def store_config(features: Path) -> FeatureConfig:
    """The features config the artifact was built with (where its goal points are)."""
    return FeatureConfig.from_stored(json.loads((features / "manifest.json").read_text())
                                     ["config"])


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--features", type=Path, required=True, help="a features artifact folder")
    ap.add_argument("--model", type=Path, required=True, help="a diffusion route best.pt")
    ap.add_argument("--split", default="validation", help="split scored")
    ap.add_argument("--weights", type=float, nargs="*", default=None,
                    help="guidance weights (default: evaluate.guidance_weights)")
    ap.add_argument("--max-samples", type=int, default=0, help="first N samples (0: all)")
    ap.add_argument("--out", type=Path, default=None, help="folder for the two figures")
    ap.add_argument("--set", action="append", default=[], help="STAGE.KEY=VALUE")
    ap.add_argument("--costs", choices=list(GUIDANCE_MIXES), default="all",
                    help="the guided runs' costs (no_oracle: no route cost, which reads the "
                         "logged future)")
    args = ap.parse_args()
    config = load_config(None, args.set)["evaluate"]
    weights = sorted({0.0, *(config["guidance_weights"] if args.weights is None
                             else args.weights)})
    arrays = load_split(args.features / "samples.zarr" / args.split, EVAL_ARRAYS + SAFETY_ARRAYS)
    if args.max_samples:
        arrays = {k: v[:args.max_samples] for k, v in arrays.items()}
    planner = Planner.from_checkpoint(args.model, sampler=config["sampler"], eta=config["eta"],
                                      clip_sample=config["clip_sample"])
    mcfg = planner.model.config
    k = config["k"]
    fan = list(range(min(config["fanout_scenes"], len(arrays["future"]))))
    runs, kept = {}, {}
    print(f"{args.split}: {len(arrays['future'])} samples, K = {k}, N = {config['num_steps']}, "
          f"{torch.get_num_threads()} threads", file=sys.stderr)
    for w in weights:
        guidance = guidance_config(config, args.costs).scaled(w) if w else None
        predict = diffusion_predict(planner, k, config["num_steps"], config["seed"], "use",
                                    config["init_noise_scale"], config["cfg_weight"], guidance,
                                    mcfg.goal, store_config(args.features))
        metrics, times, kept[w] = evaluate(predict, arrays, mcfg.goal, mcfg.num_map_polylines,
                                           [k], config["batch_scenes"], keep=fan)
        row = {name: float(np.nanmean(v)) for name, v in metrics[k].items()}
        row.update(guidance=w, guidance_costs=args.costs if w else UNGUIDED,
                   ms_per_scene=1e3 * float(np.mean(times)))
        runs[f"w{w:g}|{k}"] = row
        print(f"w = {w:g}: minADE {row['min_ade']:.3f}, collision {row['collision_rate']:.3f}, "
              f"off-road {row['offroad_rate']:.3f}, {row['ms_per_scene']:.1f} ms/scene",
              file=sys.stderr, flush=True)
    keys = [f"w{w:g}" for w in weights]
    print(guidance_table(keys, runs, k, config["guidance_chosen"], args.costs))
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        plot_guidance_tradeoff(guidance_rows(keys, runs, k, args.costs), config["guidance_chosen"],
                               args.out / "guidance_tradeoff.png")
        chosen = config["guidance_chosen"]
        if chosen in kept and chosen:
            panels = {"route, unguided": 0.0, f"route, guided w = {chosen:g}": chosen}
            scenes = [{name: a[p] for name, a in arrays.items()} for p in fan]
            samples = {(i, name): kept[w][p] for name, w in panels.items()
                       for i, p in enumerate(fan)}
            plot_fanout(scenes, list(panels), samples, [f"{args.split} sample {p}" for p in fan],
                        args.out / "fanout_guidance.png", agents=True)


if __name__ == "__main__":
    main()

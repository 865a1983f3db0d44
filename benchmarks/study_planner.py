"""The planner study: each method lever alone and combined, scored on validation (where the
defaults are chosen) and on the held-out split (what the README reports).

    python benchmarks/study_planner.py [--artifacts demo_out/artifacts] [--steps 3000]
                                       [--only NAME ...] [--samples 0] [--out study.json]

Runs on a chain that has `training`, `validation` and `heldout` splits (`make demo` builds
one). Every model is a train artifact of the store (`pipelines run train --set ...`), so a
second run is a cache hit and only re-scores. For each model: validation and held-out
minADE / minFDE / MR@2m (K = 20, DDIM N = 100 unless the row says otherwise), the ADE of the
samples' mean, the samples' spread around it, a sample's own ADE, and the training wall time.
Sampler levers (N, unclipped, initial-noise scale, goal guidance) are scored on the model
named by --sampler-model. Prints markdown tables and writes them as JSON to --out.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from models.checkpoint import load_checkpoint, restore_model
from models.evaluation import bc_predict, diffusion_predict, evaluate
from models.planner import Planner
from pipelines.artifacts import ArtifactStore
from pipelines.config import load_config
from pipelines.stages import train as train_stage
from pipelines.stages.base import RunContext

from _cli import parser
from pipelines.stages.evaluate import load_scored_split

# name -> [train] overrides. "demo_paper" is the paper's method at the demo's size; each
# "+lever" row adds one lever to it; "demo" is every lever (the default); "-lever" rows
# remove one from the default.
MODELS: dict[str, dict[str, object]] = {
    "demo_paper": {"preset": "demo_paper"},
    "+v": {"preset": "demo_paper", "prediction": "v"},
    "+ema": {"preset": "demo_paper", "ema_decay": 0.999},
    "+draws4": {"preset": "demo_paper", "noise_draws": 4},
    "+scale5": {"preset": "demo_paper", "latent_scale": 5.0},
    "+metres": {"preset": "demo_paper", "metre_weighting": 1.0},
    "demo": {"preset": "demo"},
    "demo scale1": {"preset": "demo", "latent_scale": 1.0},
    "demo scale3": {"preset": "demo", "latent_scale": 3.0},
    "demo scale5": {"preset": "demo", "latent_scale": 5.0},
    "demo scale8": {"preset": "demo", "latent_scale": 8.0},
    "demo -ema": {"preset": "demo", "ema_decay": 0.0},
    "demo -draws": {"preset": "demo", "noise_draws": 1},
    "demo x0": {"preset": "demo", "prediction": "x0", "latent_scale": 1.0},
    "demo 2x steps": {"preset": "demo", "steps_factor": 2},
    "bc_mlp demo_paper": {"preset": "demo_paper", "model": "bc_mlp"},
    "bc_mlp demo": {"preset": "demo", "model": "bc_mlp"},
    "bc_mlp demo 2x steps": {"preset": "demo", "model": "bc_mlp", "steps_factor": 2},
}
# name -> Planner.sample options, for --sampler-model.
SAMPLERS: dict[str, dict[str, object]] = {
    "N=20": {"num_steps": 20}, "N=50": {"num_steps": 50}, "N=100": {"num_steps": 100},
    "N=200": {"num_steps": 200}, "N=100 unclipped": {"clip_sample": False},
    "noise x0.8": {"noise_scale": 0.8}, "noise x0.6": {"noise_scale": 0.6},
    "cfg 0.5": {"cfg_weight": 0.5}, "cfg 1": {"cfg_weight": 1.0},
    "noise x0.5": {"noise_scale": 0.5}, "noise x0.4": {"noise_scale": 0.4},
    "noise x0.6 N=20": {"noise_scale": 0.6, "num_steps": 20},
    "noise x0.6 N=50": {"noise_scale": 0.6, "num_steps": 50},
    "noise x0.6 N=200": {"noise_scale": 0.6, "num_steps": 200},
}
SPLITS = ("validation", "heldout")
COLUMNS = ("min_ade", "min_fde", "miss", "mean_ade", "spread", "sample_ade")


def train_model(ctx: RunContext, overrides: dict[str, object], steps: int):
    """The train artifact's manifest for the [train] overrides (trained, or a cache hit);
    "steps_factor" multiplies `steps`."""
    over = dict(overrides)
    factor = int(over.pop("steps_factor", 1))
    section = {**ctx.section("train"), **over, "steps": steps * factor}
    manifest, _ = train_stage.run(replace(ctx, config={**ctx.config, "train": section}))
    return manifest


def score(ctx: RunContext, manifest, arrays: dict, k: int, seed: int, **options) -> dict:
    """Means of COLUMNS over a split for one model and sampler options."""
    payload = load_checkpoint(ctx.store.path("train", manifest.fingerprint) / "best.pt")
    model, codec = restore_model(payload)
    cfg = model.config
    if cfg.model == "bc_mlp":
        predict = bc_predict(model)
    else:
        planner = Planner(model, codec, clip_sample=bool(options.get("clip_sample", True)))
        predict = diffusion_predict(planner, k, int(options.get("num_steps", 100)), seed,
                                    noise_scale=float(options.get("noise_scale", 1.0)),
                                    cfg_weight=float(options.get("cfg_weight", 0.0)))
    metrics, times, _ = evaluate(predict, arrays, cfg.goal, cfg.num_map_polylines, [k])
    row = {c: float(np.nanmean(metrics[k][c])) for c in COLUMNS}
    row["ms_per_scene"] = 1e3 * float(times.mean())
    return row


def _table(title: str, rows: list[dict]) -> str:
    heads = ["row", "train s"] + [f"{s} {c}" for s in SPLITS for c in
                                  ("minADE", "minFDE", "MR@2m", "mean ADE", "spread")]
    lines = [f"## {title}", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for r in rows:
        cells = [r["name"], f"{r['train_s']:.0f}"]
        for s in SPLITS:
            m = r[s]
            cells += [f"{m['min_ade']:.3f}", f"{m['min_fde']:.3f}", f"{m['miss']:.3f}",
                      f"{m['mean_ade']:.3f}", f"{m['spread']:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--artifacts", type=Path, default=Path("demo_out/artifacts"),
                    help="artifact store of a chain with training, validation and heldout")
    ap.add_argument("--steps", type=int, default=3000, help="training steps of a 1x row")
    ap.add_argument("--only", nargs="*", help="model rows to run (default: all)")
    ap.add_argument("--sampler-model", default="demo", help="model row of the sampler rows")
    ap.add_argument("--samplers", nargs="*", help="sampler rows to run (default: all)")
    ap.add_argument("--samples", type=int, default=0, help="first N samples per split (0: all)")
    ap.add_argument("--k", type=int, default=20, help="samples per scene K")
    ap.add_argument("--seed", type=int, default=0, help="sampling seed")
    ap.add_argument("--out", type=Path, default=Path("study.json"),
                    help="the tables as JSON")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    ctx = RunContext(store=ArtifactStore(args.artifacts), config=load_config(None, []))
    latents = ctx.store.list_stage("latents")[-1]
    features = ctx.store.resolve(f"features@{latents.inputs['features']}")
    arrays = {s: load_scored_split(ctx, features, s, args.samples)[0] for s in SPLITS}
    names = args.only or list(MODELS)
    model_rows, sampler_rows = [], []
    for name in names:
        manifest = train_model(ctx, MODELS[name], args.steps)
        row = {"name": name, "train": manifest.ref, "train_s": manifest.wall_time_s,
               "best_val_loss": manifest.counts["best_val_loss"]}
        for s in SPLITS:
            row[s] = score(ctx, manifest, arrays[s], args.k, args.seed)
        model_rows.append(row)
        print(_table("models (K = 20, DDIM N = 100)", model_rows[-1:]), flush=True)
        if name == args.sampler_model:
            for sname in args.samplers or list(SAMPLERS):
                options = SAMPLERS[sname]
                t0 = time.perf_counter()
                srow = {"name": f"{name}: {sname}", "train": manifest.ref, "train_s": 0.0}
                for s in SPLITS:
                    srow[s] = score(ctx, manifest, arrays[s], args.k, args.seed, **options)
                srow["score_s"] = time.perf_counter() - t0
                sampler_rows.append(srow)
                print(_table("sampler", sampler_rows[-1:]), flush=True)
    print()
    print(_table("models (K = 20, DDIM N = 100)", model_rows))
    if sampler_rows:
        print()
        print(_table(f"sampler levers on {args.sampler_model}", sampler_rows))
    args.out.write_text(json.dumps({"models": model_rows, "samplers": sampler_rows},
                                   indent=1) + "\n")


if __name__ == "__main__":
    main()

"""Safety rates of the main experiment's methods on one split, as the evaluate stage scores them.

    python benchmarks/safety_rates.py [--features DIR] [--models DIR] [--split heldout]
                                      [--k 20] [--num-steps 100] [--samples 0] [--out FILE]

--features is a features artifact of sample schema 2 (it has the evaluation-only arrays;
default: the newest in demo_out/artifacts); --models a folder of train artifacts (default:
the same store's), from which the newest demo-preset diffusion/route, diffusion/endpoint and
bc_mlp/route models are taken. The models only read the model inputs, which schema 2 left
byte-identical, so models trained on a schema-1 store of the same shards (for instance the
demo store of an earlier checkout) score exactly as models trained on the new one would.
The sampler settings are the evaluate stage's defaults (DDIM, eta 0, clipped, initial-noise
scale 0.8, seed 0, batches of 64 scenes). Prints a markdown table (share of the K plans that
collide / leave the road / do either / are uncomfortable, the same for the best-minADE plan,
the share of plan steps the map could not judge, minADE) and the samples with an agent
within 10 m of the logged path; --out writes them as JSON.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from features.dataset import load_split
from models.checkpoint import load_checkpoint, restore_model
from models.evaluation import (EVAL_ARRAYS, SAFETY_ARRAYS, bc_predict,
                               constant_velocity_predict, diffusion_predict, evaluate,
                               ground_truth_predict)
from models.planner import Planner
from pipelines.config import load_config

from _cli import parser

COLUMNS = ("collision_rate", "collision_best", "offroad_rate", "offroad_best",
           "collision_or_offroad_rate", "collision_or_offroad_best",
           "uncomfortable_rate", "uncomfortable_best", "offroad_unknown", "min_ade")


def newest(root: Path, want: dict[str, str], preset: str) -> Path:
    hits = []
    for d in root.iterdir():
        mf = d / "manifest.json"
        if d.name.startswith(".") or not mf.is_file():
            continue
        m = json.loads(mf.read_text())
        if m["config"].get("preset") == preset and all(
                m["config"]["model"].get(k) == v for k, v in want.items()):
            hits.append((m["created"], d))
    if not hits:
        raise SystemExit(f"no {want} ({preset}) train artifact in {root}")
    return max(hits)[1]


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--features", type=Path,
                    help="features artifact folder (default: the newest in demo_out/artifacts)")
    ap.add_argument("--models", type=Path,
                    help="folder of train artifacts (default: the same store's)")
    ap.add_argument("--split", default="heldout", help="split scored")
    ap.add_argument("--k", type=int, default=20, help="samples per scene K")
    ap.add_argument("--num-steps", type=int, default=100, help="DDIM steps N")
    ap.add_argument("--samples", type=int, default=0, help="first N samples (0: all)")
    ap.add_argument("--preset", default="demo", help="train preset of the models taken")
    ap.add_argument("--out", type=Path, help="also write the rows as JSON here")
    args = ap.parse_args()
    store = Path("demo_out/artifacts")
    features = args.features or max((store / "features").glob("[!.]*"),
                                    key=lambda p: p.stat().st_mtime)
    models_root = args.models or store / "train"
    cfg = load_config(None, [])["evaluate"]
    arrays = load_split(features / "samples.zarr" / args.split, EVAL_ARRAYS + SAFETY_ARRAYS)
    if args.samples:
        arrays = {k: v[:args.samples] for k, v in arrays.items()}
    n = len(arrays["future"])
    runs = {"ground truth": (ground_truth_predict, "route", 0, True),
            "constant velocity": (constant_velocity_predict, "route", 0, False)}
    for name, want in (("BC-MLP (route)", {"model": "bc_mlp", "goal": "route"}),
                       ("diffusion (route)", {"model": "diffusion", "goal": "route"}),
                       ("diffusion (endpoint)", {"model": "diffusion", "goal": "endpoint"})):
        d = newest(models_root, want, args.preset)
        model, codec = restore_model(load_checkpoint(d / "best.pt"))
        if want["model"] == "bc_mlp":
            predict = bc_predict(model)
        else:
            planner = Planner(model, codec, "ddim", cfg["eta"], cfg["clip_sample"])
            predict = diffusion_predict(planner, args.k, args.num_steps, cfg["seed"], "use",
                                        cfg["init_noise_scale"], cfg["cfg_weight"])
        runs[f"{name} [{d.name}]"] = (predict, want["goal"], model.config.num_map_polylines,
                                      False)
    rows, near = {}, None
    for name, (predict, goal, p, truth) in runs.items():
        t0 = time.perf_counter()
        m, _, _ = evaluate(predict, arrays, goal, p, [args.k], cfg["batch_scenes"],
                           truth=truth)
        m = m[args.k]
        rows[name] = {c: float(np.nanmean(m[c])) for c in COLUMNS}
        rows[name]["wall_s"] = time.perf_counter() - t0
        near = int(np.nansum(m["agent_near_path"]))
    heads = ("method", "collision", "best collides", "off-road", "best off-road",
             "collision or off-road", "best collides or off-road", "uncomfortable",
             "best uncomfortable", "steps off the map", "minADE (m)")
    print(f"{features.name}/{args.split}: {n} samples, K = {args.k}, DDIM N = {args.num_steps}")
    print("| " + " | ".join(heads) + " |\n|" + "---|" * len(heads))
    for name, r in rows.items():
        print(f"| {name} | " + " | ".join(f"{r[c]:.3f}" for c in COLUMNS) + " |")
    print(f"\n{near} of {n} samples have an agent within 10 m of the logged ego path")
    if args.out:
        args.out.write_text(json.dumps({"features": str(features), "split": args.split,
                                        "samples": n, "k": args.k, "rows": rows,
                                        "agent_near_path": near}, indent=2) + "\n")


if __name__ == "__main__":
    main()
